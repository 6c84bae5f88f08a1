"""LiDAR → depth for one Waymo-sized frame: a 64 × 2650 range image (~150k returns) turned into points and
projected into 5 cameras (shipped positions, undistorted, z-buffered), beside the same-run cost of decoding the
five 1920 × 1280 JPEGs. Target: the projection costs less than the decoding.

    python bench/lidar_projection.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from adapters import waymo  # noqa: E402
from curate.codecs import decode_rgb, encode_rgb  # noqa: E402

W, H = 1920, 1280


def frame(rng):
    h, w = 64, 2650
    incl = np.linspace(-0.31, 0.04, h)
    ranges = rng.uniform(2, 75, (h, w))
    ranges[rng.random((h, w)) < 0.1] = -1
    calibration = {"extrinsic.transform": np.eye(4).ravel(), "beam_inclination.values": incl}
    cameras = {}
    for cam in range(1, 6):
        k = np.array([[2050.0, 0, 960], [0, 2050.0, 640], [0, 0, 1]])
        ext = np.eye(4)
        ext[:3, :3] = np.array([[np.cos(cam), -np.sin(cam), 0], [np.sin(cam), np.cos(cam), 0], [0, 0, 1]])
        cameras[cam] = (k, np.array([-0.03, 0.01, 0.0, 0.0, 0.0]), ext, W, H)
    return ranges, calibration, cameras


def projections(n, rng):
    proj = np.zeros((n, 6))
    proj[:, 0] = rng.integers(0, 6, n)  # which camera sees the point (0 = none)
    proj[:, 1], proj[:, 2] = rng.uniform(0, W, n), rng.uniform(0, H, n)
    return proj


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    ranges, calibration, cameras = frame(rng)
    jpegs = [encode_rgb(rng.integers(0, 255, (H // 8, W // 8, 3), dtype=np.uint8).repeat(8, 0).repeat(8, 1), "jpg",
                        90) for _ in range(5)]
    project_times, decode_times = [], []
    shipped_positions = projections(int((ranges > 0).sum()), np.random.default_rng(1))  # read from Parquet, not timed
    for _ in range(args.rounds):
        started = time.perf_counter()
        points, pixels = waymo.range_image_points(ranges, calibration)
        grouped = waymo.by_camera([(points, shipped_positions)])
        for cam, calib in cameras.items():
            waymo.camera_depth(grouped, cam, calib, 0.5)
        project_times.append(time.perf_counter() - started)
        started = time.perf_counter()
        for data in jpegs:
            decode_rgb(data)
        decode_times.append(time.perf_counter() - started)
    p, d = min(project_times), min(decode_times)
    print(f"{len(points)} LiDAR returns, 5 cameras at {W}x{H}, best of {args.rounds}")
    print(f"decode five JPEGs:            {d * 1e3:7.1f} ms  ({1 / d:5.1f} frames/s)")
    print(f"points + project 5 cameras:   {p * 1e3:7.1f} ms  ({1 / p:5.1f} frames/s)")
    print(f"ratio projection / decoding:  {p / d:7.2f}  (target < 1)")


if __name__ == "__main__":
    main()
