"""Waymo Open Dataset v2 (Parquet components): every camera image with sparse metric planar depth from the LiDAR.

Layout ``ROOT/{split}/{component}/{segment}.parquet`` (tutorial_v2); a unit is one segment (``split/segment``).
Components read, with column projection and a row filter on ``key.frame_timestamp_micros`` so that one frame
never loads a whole segment: ``camera_image`` (JPEG, ``pose.transform`` = world_from_vehicle at the image),
``camera_calibration`` (``intrinsic.f_u f_v c_u c_v k1 k2 p1 p2 k3``, ``extrinsic.transform`` = camera →
vehicle, ``width``, ``height``), ``lidar`` (range images, both returns, [H, W, 4], channel 0 = range),
``lidar_calibration`` (``extrinsic.transform``, ``beam_inclination.values`` or ``.min/.max``),
``lidar_camera_projection`` ([H, W, 6]: camera, x, y, camera, x, y per return pixel, computed by Waymo **with
rolling-shutter compensation**), ``vehicle_pose`` (``world_from_vehicle.transform``), and ``lidar_pose`` when
present (per-pixel [roll, pitch, yaw, x, y, z] world_from_vehicle of the TOP lidar during its spin).

Conversions (dataset-formats.md §5, waymo-open-dataset ``range_image_utils``):
- Range image → points: row r has inclination ``reverse(beam_inclination)[r]`` (uniform lasers: half-bin
  centres of [min, max]); column c has azimuth ``((W − c − 0.5) / W · 2 − 1) · π − atan2(E[1,0], E[0,0])``;
  range ≤ 0 is no return; sensor → vehicle by the laser extrinsic E; with ``lidar_pose``, each point goes through
  its pixel's world pose and back into the vehicle frame at the frame's pose.
- Pixel positions come from the shipped projections, not from a rigid pinhole projection (rolling shutter).
  Waymo's pixel 0 is the left edge of the first pixel, so u = x − 0.5 in OpenCV's centre convention.
- Images are undistorted to the pinhole K (same f, c) with OpenCV; the projected positions are undistorted
  the same way (``cv2.undistortPoints``).
- Waymo camera axes are x forward, y left, z up; OpenCV's are x right, y down, z forward:
  ``p_cv = [[0,−1,0],[0,0,−1],[1,0,0]] · p_waymo``. Depth = OpenCV camera z; nearest point wins per pixel.
- Label ``lidar``, metric, domain ``driving``; ``cam_to_world`` from the image's pose and the extrinsic, world
  frame gravity-aligned (z up).
"""

from __future__ import annotations

import math
import posixpath
from collections.abc import Iterator

import numpy as np

from adapters import _io
from curate.codecs import CodecError, decode_rgb
from curate.geometry import make_intrinsics, splat_depth, transform_points, undistort_image, undistort_pixels
from curate.sample import FrameError, Sample

NAME = "waymo"
VERSION = "1"
CAMERAS = {"FRONT": 1, "FRONT_LEFT": 2, "FRONT_RIGHT": 3, "SIDE_LEFT": 4, "SIDE_RIGHT": 5}
COMPONENTS = ("camera_image", "camera_calibration", "lidar", "lidar_calibration", "lidar_camera_projection",
              "vehicle_pose")
OPTIONS = {"cameras": list(CAMERAS), "frame_stride": 1, "returns": [1, 2], "min_depth_m": 0.5}
WAYMO_TO_OPENCV = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
KEY_T, KEY_CAM, KEY_LASER = "key.frame_timestamp_micros", "key.camera_name", "key.laser_name"


def list_units(root: str, options: dict) -> list[str]:
    found = _io.glob(root, "*/camera_image/*.parquet")
    return sorted(f"{p.split('/')[0]}/{posixpath.basename(p)[: -len('.parquet')]}" for p in found)


def _path(unit: str, component: str) -> str:
    split, segment = unit.split("/", 1)
    return f"{split}/{component}/{segment}.parquet"


def _read(root, unit, component, columns, timestamp=None) -> dict:
    import pyarrow.parquet as pq

    filters = [(KEY_T, "=", int(timestamp))] if timestamp is not None else None
    fs, _ = _io.filesystem(root)
    return pq.read_table(_io.full(root, _path(unit, component)), columns=columns, filters=filters,
                         filesystem=fs).to_pydict()


def _matrix(values) -> np.ndarray:
    return np.asarray(values, np.float64).reshape(4, 4)


# ---------------------------------------------------------------------------------------------- range images


def inclinations(calibration: dict, height: int) -> np.ndarray:
    """Per-row beam inclination (radians), row 0 = the top beam."""
    values = calibration.get("beam_inclination.values")
    if values is None or len(values) == 0:
        low, high = calibration["beam_inclination.min"], calibration["beam_inclination.max"]
        values = low + (np.arange(height) + 0.5) / height * (high - low)
    values = np.asarray(values, np.float64)
    if values.shape != (height,):
        raise ValueError(f"{len(values)} beam inclinations for a range image of {height} rows")
    return values[::-1]


