"""UrbanSyn (synthetic driving): RGB with EXR depth, sky from the semantic map.

Layout (dataset-formats.md §15; CUT3R ``preprocess_urbansyn.py``): ``ROOT/rgb/rgb_{NNNN}.png``,
``ROOT/depth/depth_{NNNN}.exr`` (some copies carry a ``.exr.1`` suffix), ``ROOT/ss/ss_{NNNN}.png`` (class ids;
10 = sky), ``ROOT/camera_metadata.json`` (``focalLength_mm``, ``sensorWidth_mm``, ``sensorHeight_mm``). The
dataset is one unit (``all``), split into tasks by ``frames_per_unit``.

Depth: EXR channel ``Y`` × 1e5 = metres (two independent loaders: CUT3R, LiDAR-Perfect-Depth), planar. Sky
pixels (class 10) are +inf. Intrinsics: fx = f_mm / sensor_w_mm · W, fy = f_mm / sensor_h_mm · H, principal point
at the image centre. No pose. Label synthetic, metric, domain driving.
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

NAME = "urbansyn"
VERSION = "1"
SKY_CLASS = 10
DEPTH_SCALE_M = 1e5
OPTIONS = {"frames_per_unit": 200}


def _numbers(root: str) -> list[str]:
    return sorted(p.split("rgb_")[1][: -len(".png")] for p in _io.glob(root, "rgb/rgb_*.png"))


def list_units(root: str, options: dict) -> list[str]:
    per = int(options["frames_per_unit"])
    return [f"frames-{i:06d}" for i in range(0, len(_numbers(root)), per)]


def read_unit(root: str, unit: str, options: dict) -> Iterator[Sample | FrameError]:
    start = int(unit.split("-")[1])
    camera = json.loads(_io.read_bytes(root, "camera_metadata.json"))
    jobs = []
    for number in _numbers(root)[start: start + int(options["frames_per_unit"])]:
        key = f"{NAME}/all/cam0/{number}"
        jobs.append((key, "all", lambda n=number, key=key: _sample(root, n, key, camera)))
    yield from frames(jobs)


def _sample(root: str, number: str, key: str, camera: dict) -> Sample:
    import cv2

    rgb = decode(root, f"rgb/rgb_{number}.png", decode_rgb)
    depth_path = next((p for p in (f"depth/depth_{number}.exr", f"depth/depth_{number}.exr.1")
                       if _io.exists(root, p)), None)
    if depth_path is None:
        raise ValueError(f"depth/depth_{number}.exr is missing")
    depth = decode(root, depth_path, lambda b: decode_depth_exr(b, channel="Y")).astype(np.float64) * DEPTH_SCALE_M
    if _io.exists(root, f"ss/ss_{number}.png"):
        classes = cv2.imdecode(np.frombuffer(_io.read_bytes(root, f"ss/ss_{number}.png"), np.uint8),
                               cv2.IMREAD_UNCHANGED)
        classes = classes[..., 0] if classes.ndim == 3 else classes
        depth[classes == SKY_CLASS] = np.inf
    depth = require_valid(depth.astype(np.float32), depth_path)
    h, w = depth.shape
    f = float(camera["focalLength_mm"])
    k = make_intrinsics(f / camera["sensorWidth_mm"] * w, f / camera["sensorHeight_mm"] * h, (w - 1) / 2, (h - 1) / 2)
    return Sample(key=key, rgb=rgb, depth=depth, intrinsics=k, label_type="synthetic", metric=True, source=NAME,
                  scene="all", domain="driving",
                  lineage={"image": f"rgb/rgb_{number}.png", "depth": depth_path, "adapter": f"{NAME} v{VERSION}"})
