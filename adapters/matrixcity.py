"""MatrixCity (synthetic UE5 city; city-super/MatrixCity): street and aerial views with planar depth in cm.

Layout (dataset-formats.md §10, MatrixCity README "Data Structure"), with each ``<block>.tar`` extracted in
place: ``ROOT/{city}/{street|aerial}/{split}/{block}/transforms.json`` and the images it lists
(``frames[].file_path``), the depth of each image at ``ROOT/{city}/{street|aerial}/{split}_depth/{block}/{stem}.exr``
(or the ``{split}_depth_float32`` tree, preferred when present). A unit is one block.

- Depth: EXR Z-depth (planar) in **centimetres** → metres (÷ 100). The default float16 EXR saturates at 65504 cm:
  those pixels are unknown, not 655 m (aerial views exceed it; use the float32 tree).
- Intrinsics: ``fl_x`` (or from ``camera_angle_x``), principal point at (w/2, h/2) as NeRF's ray generator uses
  it (pixel index i has direction (i − w/2)/f).
- Pose: ``transform_matrix`` is camera-to-world in NeRF axes (x right, y up, z backward), positions in metres,
  **rotation scaled by 100** in these block files: the rotation is re-normalised, then converted to OpenCV axes
  (c2w · diag(1, −1, −1, 1)). The world is z-up (UE5), so gravity follows.
- Label synthetic, metric, domain outdoor.
"""

from __future__ import annotations

import json
import math
import posixpath
from collections.abc import Iterator

import numpy as np

from adapters import _io
from adapters._common import decode, frames, key_part, require_valid
from curate.codecs import decode_depth_exr, decode_rgb
from curate.geometry import make_intrinsics
from curate.sample import FrameError, Sample

NAME = "matrixcity"
VERSION = "1"
HALF_SATURATION_CM = 65504.0
NERF_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
OPTIONS = {"frame_stride": 1}


def list_units(root: str, options: dict) -> list[str]:
    units = []
    for p in _io.glob(root, "*/*/*/*/transforms.json"):
        split = p.split("/")[2]
        if "_depth" not in split:
            units.append(posixpath.dirname(p))
    return sorted(units)


def nerf_pose_to_opencv(matrix) -> np.ndarray:
    """A NeRF-axes camera-to-world (rotation possibly scaled) → an orthonormal OpenCV camera-to-world."""
    m = np.asarray(matrix, np.float64).copy()
    m[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0, keepdims=True)
    return m @ NERF_TO_OPENCV


def read_unit(root: str, unit: str, options: dict) -> Iterator[Sample | FrameError]:
    city, view, split, block = unit.split("/")
    meta = json.loads(_io.read_bytes(root, f"{unit}/transforms.json"))
    depth_tree = next((t for t in (f"{split}_depth_float32", f"{split}_depth")
                       if _io.exists(root, f"{city}/{view}/{t}/{block}")), f"{split}_depth")
    scene = key_part(f"{city}_{view}_{split}_{block}")
    jobs = []
    for frame in meta["frames"][:: max(1, int(options["frame_stride"]))]:
        file_path = posixpath.normpath(frame["file_path"])
        stem = posixpath.splitext(posixpath.basename(file_path))[0]
        key = f"{NAME}/{scene}/cam0/{key_part(stem)}"
        depth_rel = f"{city}/{view}/{depth_tree}/{block}/{stem}.exr"
        jobs.append((key, scene, lambda f=frame, fp=file_path, d=depth_rel, key=key:
                     _sample(root, unit, meta, f, fp, d, key, scene)))
    yield from frames(jobs)


def _sample(root, unit, meta, frame, file_path, depth_rel, key, scene) -> Sample:
    image_rel = f"{unit}/{file_path}" if posixpath.splitext(file_path)[1] else f"{unit}/{file_path}.png"
    rgb = decode(root, image_rel, decode_rgb)
    cm = decode(root, depth_rel, decode_depth_exr).astype(np.float64)
    cm[cm >= HALF_SATURATION_CM] = np.nan  # float16 saturation marks "too far to store", not a distance
    depth = require_valid((cm / 100.0).astype(np.float32), depth_rel)
    h, w = depth.shape
    focal = float(meta.get("fl_x") or w / (2 * math.tan(float(meta["camera_angle_x"]) / 2)))
    pose = nerf_pose_to_opencv(frame["transform_matrix"])
    return Sample(key=key, rgb=rgb, depth=depth, intrinsics=make_intrinsics(focal, focal, w / 2, h / 2),
                  label_type="synthetic", metric=True, source=NAME, scene=scene, domain="outdoor",
                  cam_to_world=pose, gravity=pose[:3, :3].T @ np.array([0.0, 0.0, -1.0]),
                  lineage={"image": image_rel, "depth": depth_rel, "adapter": f"{NAME} v{VERSION}"})
