"""Structured3D (bertjiazheng/Structured3D): photoreal synthetic interiors; perspective views with mm depth.

Layout (dataset-formats.md §14, ``data_organization.md``): ``ROOT/scene_{id}/2D_rendering/{roomID}/perspective/
{full|empty}/{positionID}/rgb_rawlight.png``, ``depth.png``, ``camera_pose.txt``. A unit is one scene; the
furnishing variant is ``structured3d.variant`` (``full`` or ``empty``).

- Depth: uint16 PNG in **millimetres**, 0 = no reading; taken as planar depth (the documentation does not say;
  MoGe-2 uses it with depth_unit 0.001).
- Camera (``camera_pose.txt``, one line ``vx vy vz tx ty tz ux uy uz xfov yfov 1``): eye position (mm), view
  direction, up vector, and **half-angle** fields of view (radians). Intrinsics as ``misc/utils.py:
  parse_camera_info``: cx = W/2, cy = H/2, fx = cx / tan(xfov), fy = cy / tan(yfov).
- Pose: OpenCV axes z = view direction, x = z × up (right), y = z × x (down); eye in metres. The world is the
  scene's (z up, floor at z = 0), so gravity is world −z.
- Label synthetic, metric, domain indoor.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from adapters import _io
from adapters._common import decode, frames, png_u16_depth, require_valid
from curate.codecs import decode_rgb
from curate.geometry import make_intrinsics
from curate.sample import FrameError, Sample

NAME = "structured3d"
VERSION = "1"
VARIANTS = ("full", "empty")
OPTIONS = {"variant": "full"}


def list_units(root: str, options: dict) -> list[str]:
    return sorted({p.split("/")[0] for p in _io.glob(root, "scene_*/2D_rendering/*/perspective")})


def read_depth_mm(data: bytes) -> np.ndarray:
    """Millimetre PNG → metres, 0 → unknown."""
    return png_u16_depth(data, 0.001, 0)


def camera(line: str, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(K, cam_to_world) from a camera_pose.txt line."""
    values = [float(v) for v in line.split()]
    if len(values) < 11:
        raise ValueError(f"camera_pose.txt has {len(values)} numbers, expected 12")
    eye, toward, up = np.array(values[0:3]), np.array(values[3:6]), np.array(values[6:9])
    xfov, yfov = values[9], values[10]
    cx, cy = width / 2, height / 2
    k = make_intrinsics(cx / math.tan(xfov), cy / math.tan(yfov), cx, cy)
    z = toward / np.linalg.norm(toward)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye / 1000.0
    return k, pose


def read_unit(root: str, unit: str, options: dict) -> Iterator[Sample | FrameError]:
    variant = options["variant"]
    if variant not in VARIANTS:
        raise ValueError(f"structured3d.variant {variant!r}: choose one of {', '.join(VARIANTS)}")
    folders = sorted(p.rsplit("/", 1)[0] for p in _io.glob(root, f"{unit}/2D_rendering/*/perspective/{variant}/*/"
                                                                   "camera_pose.txt"))
    jobs = []
    for folder in folders:
        room, position = folder.split("/")[2], folder.split("/")[-1]
        key = f"{NAME}/{unit}/room{room}/{variant}{position}"
        jobs.append((key, unit, lambda f=folder, key=key: _sample(root, unit, f, key)))
    yield from frames(jobs)


def _sample(root, unit, folder, key) -> Sample:
    rgb = decode(root, f"{folder}/rgb_rawlight.png", decode_rgb)
    depth = require_valid(decode(root, f"{folder}/depth.png", read_depth_mm), f"{folder}/depth.png")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"{folder}: image {rgb.shape[:2]} and depth {depth.shape} differ")
    h, w = depth.shape
    k, pose = camera(_io.read_bytes(root, f"{folder}/camera_pose.txt").decode(), w, h)
    return Sample(key=key, rgb=rgb, depth=depth, intrinsics=k, label_type="synthetic", metric=True, source=NAME,
                  scene=unit, domain="indoor", cam_to_world=pose, gravity=pose[:3, :3].T @ np.array([0.0, 0, -1]),
                  lineage={"folder": folder, "adapter": f"{NAME} v{VERSION}"})