def range_image_points(ranges: np.ndarray, calibration: dict) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle-frame points (N×3) of the returns of an H×W range image, and their flat pixel indices."""
    h, w = ranges.shape
    extrinsic = _matrix(calibration["extrinsic.transform"])
    azimuth = ((w - np.arange(w) - 0.5) / w * 2 - 1) * math.pi - math.atan2(extrinsic[1, 0], extrinsic[0, 0])
    inclination = inclinations(calibration, h)
    pixels = np.flatnonzero(ranges.ravel() > 0)
    rows, cols = np.divmod(pixels, w)
    r = ranges.ravel()[pixels]
    cos_i = np.cos(inclination)[rows]
    xyz = np.stack([cos_i * np.cos(azimuth)[cols] * r, cos_i * np.sin(azimuth)[cols] * r,
                    np.sin(inclination)[rows] * r], axis=1)
    return transform_points(extrinsic, xyz), pixels


def euler_to_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """N×3×3 rotations R = Rz(yaw)·Ry(pitch)·Rx(roll) (Waymo's transform_utils.get_rotation_matrix)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def apply_pixel_poses(points: np.ndarray, pixels: np.ndarray, pixel_pose: np.ndarray, world_from_vehicle):
    """Points taken at each pixel's time (vehicle frame then) → the vehicle frame at the frame's pose."""
    pose = pixel_pose.reshape(-1, 6)[pixels]
    rotation = euler_to_matrix(pose[:, 0], pose[:, 1], pose[:, 2])
    world = np.einsum("nij,nj->ni", rotation, points) + pose[:, 3:6]
    return transform_points(np.linalg.inv(world_from_vehicle), world)


# -------------------------------------------------------------------------------------------------- a frame


class Segment:
    """The per-segment tables that are small (calibrations, poses, frame list), read once."""

    def __init__(self, root: str, unit: str) -> None:
        missing = [c for c in COMPONENTS if not _io.exists(root, _path(unit, c))]
        if missing:
            raise FileNotFoundError(f"segment {unit} lacks component(s) {', '.join(missing)}")
        cam = "[CameraCalibrationComponent]."
        table = _read(root, unit, "camera_calibration", None)
        self.cameras = {}
        for i, name in enumerate(table[KEY_CAM]):
            k = make_intrinsics(*(table[cam + f"intrinsic.{x}"][i] for x in ("f_u", "f_v", "c_u", "c_v")))
            distortion = np.array([table[cam + f"intrinsic.{x}"][i] for x in ("k1", "k2", "p1", "p2", "k3")])
            self.cameras[int(name)] = (k, distortion, _matrix(table[cam + "extrinsic.transform"][i]),
                                       int(table[cam + "width"][i]), int(table[cam + "height"][i]))
        lid = "[LiDARCalibrationComponent]."
        table = _read(root, unit, "lidar_calibration", None)
        self.lasers = {int(name): {k[len(lid):]: table[k][i] for k in table if k.startswith(lid)}
                       for i, name in enumerate(table[KEY_LASER])}
        table = _read(root, unit, "vehicle_pose", [KEY_T, "[VehiclePoseComponent].world_from_vehicle.transform"])
        self.poses = {int(t): _matrix(m) for t, m in zip(table[KEY_T], table[
            "[VehiclePoseComponent].world_from_vehicle.transform"], strict=True)}
        self.frames = sorted({int(t) for t in _read(root, unit, "camera_image", [KEY_T])[KEY_T]})
        self.has_lidar_pose = _io.exists(root, _path(unit, "lidar_pose"))


def frame_points(root: str, unit: str, segment: Segment, t: int, returns: list[int]):
    """Per return: vehicle-frame points and their (camera, x, y) projections, for every laser of a frame."""
    lidar = _read(root, unit, "lidar", None, t)
    projection = _read(root, unit, "lidar_camera_projection", None, t)
    pixel_pose = _read(root, unit, "lidar_pose", None, t) if segment.has_lidar_pose else None
    out = []
    for i, laser in enumerate(lidar[KEY_LASER]):
        j = projection[KEY_LASER].index(laser) if laser in projection[KEY_LASER] else None
        for r in returns:
            col = f"range_image_return{r}"
            ranges = np.asarray(lidar[f"[LiDARComponent].{col}.values"][i], np.float64).reshape(
                lidar[f"[LiDARComponent].{col}.shape"][i])[..., 0]
            points, pixels = range_image_points(ranges, segment.lasers[int(laser)])
            if pixel_pose is not None and laser in pixel_pose[KEY_LASER]:
                p = pixel_pose[KEY_LASER].index(laser)
                poses = np.asarray(pixel_pose[f"[LiDARPoseComponent].{col}.values"][p], np.float64)
                points = apply_pixel_poses(points, pixels, poses, segment.poses[t])
            if j is None:
                continue
            proj = np.asarray(projection[f"[LiDARCameraProjectionComponent].{col}.values"][j], np.float64)
            out.append((points, proj.reshape(-1, 6)[pixels]))
    return out


def by_camera(points_and_projections) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Vehicle-frame points with their shipped (x, y) positions, grouped by the camera they project into (each
    point can project into two cameras)."""
    grouped: dict[int, list] = {}
    for points, proj in points_and_projections:
        for slot in (0, 3):
            ids = proj[:, slot].astype(np.int8)
            x, y = proj[:, slot + 1], proj[:, slot + 2]
            for camera in CAMERAS.values():
                rows = np.flatnonzero(ids == camera)
                if rows.size:
                    grouped.setdefault(camera, []).append((points[rows], x[rows], y[rows]))
    return {c: tuple(np.concatenate([part[i] for part in parts]) for i in range(3)) for c, parts in grouped.items()}


def camera_depth(grouped: dict, camera: int, calibration, min_depth: float) -> np.ndarray:
    """Sparse planar depth in the undistorted image of one camera, from the shipped pixel positions
    (``grouped`` from `by_camera`)."""
    k, distortion, extrinsic, width, height = calibration
    if camera not in grouped:
        return np.full((height, width), np.nan, np.float32)
    points, x, y = grouped[camera]
    camera_from_vehicle = WAYMO_TO_OPENCV @ np.linalg.inv(extrinsic)[:3]
    z = points @ camera_from_vehicle[2, :3] + camera_from_vehicle[2, 3]  # OpenCV z = Waymo camera x
    u, v = x - 0.5, y - 0.5  # Waymo's pixel 0 is the first pixel's left edge; OpenCV's is its centre
    if np.any(distortion):
        u, v = undistort_pixels(u, v, k, distortion, k)
    return splat_depth(u, v, z, height, width, min_depth=min_depth)


def read_unit(root: str, unit: str, options: dict) -> Iterator[Sample | FrameError]:
    segment_name = unit.split("/", 1)[1]
    try:
        segment = Segment(root, unit)
    except (OSError, KeyError, ValueError) as exc:
        yield FrameError(f"{NAME}/{segment_name}", f"missing_component: {exc}", scene=segment_name)
        return
    wanted = {name: CAMERAS[name] for name in options["cameras"]}
    for t in segment.frames[:: max(1, int(options["frame_stride"]))]:
        try:
            images = _read(root, unit, "camera_image", [KEY_CAM, "[CameraImageComponent].image",
                                                        "[CameraImageComponent].pose.transform"], t)
            points = by_camera(frame_points(root, unit, segment, t, list(options["returns"])))
        except (OSError, KeyError, ValueError) as exc:
            yield FrameError(f"{NAME}/{segment_name}/frame/{t}", f"frame_error: {exc}", scene=segment_name)
            continue
        for camera_name, camera in wanted.items():
            key = f"{NAME}/{segment_name}/{camera_name}/{t}"
            if camera not in segment.cameras:
                yield FrameError(key, f"missing_calibration: camera {camera_name} has no camera_calibration row",
                                 scene=segment_name)
                continue
            if camera not in images[KEY_CAM]:
                yield FrameError(key, f"missing_image: no camera_image row for {camera_name}", scene=segment_name)
                continue
            i = images[KEY_CAM].index(camera)
            try:
                yield _sample(key, segment_name, camera_name, segment.cameras[camera], points, camera, images, i,
                              options)
            except (ValueError, CodecError) as exc:
                yield FrameError(key, f"frame_error: {exc}", scene=segment_name)


def _sample(key, segment_name, camera_name, calibration, points, camera, images, i, options) -> Sample:
    k, distortion, extrinsic, width, height = calibration
    jpeg = images["[CameraImageComponent].image"][i]
    rgb = decode_rgb(jpeg)
    if rgb.shape[:2] != (height, width):
        raise ValueError(f"{camera_name} image is {rgb.shape[1]}×{rgb.shape[0]}, calibration says {width}×{height}")
    if np.any(distortion):
        rgb, _ = undistort_image(rgb, k, distortion)
    depth = camera_depth(points, camera, calibration, options["min_depth_m"])
    if not np.isfinite(depth).any():
        raise ValueError(f"no LiDAR return projects into {camera_name}")
    to_waymo_axes = np.eye(4)
    to_waymo_axes[:3, :3] = WAYMO_TO_OPENCV.T
    cam_to_world = _matrix(images["[CameraImageComponent].pose.transform"][i]) @ extrinsic @ to_waymo_axes
    return Sample(
        key=key, rgb=rgb, depth=depth, intrinsics=k, label_type="lidar", metric=True, source=NAME,
        scene=segment_name, domain="driving", cam_to_world=cam_to_world,
        gravity=cam_to_world[:3, :3].T @ np.array([0.0, 0.0, -1.0]),
        lineage={"segment": segment_name, "camera": camera_name, "image_bytes": len(jpeg),
                 "distortion": distortion.tolist(), "adapter": f"{NAME} v{VERSION}"},
    )
