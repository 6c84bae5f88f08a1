"""Mid-Air (montefiore-institute midair): synthetic drone flights; 1024 × 1024 views, float16-in-PNG maps.

Layout (dataset-formats.md §11; ``hdf5-depth_viewer.py``): ``ROOT/{environment}/{condition}/sensor_records.hdf5``
with one group per trajectory: ``{trajectory}/camera_data/{color_left, depth, stereo_disparity}`` (datasets of
image paths relative to the condition folder) and ``{trajectory}/groundtruth/{position, attitude}`` sampled
**4× faster** than the cameras (camera frame i ↔ ground-truth sample 4i). A unit is
``{environment}/{condition}/{trajectory}``.

- Maps are 16-bit PNGs whose bits are **float16** (read as uint16, reinterpreted).
- Depth: by default from the stereo disparity, planar by construction, as the authors' M4Depth loader does:
  ``depth = 512 / disparity``. ``--set midair.depth_from=depth`` reads the ``depth`` stream instead (float16
  metres), whose planar-or-distance nature is unverified.
- Intrinsics: fx = fy = cx = cy = W/2 (90° FOV, M4Depth).
- Pose: NED world and body (x forward, y right, z down), quaternion (w, x, y, z); the forward camera's OpenCV axes
  in the body are x_cv = y, y_cv = z, z_cv = x. The camera-to-body offset is not applied (unverified; sub-metre).
  Gravity is world +z (NED down). Label synthetic, metric, domain outdoor.
"""

from __future__ import annotations

import io
from collections.abc import Iterator

import numpy as np

from adapters import _io
from adapters._common import decode, disparity_to_depth, frames, png_float16, require_valid
from curate.codecs import decode_rgb
from curate.geometry import make_intrinsics, quaternion_to_matrix
from curate.sample import FrameError, Sample

NAME = "midair"
VERSION = "1"
CV_IN_BODY = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
DEPTH_FROM = ("disparity", "depth")
OPTIONS = {"depth_from": "disparity", "frame_stride": 1}


def _records(root: str, condition: str):
    import h5py

    return h5py.File(io.BytesIO(_io.read_bytes(root, f"{condition}/sensor_records.hdf5")), "r")


def list_units(root: str, options: dict) -> list[str]:
    units = []
    for path in _io.glob(root, "*/*/sensor_records.hdf5"):
        condition = path.rsplit("/", 1)[0]
        with _records(root, condition) as f:
            units += [f"{condition}/{name}" for name in f]
    return sorted(units)


def read_unit(root: str, unit: str, options: dict) -> Iterator[Sample | FrameError]:
    if options["depth_from"] not in DEPTH_FROM:
        raise ValueError(f"midair.depth_from {options['depth_from']!r}: choose one of {', '.join(DEPTH_FROM)}")
    condition, trajectory = unit.rsplit("/", 1)
    with _records(root, condition) as f:
        group = f[trajectory]
        colour = [p.decode() if isinstance(p, bytes) else str(p) for p in group["camera_data/color_left"][()]]
        stream = "stereo_disparity" if options["depth_from"] == "disparity" else "depth"
        maps = [p.decode() if isinstance(p, bytes) else str(p) for p in group[f"camera_data/{stream}"][()]]
        positions = np.asarray(group["groundtruth/position"])
        attitudes = np.asarray(group["groundtruth/attitude"])
    scene = unit.replace("/", "_")
    jobs = []
    for i in range(0, len(colour), max(1, int(options["frame_stride"]))):
        key = f"{NAME}/{scene}/color_left/{i:06d}"
        jobs.append((key, scene, lambda i=i, key=key: _sample(root, condition, scene, i, key, colour, maps,
                                                              positions, attitudes, options)))
    yield from frames(jobs)


def _sample(root, condition, scene, i, key, colour, maps, positions, attitudes, options) -> Sample:
    if 4 * i >= len(positions):
        raise ValueError(f"frame {i} has no ground truth sample {4 * i}")
    rgb = decode(root, f"{condition}/{colour[i]}", decode_rgb)
    raw = decode(root, f"{condition}/{maps[i]}", png_float16)
    depth = disparity_to_depth(raw, 512.0) if options["depth_from"] == "disparity" else raw
    depth = require_valid(np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32),
                          f"{condition}/{maps[i]}")
    h, w = depth.shape
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(*attitudes[4 * i]) @ CV_IN_BODY
    pose[:3, 3] = positions[4 * i]
    return Sample(key=key, rgb=rgb, depth=depth, intrinsics=make_intrinsics(w / 2, w / 2, w / 2, h / 2),
                  label_type="synthetic", metric=True, source=NAME, scene=scene, domain="outdoor", cam_to_world=pose,
                  gravity=pose[:3, :3].T @ np.array([0.0, 0.0, 1.0]),
                  lineage={"image": f"{condition}/{colour[i]}", "map": f"{condition}/{maps[i]}",
                           "adapter": f"{NAME} v{VERSION}"})
