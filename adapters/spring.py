"""Spring (synthetic Blender; cv.iri spring): left frames with disparity at twice the resolution, posed.

Layout (dataset-formats.md §13; map-anything ``conversion/spring.py``): ``ROOT/{train,test}/{seq}/``
``frame_left/frame_left_{NNNN}.png``, ``disp1_left/disp1_left_{NNNN}.dsp5`` (HDF5, dataset ``disparity``),
``cam_data/intrinsics.txt`` (one line per frame: fx fy cx cy), ``cam_data/extrinsics.txt`` (one flattened 4×4
world-to-camera per line), ``maps/skymap_left/skymap_left_{NNNN}.png``. Frame NNNN (from 0001) is line NNNN − 1.
A unit is one sequence.

- Disparity is stored at **twice the image resolution in each axis**: it is subsampled ``[::2, ::2]`` (as both
  public loaders do) before ``depth = fx · 0.065 / disparity`` (baseline 6.5 cm, fx at image resolution).
  Missing disparity is NaN or ≤ 0 → unknown. Sky (skymap > 0) is +inf.
- Extrinsics are world → camera in OpenCV axes: inverted for ``cam_to_world``. The world is Blender's z-up.
- Test sequences ship no disparity: their frames become error rows naming the missing file.
- Label synthetic, metric, domain in-the-wild.
"""

from __future__ import annotations

import io
import posixpath
from collections.abc import Iterator

import numpy as np

from adapters import _io
from adapters._common import decode, disparity_to_depth, frames, require_valid
from curate.codecs import decode_rgb
from curate.geometry import make_intrinsics
from curate.sample import FrameError, Sample

NAME = "spring"
VERSION = "1"
BASELINE_M = 0.065
OPTIONS = {"frame_stride": 1}


def list_units(root: str, options: dict) -> list[str]:
    return sorted(posixpath.dirname(posixpath.dirname(p)) for p in _io.glob(root, "*/*/cam_data/intrinsics.txt"))


def _rows(root: str, rel: str, width: int) -> list[list[float]]:
    lines = _io.read_bytes(root, rel).decode().split("\n")
    rows = [[float(v) for v in line.split()] for line in lines if line.strip()]
    if any(len(r) != width for r in rows):
        raise ValueError(f"{rel}: expected {width} numbers per line")
    return rows


def read_unit(root: str, unit: str, options: dict) -> Iterator[Sample | FrameError]:
    intrinsics = _rows(root, f"{unit}/cam_data/intrinsics.txt", 4)
    extrinsics = _rows(root, f"{unit}/cam_data/extrinsics.txt", 16) \
        if _io.exists(root, f"{unit}/cam_data/extrinsics.txt") else None
    names = [posixpath.basename(p) for p in _io.glob(root, f"{unit}/frame_left/frame_left_*.png")]
    scene = unit.replace("/", "_")
    jobs = []
    for name in names[:: max(1, int(options["frame_stride"]))]:
        number = name[len("frame_left_"): -len(".png")]
        key = f"{NAME}/{scene}/left/{number}"
        jobs.append((key, scene, lambda n=number, key=key: _sample(root, unit, scene, n, key, intrinsics, extrinsics)))
    yield from frames(jobs)


def _sample(root, unit, scene, number, key, intrinsics, extrinsics) -> Sample:
    import h5py

    index = int(number) - 1
    if not 0 <= index < len(intrinsics):
        raise ValueError(f"frame {number} has no line in cam_data/intrinsics.txt")
    fx, fy, cx, cy = intrinsics[index]
    rgb = decode(root, f"{unit}/frame_left/frame_left_{number}.png", decode_rgb)
    disp_rel = f"{unit}/disp1_left/disp1_left_{number}.dsp5"
    try:
        with h5py.File(io.BytesIO(_io.read_bytes(root, disp_rel)), "r") as f:
            disparity = np.asarray(f["disparity"])[::2, ::2]
    except (OSError, KeyError) as exc:
        raise ValueError(f"{disp_rel}: not a readable .dsp5 with a 'disparity' dataset ({exc})") from exc
    if disparity.shape != rgb.shape[:2]:
        raise ValueError(f"{disp_rel}: {disparity.shape} after [::2, ::2], image {rgb.shape[:2]}")
    depth = disparity_to_depth(disparity, fx * BASELINE_M)
    sky_rel = f"{unit}/maps/skymap_left/skymap_left_{number}.png"
    if _io.exists(root, sky_rel):
        sky = decode(root, sky_rel, decode_rgb)[..., 0] > 0
        depth[sky] = np.inf
    depth = require_valid(depth, disp_rel)
    pose = None
    if extrinsics is not None and index < len(extrinsics):
        pose = np.linalg.inv(np.asarray(extrinsics[index], np.float64).reshape(4, 4))
    return Sample(key=key, rgb=rgb, depth=depth, intrinsics=make_intrinsics(fx, fy, cx, cy), label_type="synthetic",
                  metric=True, source=NAME, scene=scene, domain="in-the-wild", cam_to_world=pose,
                  gravity=None if pose is None else pose[:3, :3].T @ np.array([0.0, 0.0, -1.0]),
                  lineage={"image": f"{unit}/frame_left/frame_left_{number}.png", "disparity": disp_rel,
                           "adapter": f"{NAME} v{VERSION}"})
