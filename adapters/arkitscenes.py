"""ARKitScenes (apple/ARKitScenes, raw assets): iPad RGB with LiDAR depth, ``.traj`` poses.

Layout (dataset-formats.md §2; ``DATA.md``, ``raw/README.md``): ``ROOT/{split}/{video_id}/{video_id}_frames/``
``lowres_wide/{video_id}_{t}.png``, ``lowres_depth/{video_id}_{t}.png``, ``lowres_wide_intrinsics/
{video_id}_{t}.pincam`` and ``lowres_wide.traj``; ``t`` is the timestamp in seconds (3 decimals). The colour
stream is ``arkitscenes.rgb`` (``lowres_wide``, or ``wide`` / ``vga_wide``, each with its own ``*_intrinsics``
folder); a unit is one video.

- Depth: uint16 PNG in **millimetres**, 0 = no data (CUT3R ÷ 1000).
- RGB and depth may have **different resolutions** (``wide`` is 1920 × 1440, ``lowres_depth`` 256 × 192): the
  colour image is resized to the depth's size and K scaled with it exactly (``curate.geometry.resize``).
- Intrinsics: ``.pincam`` = one line ``width height fx fy cx cy`` for the colour stream.
- Pose: ``.traj`` lines ``t rx ry rz tx ty tz`` (axis-angle radians, metres). Although DATA.md calls it the
  camera position, the official loader (``TrajStringToMatrix``) and CUT3R treat it as **world → camera** and
  invert it; so does this adapter. The frame's pose is interpolated between the two nearest trajectory samples
  (slerp / linear); a frame more than ``max_pose_gap_s`` from any sample is an error row. The world is ARKit's
  gravity-aligned frame (y up): gravity is world −y. Captures may be portrait; they are kept as stored.
- Label sfm (RGB-D sensor), metric, domain indoor.
"""

from __future__ import annotations

import math
import posixpath
from collections.abc import Iterator

import numpy as np

from adapters import _io
from adapters._common import decode, frames, png_u16_depth, require_valid
from curate.codecs import decode_rgb
from curate.geometry import interpolate_pose, make_intrinsics, quaternion_to_matrix, resize
from curate.sample import FrameError, Sample

NAME = "arkitscenes"
VERSION = "1"
OPTIONS = {"rgb": "lowres_wide", "max_pose_gap_s": 0.05, "frame_stride": 1}


def list_units(root: str, options: dict) -> list[str]:
    return sorted(p.rsplit("/", 1)[0] for p in _io.glob(root, "*/*/lowres_wide.traj"))


def read_depth_mm(data: bytes) -> np.ndarray:
    """Millimetre PNG → metres, 0 → unknown."""
    return png_u16_depth(data, 0.001, 0)


def axis_angle_to_quaternion(r: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    axis = r / angle
    return np.array([math.cos(angle / 2), *(axis * math.sin(angle / 2))])


class Trajectory:
    """Camera-to-world poses from world→camera ``.traj`` lines, interpolated in time."""

    def __init__(self, text: str) -> None:
        rows = np.array([[float(v) for v in line.split()] for line in text.splitlines() if line.strip()])
        self.times = rows[:, 0]
        c2w = []
        for r in rows:
            q = axis_angle_to_quaternion(r[1:4])  # world → camera
            rotation_w2c = quaternion_to_matrix(*q)
            c2w.append((q * [1, -1, -1, -1], -rotation_w2c.T @ r[4:7]))  # the inverse: conjugate, −Rᵀt
        self.quaternions = np.stack([q for q, _ in c2w])
        self.translations = np.stack([t for _, t in c2w])

    def at(self, t: float, max_gap: float) -> np.ndarray:
        gap = float(np.min(np.abs(self.times - t)))
        if gap > max_gap:
            raise ValueError(f"no trajectory sample within {max_gap} s of t={t} (nearest {gap:.3f} s)")
        return interpolate_pose(self.times, self.quaternions, self.translations, t)


def read_unit(root: str, unit: str, options: dict) -> Iterator[Sample | FrameError]:
    video = posixpath.basename(unit)
    frames_dir = f"{unit}/{video}_frames"
    trajectory = Trajectory(_io.read_bytes(root, f"{unit}/lowres_wide.traj").decode())
    stream = options["rgb"]
    stamps = [p.rsplit("_", 1)[1][: -len(".png")] for p in _io.glob(root, f"{frames_dir}/lowres_depth/*.png")]
    jobs = []
    for stamp in stamps[:: max(1, int(options["frame_stride"]))]:
        key = f"{NAME}/{video}/{stream}/{stamp.replace('.', '_')}"
        jobs.append((key, video, lambda s=stamp, key=key: _sample(root, frames_dir, video, stream, s, key,
                                                                  trajectory, options)))
    yield from frames(jobs)


def _sample(root, frames_dir, video, stream, stamp, key, trajectory, options) -> Sample:
    pincam = f"{frames_dir}/{stream}_intrinsics/{video}_{stamp}.pincam"
    if not _io.exists(root, pincam):
        raise ValueError(f"{pincam} is missing")
    w, h, fx, fy, cx, cy = (float(v) for v in _io.read_bytes(root, pincam).decode().split())
    rgb = decode(root, f"{frames_dir}/{stream}/{video}_{stamp}.png", decode_rgb)
    if rgb.shape[:2] != (int(h), int(w)):
        raise ValueError(f"{stream}/{video}_{stamp}.png is {rgb.shape[1]}×{rgb.shape[0]}, the .pincam says {w}×{h}")
    depth_rel = f"{frames_dir}/lowres_depth/{video}_{stamp}.png"
    depth = require_valid(decode(root, depth_rel, read_depth_mm), depth_rel)
    k = make_intrinsics(fx, fy, cx, cy)
    if rgb.shape[:2] != depth.shape:  # colour at another resolution: bring it to the depth's, K exact
        rgb, _, k = resize(rgb, np.zeros(rgb.shape[:2], np.float32), k, depth.shape[1], depth.shape[0])
    pose = trajectory.at(float(stamp), options["max_pose_gap_s"])
    return Sample(key=key, rgb=rgb, depth=depth, intrinsics=k, label_type="sfm", metric=True, source=NAME,
                  scene=video, domain="indoor", cam_to_world=pose, gravity=pose[:3, :3].T @ np.array([0, -1.0, 0]),
                  lineage={"depth": depth_rel, "pincam": pincam, "adapter": f"{NAME} v{VERSION}"})
