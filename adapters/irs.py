"""IRS (indoor synthetic stereo; blackjack2015/IRS): left images with disparity, converted to metric depth.

Layout ``ROOT/{Category}/{Scene}/l_{NNNNN}.png`` (left RGB) and ``d_{NNNNN}.exr`` (float disparity of the left
view, pixels) — dataset-formats.md §8. A unit is one ``Category/Scene``.

Camera (IRS README; maintainer in issue #2): baseline 0.1 m, fx = fy = 480 px; principal point at (W/2, H/2) as
the public loaders (CUT3R) use it. Depth = 0.1 · 480 / disparity (planar z); disparity ≤ 0 or non-finite is
unknown. No pose. Label synthetic, metric, domain indoor.
"""

from __future__ import annotations

import posixpath
from collections.abc import Iterator

from adapters import _io
from adapters._common import decode, disparity_to_depth, frames, require_valid
from curate.codecs import decode_depth_exr, decode_rgb
from curate.geometry import make_intrinsics
from curate.sample import FrameError, Sample

NAME = "irs"
VERSION = "1"
FOCAL_PX, BASELINE_M = 480.0, 0.1
OPTIONS = {"frame_stride": 1}


def list_units(root: str, options: dict) -> list[str]:
    return sorted({posixpath.dirname(p) for p in _io.glob(root, "*/*/l_*.png")})


def read_unit(root: str, unit: str, options: dict) -> Iterator[Sample | FrameError]:
    names = [posixpath.basename(p) for p in _io.glob(root, f"{unit}/l_*.png")][:: max(1, options["frame_stride"])]
    scene = unit.replace("/", "_")
    jobs = []
    for name in names:
        number = name[2:-4]
        key = f"{NAME}/{scene}/left/{number}"
        jobs.append((key, scene, lambda number=number, key=key: _sample(root, unit, scene, number, key)))
    yield from frames(jobs)


def _sample(root: str, unit: str, scene: str, number: str, key: str) -> Sample:
    rgb = decode(root, f"{unit}/l_{number}.png", decode_rgb)
    disparity = decode(root, f"{unit}/d_{number}.exr", decode_depth_exr)
    if disparity.shape != rgb.shape[:2]:
        raise ValueError(f"{unit}/d_{number}.exr is {disparity.shape}, the image {rgb.shape[:2]}")
    depth = require_valid(disparity_to_depth(disparity, FOCAL_PX * BASELINE_M), f"{unit}/d_{number}.exr")
    h, w = depth.shape
    return Sample(key=key, rgb=rgb, depth=depth, intrinsics=make_intrinsics(FOCAL_PX, FOCAL_PX, w / 2, h / 2),
                  label_type="synthetic", metric=True, source=NAME, scene=scene, domain="indoor",
                  lineage={"image": f"{unit}/l_{number}.png", "disparity": f"{unit}/d_{number}.exr",
                           "adapter": f"{NAME} v{VERSION}"})
