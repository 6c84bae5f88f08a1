"""Waymo v2 on small Parquet components written here in the real schema, from a known scene: a wall at a known
distance in front of the car. The tests check depth against that truth, and that the shipped (rolling-shutter)
pixel positions, the distortion and the per-pixel LiDAR poses are honoured."""

import math

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from adapters import waymo
from curate.codecs import encode_rgb

SEG = "1234567890_1000_000_1020_000"
WALL_X = 30.0  # world x of the wall
CAM_T = np.array([1.5, 0.1, 1.6])  # FRONT camera position in the vehicle frame (Waymo axes: x fwd, y left, z up)
LIDAR_T = np.array([0.0, 0.0, 2.0])
K = dict(f_u=400.0, f_v=401.0, c_u=320.3, c_v=240.7)
W, H = 640, 480
FRAMES = (1_000_000, 1_100_000)
VEHICLE_X = {FRAMES[0]: 0.0, FRAMES[1]: 1.0}


def transform(translation) -> list[float]:
    m = np.eye(4)
    m[:3, 3] = translation
    return m.ravel().tolist()


def lidar_rays(h=16, w=300):
    incl = np.linspace(-0.3, 0.1, h)  # ascending, as Waymo stores them
    az = ((w - np.arange(w) - 0.5) / w * 2 - 1) * math.pi  # identity extrinsic: no azimuth correction
    rows = incl[::-1]
    d = np.stack([np.cos(rows)[:, None] * np.cos(az)[None], np.cos(rows)[:, None] * np.sin(az)[None],
                  np.broadcast_to(np.sin(rows)[:, None], (h, w))], -1)
    return incl, d


def write(table_rows: list[dict], path):
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(table_rows), path)


