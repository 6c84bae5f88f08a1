"""BlendedMVS (YoYo000/BlendedMVS): images with depth rendered from MVS meshes; scale arbitrary.

Layout (dataset-formats.md §3): ``ROOT/{PID}/blended_images/{NNNNNNNN}.jpg``, ``ROOT/{PID}/cams/
{NNNNNNNN}_cam.txt``, ``ROOT/{PID}/rendered_depth_maps/{NNNNNNNN}.pfm``. A unit is one project (PID).

- Depth: PFM (``Pf``: one channel), then ``W H``, then a scale whose **sign gives the byte order** (negative =
  little-endian); rows are stored **bottom to top** (flipped here). Planar depth in reconstruction units;
  empty mesh regions are 0 → unknown. ``metric = False``.
- Camera file (MVSNet format): ``extrinsic`` + 4 rows (world → camera, OpenCV axes), blank, ``intrinsic`` + 3
  rows (pixels), blank, ``DEPTH_MIN DEPTH_INTERVAL …``. ``cam_to_world`` is the inverse of the extrinsic.
  The world is the reconstruction's own frame: gravity unknown (None).
- Label sfm, domain in-the-wild.
"""

from __future__ import annotations

import posixpath
from collections.abc import Iterator

import numpy as np

from adapters import _io
from adapters._common import decode, frames, require_valid
from curate.codecs import decode_rgb
from curate.sample import FrameError, Sample

NAME = "blendedmvs"
VERSION = "1"
OPTIONS = {"frame_stride": 1}


def list_units(root: str, options: dict) -> list[str]:
    return sorted(p.split("/")[0] for p in _io.glob(root, "*/cams"))


def read_pfm(data: bytes) -> np.ndarray:
    """A one-channel PFM → float32 H×W, top row first."""
    lines, position = [], 0
    for _ in range(3):
        end = data.index(b"\n", position)
        lines.append(data[position:end].decode("ascii").strip())
        position = end + 1
    if lines[0] != "Pf":
        raise ValueError(f"PFM header {lines[0]!r}: only one-channel 'Pf' depth is supported")
    width, height = (int(v) for v in lines[1].split())
    scale = float(lines[2])
    dtype = "<f4" if scale < 0 else ">f4"
    body = np.frombuffer(data, dtype, count=width * height, offset=position)
    return np.flipud(body.reshape(height, width)).astype(np.float32)


def write_pfm(depth: np.ndarray) -> bytes:
    """The inverse of `read_pfm` (little-endian), for exports and tests."""
    h, w = depth.shape
    return f"Pf\n{w} {h}\n-1.0\n".encode() + np.flipud(depth).astype("<f4").tobytes()


def read_cam(text: str) -> tuple[np.ndarray, np.ndarray]:
    """(world→camera 4×4, K 3×3) of an MVSNet camera file."""
    lines = [line.strip() for line in text.splitlines()]
    e = lines.index("extrinsic")
    i = lines.index("intrinsic")
    extrinsic = np.array([[float(v) for v in lines[e + 1 + r].split()] for r in range(4)])
    k = np.array([[float(v) for v in lines[i + 1 + r].split()] for r in range(3)])
    return extrinsic, k


def read_unit(root: str, unit: str, options: dict) -> Iterator[Sample | FrameError]:
    names = [posixpath.basename(p)[: -len("_cam.txt")] for p in _io.glob(root, f"{unit}/cams/*_cam.txt")]
    jobs = []
    for number in names[:: max(1, int(options["frame_stride"]))]:
        key = f"{NAME}/{unit}/cam0/{number}"
        jobs.append((key, unit, lambda n=number, key=key: _sample(root, unit, n, key)))
    yield from frames(jobs)


def _sample(root, unit, number, key) -> Sample:
    extrinsic, k = read_cam(_io.read_bytes(root, f"{unit}/cams/{number}_cam.txt").decode())
    rgb = decode(root, f"{unit}/blended_images/{number}.jpg", decode_rgb)
    depth_rel = f"{unit}/rendered_depth_maps/{number}.pfm"
    depth = decode(root, depth_rel, read_pfm)
    depth = require_valid(np.where(depth > 0, depth, np.nan).astype(np.float32), depth_rel)
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"{depth_rel} is {depth.shape}, the image {rgb.shape[:2]}")
    return Sample(key=key, rgb=rgb, depth=depth, intrinsics=k, label_type="sfm", metric=False, source=NAME,
                  scene=unit, domain="in-the-wild", cam_to_world=np.linalg.inv(extrinsic),
                  lineage={"depth": depth_rel, "cam": f"{unit}/cams/{number}_cam.txt", "adapter": f"{NAME} v{VERSION}"})
