"""3D Ken Burns (sniklaus/3d-ken-burns): rendered views with depth, relative units, per-sample field of view.

Layout (dataset-formats.md §9, CUT3R ``preprocess_3dkb.py``): ``ROOT/{scene}-{mode}/{id}-meta.json``
(``{"intSample", "fltFov"}``), ``ROOT/{scene}-{mode}/{id}-{view}-image.png`` with view ∈ bl, br, tl, tr, and the
depth in the sibling folder ``ROOT/{scene}-{mode}-depth/{id}-{view}-depth.exr``. A unit is one
``{scene}-{mode}`` folder.

Intrinsics: ``fltFov`` is the horizontal field of view in degrees (author, issue #39), principal point at the
image centre ((W−1)/2, (H−1)/2), no distortion: fx = fy = W / (2·tan(fov/2)). Depth: float EXR treated as planar
depth in **relative units** (``metric = False``; MoGe-2 lists KenBurns without a depth unit); raw values above
20000 are unknown (as CUT3R drops them). No pose. Label synthetic, domain in-the-wild.
"""

from __future__ import annotations

import json
import math
import posixpath
from collections.abc import Iterator

import numpy as np

from adapters import _io
from adapters._common import decode, frames, require_valid
from curate.codecs import decode_depth_exr, decode_rgb
from curate.geometry import make_intrinsics
from curate.sample import FrameError, Sample

NAME = "kenburns"
VERSION = "1"
VIEWS = ("bl", "br", "tl", "tr")
INVALID_ABOVE = 20000.0
OPTIONS = {"views": list(VIEWS)}


def list_units(root: str, options: dict) -> list[str]:
    return sorted({posixpath.dirname(p) for p in _io.glob(root, "*/*-meta.json") if not p.split("/")[0].endswith(
        "-depth")})


def read_unit(root: str, unit: str, options: dict) -> Iterator[Sample | FrameError]:
    ids = sorted(posixpath.basename(p)[: -len("-meta.json")] for p in _io.glob(root, f"{unit}/*-meta.json"))
    jobs = []
    for sample_id in ids:
        for view in options["views"]:
            key = f"{NAME}/{unit}/{view}/{sample_id}"
            jobs.append((key, unit, lambda i=sample_id, v=view, key=key: _sample(root, unit, i, v, key)))
    yield from frames(jobs)


def _sample(root: str, unit: str, sample_id: str, view: str, key: str) -> Sample:
    meta = json.loads(_io.read_bytes(root, f"{unit}/{sample_id}-meta.json"))
    rgb = decode(root, f"{unit}/{sample_id}-{view}-image.png", decode_rgb)
    depth_path = f"{unit}-depth/{sample_id}-{view}-depth.exr"
    raw = decode(root, depth_path, decode_depth_exr)
    depth = require_valid(np.where(raw > INVALID_ABOVE, np.nan, raw).astype(np.float32), depth_path)
    h, w = depth.shape
    focal = w / (2 * math.tan(math.radians(float(meta["fltFov"])) / 2))
    return Sample(key=key, rgb=rgb, depth=depth, intrinsics=make_intrinsics(focal, focal, (w - 1) / 2, (h - 1) / 2),
                  label_type="synthetic", metric=False, source=NAME, scene=unit, domain="in-the-wild",
                  lineage={"meta": f"{unit}/{sample_id}-meta.json", "depth": depth_path,
                           "adapter": f"{NAME} v{VERSION}"})
