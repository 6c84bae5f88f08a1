"""Export one stored sample so a person can look at it: RGB, colourised depth, a PLY point cloud, its meta."""

from __future__ import annotations

import json
import os

import numpy as np

from curate.codecs import encode_rgb
from curate.geometry import depth_to_points, transform_points
from curate.sample import Sample
from manifests.read import find_row
from sharding.format import iter_shard


class InspectError(LookupError):
    pass


def load_stored_sample(run_dir: str, key: str) -> tuple[Sample, dict]:
    """Find a key through the manifests and decode it from its shard."""
    row = find_row(run_dir, key)
    if row is None:
        raise InspectError(f"key {key!r} is not in the manifests of {run_dir}")
    if row["status"] != "kept":
        raise InspectError(f"key {key!r} was not stored: status {row['status']} ({row['reason']})")
    shard = os.path.join(run_dir, "shards", row["shard"])
    for sample, meta in iter_shard(shard):
        if sample.key == key:
            return sample, meta
    raise InspectError(f"key {key!r} is listed in {row['shard']} but not found there")


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """RGB uint8 picture of depth: inverse depth through the turbo colour map (2nd–98th percentile),
    unknown (NaN) black, sky (+inf) white."""
    import cv2

    finite = np.isfinite(depth) & (depth > 0)
    picture = np.zeros((*depth.shape, 3), np.uint8)
    if finite.any():
        inverse = 1.0 / depth[finite]
        lo, hi = np.percentile(inverse, [2, 98])
        scaled = np.clip((inverse - lo) / max(hi - lo, 1e-12), 0, 1)
        colours = cv2.applyColorMap((scaled * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO)
        picture[finite] = colours.reshape(-1, 3)[:, ::-1]
    picture[np.isposinf(depth)] = 255
    return picture


def write_ply(path: str, points: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY of N×3 float32 points with N×3 uint8 colours."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    record = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)])
    data = np.empty(len(points), record)
    data["xyz"], data["rgb"] = points, colors
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(data.tobytes())


def export(run_dir: str, key: str, out_dir: str, *, world: bool = False) -> list[str]:
    """Write rgb.png, depth.png, points.ply (camera frame, or world with ``world``) and meta.json."""
    sample, meta = load_stored_sample(run_dir, key)
    os.makedirs(out_dir, exist_ok=True)
    written = []

    def out(name: str) -> str:
        written.append(os.path.join(out_dir, name))
        return written[-1]

    with open(out("rgb.png"), "wb") as f:
        f.write(encode_rgb(sample.rgb, "png"))
    with open(out("depth.png"), "wb") as f:
        f.write(encode_rgb(colorize_depth(sample.depth), "png"))
    valid = np.isfinite(sample.depth)
    points = depth_to_points(sample.depth, sample.intrinsics)[valid]
    if world and sample.cam_to_world is not None:
        points = transform_points(sample.cam_to_world, points)
    write_ply(out("points.ply"), points.astype(np.float32), sample.rgb[valid])
    with open(out("meta.json"), "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
    return written
