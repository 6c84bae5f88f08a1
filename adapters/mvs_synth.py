"""MVS-Synth (phuang17/DeepMVS): GTA V frames with EXR depth and per-frame cameras; scale fixed by ×0.1.

Layout (dataset-formats.md §12): ``ROOT/GTAV_{res}/{seq}/images/{NNNN}.png``, ``depths/{NNNN}.exr`` (float,
channel ``Y``; sky = +inf), ``poses/{NNNN}.json`` (``f_x f_y c_x c_y`` and ``extrinsic``, world → camera 4×4).
A unit is one sequence ``GTAV_{res}/{seq}``.

- Units: undocumented; depth and translations are multiplied by 0.1 (MoGe-2's depth_unit 0.1; map-anything
  divides both by 10, "determined by checking length of cars and standing people").
- Axes: the stored extrinsics describe a **left-handed** world (their rotation has determinant −1); as
  map-anything does, the camera's y axis is flipped (RUF → RDF), which makes the rotation proper and the camera
  OpenCV's. CUT3R swaps two rows instead; the two conventions disagree, and this one is the one the tests check by
  reprojecting between frames. A proper rotation is used as it is.
- Gravity is unknown (None); label synthetic, metric after the scale fix, domain driving.
"""

from __future__ import annotations

import json
from collections.abc import Iterator

import numpy as np

from adapters import _io
from adapters._common import decode, frames, require_valid
from curate.codecs import decode_depth_exr, decode_rgb
from curate.geometry import make_intrinsics
from curate.sample import FrameError, Sample

NAME = "mvs_synth"
VERSION = "1"
SCALE = 0.1
FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])
OPTIONS = {"frame_stride": 1}


def list_units(root: str, options: dict) -> list[str]:
    return sorted(p.rsplit("/", 1)[0] for p in _io.glob(root, "GTAV_*/*/poses"))


def camera_to_world(extrinsic) -> np.ndarray:
    """An MVS-Synth world→camera matrix → an OpenCV camera-to-world in (scaled) metres."""
    w2c = np.asarray(extrinsic, np.float64).reshape(4, 4).copy()
    if np.linalg.det(w2c[:3, :3]) < 0:
        w2c = FLIP_Y @ w2c
    w2c[:3, 3] *= SCALE
    return np.linalg.inv(w2c)


def read_unit(root: str, unit: str, options: dict) -> Iterator[Sample | FrameError]:
    names = [p.rsplit("/", 1)[1][: -len(".json")] for p in _io.glob(root, f"{unit}/poses/*.json")]
    scene = unit.replace("/", "_")
    jobs = []
    for number in names[:: max(1, int(options["frame_stride"]))]:
        key = f"{NAME}/{scene}/cam0/{number}"
        jobs.append((key, scene, lambda n=number, key=key: _sample(root, unit, scene, n, key)))
    yield from frames(jobs)


def _sample(root, unit, scene, number, key) -> Sample:
    meta = json.loads(_io.read_bytes(root, f"{unit}/poses/{number}.json"))
    rgb = decode(root, f"{unit}/images/{number}.png", decode_rgb)
    depth_rel = f"{unit}/depths/{number}.exr"
    depth = decode(root, depth_rel, lambda b: decode_depth_exr(b, channel="Y")) * np.float32(SCALE)
    depth = require_valid(depth, depth_rel)
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"{depth_rel} is {depth.shape}, the image {rgb.shape[:2]}")
    k = make_intrinsics(meta["f_x"], meta["f_y"], meta["c_x"], meta["c_y"])
    return Sample(key=key, rgb=rgb, depth=depth, intrinsics=k, label_type="synthetic", metric=True, source=NAME,
                  scene=scene, domain="driving", cam_to_world=camera_to_world(meta["extrinsic"]),
                  lineage={"depth": depth_rel, "pose": f"{unit}/poses/{number}.json", "adapter": f"{NAME} v{VERSION}"})