def build(root, *, distortion=(0.0,) * 5, shift_px=0.0, spin_x=None, drop=(), no_returns=False, cameras=(1, 2)):
    """Write one segment. ``shift_px`` moves the shipped pixel positions (as rolling shutter does); ``spin_x``
    makes the LiDAR measure frame 1 from vehicle x = spin_x and ships the matching lidar_pose."""
    base = root / "training"
    incl, rays = lidar_rays()
    k = np.array([[K["f_u"], 0, K["c_u"]], [0, K["f_v"], K["c_v"]], [0, 0, 1.0]])
    rows = {c: [] for c in waymo.COMPONENTS + ("lidar_pose",)}
    for cam in cameras:
        rows["camera_calibration"].append({
            "key.segment_context_name": SEG, "key.camera_name": cam,
            **{f"[CameraCalibrationComponent].intrinsic.{n}": v for n, v in K.items()},
            **{f"[CameraCalibrationComponent].intrinsic.{n}": float(v)
               for n, v in zip(("k1", "k2", "p1", "p2", "k3"), distortion, strict=True)},
            "[CameraCalibrationComponent].extrinsic.transform": transform(CAM_T),
            "[CameraCalibrationComponent].width": W, "[CameraCalibrationComponent].height": H})
    rows["lidar_calibration"].append({
        "key.segment_context_name": SEG, "key.laser_name": 1,
        "[LiDARCalibrationComponent].extrinsic.transform": transform(LIDAR_T),
        "[LiDARCalibrationComponent].beam_inclination.values": incl.tolist(),
        "[LiDARCalibrationComponent].beam_inclination.min": float(incl[0]),
        "[LiDARCalibrationComponent].beam_inclination.max": float(incl[-1])})
    rng = np.random.default_rng(0)
    for t in FRAMES:
        x_frame = VEHICLE_X[t]
        x_measured = spin_x if (spin_x is not None and t == FRAMES[1]) else x_frame
        rows["vehicle_pose"].append({"key.segment_context_name": SEG, "key.frame_timestamp_micros": t,
                                     "[VehiclePoseComponent].world_from_vehicle.transform": transform([x_frame, 0, 0])})
        for cam in (1, 2):
            image = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
            rows["camera_image"].append({"key.segment_context_name": SEG, "key.frame_timestamp_micros": t,
                                         "key.camera_name": cam, "[CameraImageComponent].image": encode_rgb(image),
                                         "[CameraImageComponent].pose.transform": transform([x_frame, 0, 0])})
        with np.errstate(divide="ignore"):
            ranges = np.where(rays[..., 0] > 0.05, (WALL_X - x_measured - LIDAR_T[0]) / rays[..., 0], -1.0)
        if no_returns:
            ranges[:] = -1.0
        points = LIDAR_T + rays * ranges[..., None] + [x_measured - x_frame, 0, 0]  # vehicle frame of the frame
        proj = np.zeros(ranges.shape + (6,))
        cam_pts = (points - CAM_T) @ waymo.WAYMO_TO_OPENCV.T
        front = (ranges > 0) & (cam_pts[..., 2] > 0.1)
        uv, _ = cv2.projectPoints(cam_pts[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, np.array(distortion))
        u, v = uv[:, 0, 0] + 0.5 + shift_px, uv[:, 0, 1] + 0.5  # Waymo: pixel 0 is the left edge of the first pixel
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        block = np.zeros((front.sum(), 6))
        block[inside, 0], block[inside, 1], block[inside, 2] = 1, u[inside], v[inside]
        proj[front] = block
        image4 = np.stack([ranges, np.ones_like(ranges), np.zeros_like(ranges), np.zeros_like(ranges)], -1)
        rows["lidar"].append({
            "key.segment_context_name": SEG, "key.frame_timestamp_micros": t, "key.laser_name": 1,
            "[LiDARComponent].range_image_return1.values": image4.ravel().astype(np.float32).tolist(),
            "[LiDARComponent].range_image_return1.shape": list(image4.shape),
            "[LiDARComponent].range_image_return2.values": np.full(image4.size, -1.0, np.float32).tolist(),
            "[LiDARComponent].range_image_return2.shape": list(image4.shape)})
        rows["lidar_camera_projection"].append({
            "key.segment_context_name": SEG, "key.frame_timestamp_micros": t, "key.laser_name": 1,
            "[LiDARCameraProjectionComponent].range_image_return1.values": proj.ravel().astype(np.float32).tolist(),
            "[LiDARCameraProjectionComponent].range_image_return1.shape": list(proj.shape),
            "[LiDARCameraProjectionComponent].range_image_return2.values": np.zeros(proj.size, np.float32).tolist(),
            "[LiDARCameraProjectionComponent].range_image_return2.shape": list(proj.shape)})
        if spin_x is not None:
            pose = np.zeros(ranges.shape + (6,))
            pose[..., 3] = x_measured
            rows["lidar_pose"].append({
                "key.segment_context_name": SEG, "key.frame_timestamp_micros": t, "key.laser_name": 1,
                "[LiDARPoseComponent].range_image_return1.values": pose.ravel().tolist(),
                "[LiDARPoseComponent].range_image_return1.shape": list(pose.shape),
                "[LiDARPoseComponent].range_image_return2.values": pose.ravel().tolist(),
                "[LiDARPoseComponent].range_image_return2.shape": list(pose.shape)})
    for component, table in rows.items():
        if table and component not in drop:
            write(table, base / component / f"{SEG}.parquet")
    return str(root)


def front_samples(root, **options):
    (unit,) = waymo.list_units(root, waymo.OPTIONS)
    return [s for s in waymo.read_unit(root, unit, {**waymo.OPTIONS, "cameras": ["FRONT"], **options})]


def truth(t):
    return WALL_X - VEHICLE_X[t] - CAM_T[0]  # OpenCV z of the wall = its distance ahead of the camera


def test_depth_is_the_walls_distance_and_pose_is_opencv(tmp_path):
    samples = front_samples(build(tmp_path))
    assert [s.key for s in samples] == [f"waymo/{SEG}/FRONT/{t}" for t in FRAMES]
    for s, t in zip(samples, FRAMES, strict=True):
        s.validate()
        valid = np.isfinite(s.depth)
        assert valid.sum() > 300 and s.label_type == "lidar" and s.domain == "driving"
        np.testing.assert_allclose(s.depth[valid], truth(t), atol=1e-3)
        assert np.allclose(s.cam_to_world[:3, 2], [1, 0, 0])  # optical axis = vehicle forward = world +x here
        assert np.allclose(s.gravity, [0, 1, 0])  # "down" is image +y
        assert np.allclose(s.cam_to_world[:3, 3], CAM_T + [VEHICLE_X[t], 0, 0])


def test_distortion_is_removed_from_positions_and_image(tmp_path):
    distortion = (-0.12, 0.03, 0.002, -0.001, 0.0)
    straight = front_samples(build(tmp_path / "a"))
    bent = front_samples(build(tmp_path / "b", distortion=distortion))
    # the undistorted positions of the distorted shipped projections land where the straight camera puts them
    overlap = np.isfinite(straight[0].depth) & np.isfinite(bent[0].depth)
    assert overlap.sum() > 0.8 * np.isfinite(straight[0].depth).sum()
    np.testing.assert_allclose(bent[0].depth[np.isfinite(bent[0].depth)], truth(FRAMES[0]), atol=1e-3)
    assert bent[0].lineage["distortion"] == list(distortion)


def test_shipped_rolling_shutter_positions_are_used_not_a_rigid_projection(tmp_path):
    rigid = front_samples(build(tmp_path / "a"))[0]
    shifted = front_samples(build(tmp_path / "b", shift_px=3.0))[0]
    rows, cols = np.nonzero(np.isfinite(rigid.depth))
    rows_s, cols_s = np.nonzero(np.isfinite(shifted.depth))
    assert abs(cols_s.mean() - cols.mean() - 3.0) < 0.5 and abs(rows_s.mean() - rows.mean()) < 0.5


def test_per_pixel_lidar_poses_put_points_in_the_frames_vehicle_frame(tmp_path):
    samples = front_samples(build(tmp_path, spin_x=1.2))  # frame 1 measured 0.2 m further along
    valid = np.isfinite(samples[1].depth)
    np.testing.assert_allclose(samples[1].depth[valid], truth(FRAMES[1]), atol=1e-3)


def test_missing_component_camera_calibration_and_returns_are_error_rows(tmp_path):
    items = front_samples(build(tmp_path / "a", drop=("lidar_camera_projection",)))
    assert len(items) == 1 and "lidar_camera_projection" in items[0].reason
    (unit,) = waymo.list_units(build(tmp_path / "b", cameras=(1,)), waymo.OPTIONS)
    items = list(waymo.read_unit(str(tmp_path / "b"), unit, {**waymo.OPTIONS, "cameras": ["FRONT", "FRONT_LEFT"]}))
    assert [type(i).__name__ for i in items] == ["Sample", "FrameError"] * 2
    assert items[1].reason.startswith("missing_calibration") and "FRONT_LEFT" in items[1].reason
    items = front_samples(build(tmp_path / "c", no_returns=True))
    assert all("no LiDAR return" in i.reason for i in items)


def test_inclinations_of_a_uniform_laser_are_half_bin_centres():
    rows = waymo.inclinations({"beam_inclination.values": None, "beam_inclination.min": -1.0,
                               "beam_inclination.max": 1.0}, 4)
    assert rows.tolist() == [0.75, 0.25, -0.25, -0.75]  # row 0 is the top beam
    with pytest.raises(ValueError, match="3 beam inclinations"):
        waymo.inclinations({"beam_inclination.values": [0.1, 0.2, 0.3]}, 4)
