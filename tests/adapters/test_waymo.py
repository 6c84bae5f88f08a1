"""Waymo v2 against Waymo's own specification and camera model (see `tests.adapters.waymo_spec` for every citation).

Two segments, both in the official v2 columns, Arrow types and layout, ``lidar_pose`` with return 1 only:
- ``data/waymo_v2/``: written once by Waymo's own pip package (its component dataclasses, its range-image code, its
  compiled ``world_to_image`` op for the shipped projections and the expected depths; ``make_fixture.py``);
- one written here: a vehicle translating and rotating about all three axes, five cameras (all four readout
  directions and a global shutter, two with lens distortion), projections and depths from `waymo_spec.CameraModel`,
  a transcription of ``camera_model.cc``.
``curate run --source waymo`` on both must store, at each shipped pixel, the capture-time depth Waymo's model gives
(within 1 cm + half the float16 step of the stored EXR), with K = (f_u, f_v, c_u − 0.5, c_v − 0.5).
"""

from __future__ import annotations

import glob
import math
import os
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from adapters import waymo
from curate.sample import Sample
from sharding.format import iter_shard
from tests.adapters import waymo_spec as spec
from tests.conftest import run_cli

OFFICIAL = os.path.join(os.path.dirname(__file__), "data", "waymo_v2")
OFFICIAL_SEGMENT = "9876543210987654321_1000_000_1020_000"
SEG = "1234567890123456789_1000_000_1020_000"
FRAMES = (1557000000100000, 1557000000200000, 1557000000300000)
W, H = 128, 80
INTRINSIC = (110.0, 111.0, 64.3, 40.6)
# camera → yaw, pitch, roll (camera → vehicle, Waymo axes), translation, readout direction, k1 k2 p1 p2 k3
CAMS = {1: (0.0, 0.03, -0.01, (1.5, 0.0, 1.9), spec.LEFT_TO_RIGHT, (0, 0, 0, 0, 0)),
        2: (0.8, -0.02, 0.02, (1.4, 0.4, 1.9), spec.RIGHT_TO_LEFT, (-0.06, 0.015, 0.0008, -0.0006, 0.001)),
        3: (-0.8, 0.01, -0.02, (1.4, -0.4, 1.9), spec.GLOBAL_SHUTTER, (0, 0, 0, 0, 0)),
        4: (1.6, 0.02, 0.03, (1.0, 0.9, 1.8), spec.TOP_TO_BOTTOM, (0, 0, 0, 0, 0)),
        5: (-1.6, -0.03, 0.01, (1.0, -0.9, 1.8), spec.BOTTOM_TO_TOP, (-0.05, 0.01, 0.0, 0.0, 0.0))}
NAMES = {v: k for k, v in waymo.CAMERAS.items()}
VELOCITY, OMEGA = np.array([11.0, 4.0, 0.8]), np.array([0.5, -0.35, 0.6])  # world m/s; vehicle-frame rad/s
OPENCV_FROM_WAYMO = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # x fwd y left z up → OpenCV


def vehicle_pose(t: float) -> np.ndarray:
    """world_from_vehicle at time t (s): constant world velocity, constant body-frame angular velocity."""
    tau = t - FRAMES[0] / 1e6
    rotation = spec.rz(0.7) @ spec.ry(0.02) @ spec.rx(-0.01) @ spec.rotation_exp(OMEGA * tau)
    return spec.rigid(rotation, np.array([1520.0, -880.0, 14.0]) + VELOCITY * tau)


def extrinsic(camera: int) -> np.ndarray:
    yaw, pitch, roll, translation, *_ = CAMS[camera]
    return spec.rigid(spec.rotation_from_rpy(roll, pitch, yaw), translation)


def exposure(camera: int, t_frame: float) -> dict:
    """The image's pose time, shutter and readout (seconds): cameras fire one after another as the lidar turns."""
    pose_timestamp = t_frame + 0.011 * camera
    trigger, shutter = pose_timestamp - 0.019, 0.004 + 0.001 * camera
    return dict(pose=vehicle_pose(pose_timestamp), v=VELOCITY, w=OMEGA, pose_timestamp=pose_timestamp,
                shutter=shutter, trigger=trigger, done=trigger + shutter + 0.031)


def model(camera: int, t_frame: float, direction=None) -> spec.CameraModel:
    m = spec.CameraModel([*INTRINSIC, *CAMS[camera][5]], extrinsic(camera), W, H,
                         CAMS[camera][4] if direction is None else direction)
    e = exposure(camera, t_frame)
    m.prepare(e["pose"], e["v"], e["w"], e["pose_timestamp"], e["shutter"], e["trigger"], e["done"])
    return m


LASERS = {1: dict(shape=(16, 360), extrinsic=spec.rigid(spec.rotation_from_rpy(0.0, 0.01, 0.03), (1.2, 0.0, 2.2)),
                  inclination=np.linspace(-0.32, 0.06, 16) + np.sin(np.arange(16)) * 0.003),
          2: dict(shape=(4, 60), extrinsic=spec.rigid(spec.rotation_from_rpy(0.0, 0.05, 0.0), (4.0, 0.0, 0.6)),
                  inclination=None, low=-0.4, high=0.3)}


def build(root, *, drop=(), cameras=tuple(CAMS), readout=None, no_returns=False) -> tuple[str, dict]:
    """Write the segment under ROOT/training; returns (root, truth) with truth[(t, camera)] = list of
    (x, y, depth, u_d, v_d, capture-time camera point, world point) of every shipped projection."""
    rng = np.random.default_rng(7)
    rows = {c: [] for c in spec.SCHEMAS}
    readout = readout or {}
    for c in cameras:
        rows["camera_calibration"].append({
            "key.segment_context_name": SEG, "key.camera_name": c,
            **{spec.CALIBRATION + f"intrinsic.{n}": v for n, v in zip(
                ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3"), (*INTRINSIC, *CAMS[c][5]), strict=True)},
            spec.CALIBRATION + "extrinsic.transform": extrinsic(c).ravel().tolist(), spec.CALIBRATION + "width": W,
            spec.CALIBRATION + "height": H, spec.CALIBRATION + "rolling_shutter_direction": readout.get(c, CAMS[c][4])})
    for laser, spec_ in LASERS.items():
        incl = spec_["inclination"]
        rows["lidar_calibration"].append({
            "key.segment_context_name": SEG, "key.laser_name": laser,
            "[LiDARCalibrationComponent].extrinsic.transform": spec_["extrinsic"].ravel().tolist(),
            "[LiDARCalibrationComponent].beam_inclination.min": spec_.get("low", None if incl is None else incl[0]),
            "[LiDARCalibrationComponent].beam_inclination.max": spec_.get("high", None if incl is None else incl[-1]),
            "[LiDARCalibrationComponent].beam_inclination.values": None if incl is None else incl.tolist()})
    truth = {}
    for t_us in FRAMES:
        t = t_us / 1e6
        frame_pose = vehicle_pose(t)
        rows["vehicle_pose"].append({
            "key.segment_context_name": SEG, "key.frame_timestamp_micros": t_us,
            "[VehiclePoseComponent].world_from_vehicle.transform": frame_pose.ravel().tolist()})
        models = {c: model(c, t) for c in CAMS}
        for c in CAMS:
            e = exposure(c, t)
            rows["camera_image"].append({
                "key.segment_context_name": SEG, "key.frame_timestamp_micros": t_us, "key.camera_name": c,
                spec.IMAGE + "image": spec.jpeg(rng, W, H), spec.IMAGE + "pose.transform": e["pose"].ravel().tolist(),
                **{spec.IMAGE + f"velocity.{kind}_velocity.{a}": float(x) for kind, vector in
                   (("linear", VELOCITY), ("angular", OMEGA)) for a, x in zip("xyz", vector, strict=True)},
                spec.IMAGE + "pose_timestamp": e["pose_timestamp"],
                spec.IMAGE + "rolling_shutter_params.shutter": e["shutter"],
                spec.IMAGE + "rolling_shutter_params.camera_trigger_time": e["trigger"],
                spec.IMAGE + "rolling_shutter_params.camera_readout_done_time": e["done"]})
        for laser, spec_ in LASERS.items():
            _lidar_rows(rows, rng, laser, spec_, t_us, frame_pose, models, truth, no_returns)
    for component, table in rows.items():
        if table and component not in drop:
            spec.write_component(root, "training", component, SEG, table)
    return str(root), truth


def _lidar_rows(rows, rng, laser, spec_, t_us, frame_pose, models, truth, no_returns):
    h, w = spec_["shape"]
    t = t_us / 1e6
    key = {"key.segment_context_name": SEG, "key.frame_timestamp_micros": t_us, "key.laser_name": laser}
    incl = spec_["inclination"]
    if incl is None:  # range_image_utils.py:699-718, reversed (lidar_utils.py:104)
        incl = spec_["low"] + (np.arange(h) + 0.5) / h * (spec_["high"] - spec_["low"])
    world_from_pixel = None
    if laser == 1:  # the TOP lidar turns through the frame: per-column vehicle poses, float32 as stored
        poses = np.zeros((h, w, 6), np.float32)
        for col in range(w):
            m = vehicle_pose(t - 0.05 + (col + 0.5) / w * 0.1)
            poses[:, col] = [*spec.roll_pitch_yaw(m[:3, :3]), *m[:3, 3]]
        rows["lidar_pose"].append({**key, "[LiDARPoseComponent].range_image_return1.values": poses.ravel().tolist(),
                                   "[LiDARPoseComponent].range_image_return1.shape": [h, w, 6]})
        p = poses.astype(np.float64).reshape(-1, 6)
        per_column = np.stack([spec.rotation_from_rpy(*q[:3]) for q in p[:w]])  # row 0's poses are every row's
        world_from_pixel = (np.broadcast_to(per_column, (h, w, 3, 3)).reshape(-1, 3, 3), p[:, 3:])
    lidar, projection = dict(key), dict(key)
    for r in (1, 2):
        ranges = rng.uniform(4.0, 60.0, (h, w)).astype(np.float32)
        ranges[rng.random((h, w)) < (0.1 if r == 1 else 0.8)] = -1.0
        if no_returns:
            ranges[:] = -1.0
        image4 = np.stack([ranges, np.ones_like(ranges), np.zeros_like(ranges), np.zeros_like(ranges)], -1)
        lidar[f"[LiDARComponent].range_image_return{r}.values"] = image4.ravel().tolist()
        lidar[f"[LiDARComponent].range_image_return{r}.shape"] = [h, w, 4]
        vehicle = spec.range_image_to_vehicle(ranges.astype(np.float64), spec_["extrinsic"], incl[::-1]).reshape(-1, 3)
        if world_from_pixel is not None:  # range_image_utils.py:360-369
            world = np.einsum("nij,nj->ni", world_from_pixel[0], vehicle) + world_from_pixel[1]
        else:
            world = vehicle @ frame_pose[:3, :3].T + frame_pose[:3, 3]
        slots = np.zeros((h * w, 6), np.float32)
        filled = np.zeros(h * w, int)
        for c in spec.CAMERA_ORDER:  # the first two cameras in this order win (lidar.py:69-71)
            u_d, v_d, depth, valid, cam = models[c].world_to_image(world)
            hit = np.flatnonzero((ranges.ravel() > 0) & valid & models[c].in_image(u_d, v_d) & (filled < 2))
            x, y = np.floor(u_d[hit]), np.floor(v_d[hit])
            slots[hit, 3 * filled[hit]] = c
            slots[hit, 3 * filled[hit] + 1], slots[hit, 3 * filled[hit] + 2] = x, y
            filled[hit] += 1
            truth.setdefault((t_us, c), []).extend(zip(x.astype(int), y.astype(int), depth[hit], u_d[hit], v_d[hit],
                                                       cam[hit], world[hit], strict=True))
        projection[f"[LiDARCameraProjectionComponent].range_image_return{r}.values"] = slots.ravel().tolist()
        projection[f"[LiDARCameraProjectionComponent].range_image_return{r}.shape"] = [h, w, 6]
    rows["lidar"].append(lidar)
    rows["lidar_camera_projection"].append(projection)


def expected_depth(points, intrinsic, distorted: bool, width=W, height=H) -> dict:
    """(row, col) → nearest depth of the points shipped there; a distorted camera's pixel is where the centre of
    the shipped pixel (x + 0.5, y + 0.5 in Waymo's coordinates) lands in the pinhole image of K = (f, c − 0.5)."""
    f_u, f_v, c_u, c_v = intrinsic[:4]
    undistort = spec.CameraModel(intrinsic, np.eye(4), width, height, spec.GLOBAL_SHUTTER).image_to_direction
    best: dict = {}
    for x, y, depth, *_ in points:
        if depth < waymo.OPTIONS["min_depth_m"]:
            continue
        if distorted:  # our u = Waymo's u_d − 0.5; the pixel is the nearest centre
            u_n, v_n = undistort(x + 0.5, y + 0.5)
            u, v = f_u * u_n + c_u - 0.5, f_v * v_n + c_v - 0.5
            col, row = math.floor(u + 0.5), math.floor(v + 0.5)
            if not (0 <= col < width and 0 <= row < height):
                continue
        else:
            col, row = x, y
        best[(row, col)] = min(depth, best.get((row, col), np.inf))
    return best


def tolerance(depth) -> np.ndarray:
    """1 cm + half the float16 step at that depth (the shards store half-float EXR)."""
    return 0.01 + np.spacing(np.abs(np.asarray(depth)).astype(np.float16)).astype(np.float64) / 2


def compare(sample, best: dict) -> tuple[int, int]:
    """(pixels where the stored depth is the expected one, expected pixels); no pixel holds depth from nowhere."""
    rows, cols = np.nonzero(np.isfinite(sample.depth))
    stored = {(r, c): float(sample.depth[r, c]) for r, c in zip(rows, cols, strict=True)}
    good = sum(1 for pixel, d in best.items() if pixel in stored and abs(stored[pixel] - d) <= tolerance(d))
    assert len(set(stored) - set(best)) <= 0.01 * len(best)
    return good, len(best)


@pytest.fixture(scope="module")
def segment(tmp_path_factory):
    root = tmp_path_factory.mktemp("waymo")
    _, truth = build(root)
    for component in glob.glob(os.path.join(OFFICIAL, "training", "*")):
        shutil.copytree(component, root / "training" / os.path.basename(component), dirs_exist_ok=True)
    return str(root), truth


@pytest.fixture(scope="module")
def run(segment, tmp_path_factory):
    root, truth = segment
    out = str(tmp_path_factory.mktemp("run") / "RUN")
    done = run_cli("run", "--source", "waymo", "--root", root, "--out", out, "--workers", "1",
                   "--set", "filters.enabled=depth_range")
    assert done.returncode == 0, done.stderr[-2000:]
    samples = {s.key: s for path in sorted(glob.glob(f"{out}/shards/*.tar")) for s, _ in iter_shard(path)}
    return samples, truth


def test_curate_run_stores_waymos_capture_time_depth_at_the_shipped_pixels(run):
    samples, truth = run
    assert len(samples) == len(FRAMES) * 5 + 2 * 3  # every image of both segments, none an error row
    for (t, c), points in truth.items():
        s = samples[f"waymo/{SEG}/{NAMES[c]}/{t}"]
        s.validate()
        distorted = any(CAMS[c][5])
        good, wanted = compare(s, expected_depth(points, [*INTRINSIC, *CAMS[c][5]], distorted))
        assert wanted > 150
        # undistorted cameras: every pixel; distorted: all but the few whose centre lands on a rounding edge
        assert good == wanted if not distorted else good >= 0.99 * wanted, (s.key, good, wanted)
    # the motion matters: Waymo's capture-time depth is not the rigid depth at the frame's vehicle pose
    t, c = FRAMES[1], 1
    rigid_from_world = np.linalg.inv(vehicle_pose(t / 1e6) @ extrinsic(c))
    world = np.array([p[6] for p in truth[(t, c)]])
    rigid = world @ rigid_from_world[0, :3] + rigid_from_world[0, 3]
    assert np.abs(rigid - np.array([p[2] for p in truth[(t, c)]])).max() > 0.1


def test_curate_run_matches_the_official_packages_projection_and_depth(run):
    samples, _ = run
    expected = pq.read_table(os.path.join(OFFICIAL, "expected.parquet")).to_pylist()
    calibration = pq.read_table(os.path.join(OFFICIAL, "training", "camera_calibration",
                                             f"{OFFICIAL_SEGMENT}.parquet")).to_pylist()
    for row in calibration:
        c = row["key.camera_name"]
        intrinsic = [row[spec.CALIBRATION + f"intrinsic.{n}"] for n in
                     ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3")]
        for t in sorted({e["frame_timestamp_micros"] for e in expected}):
            points = [(e["x"], e["y"], e["depth"]) for e in expected
                      if e["frame_timestamp_micros"] == t and e["camera_name"] == c]
            s = samples[f"waymo/{OFFICIAL_SEGMENT}/{NAMES[c]}/{t}"]
            np.testing.assert_allclose(s.intrinsics, [[intrinsic[0], 0, intrinsic[2] - 0.5],
                                                      [0, intrinsic[1], intrinsic[3] - 0.5], [0, 0, 1]])
            distorted = any(intrinsic[4:])
            size = row[spec.CALIBRATION + "width"], row[spec.CALIBRATION + "height"]
            good, wanted = compare(s, expected_depth(points, intrinsic, distorted, *size))
            assert wanted > 300
            assert good == wanted if not distorted else good >= 0.99 * wanted, (s.key, good, wanted)


def test_the_segment_written_here_has_the_official_packages_schema():
    for component, schema in spec.SCHEMAS.items():
        official = pq.read_schema(os.path.join(OFFICIAL, "training", component, f"{OFFICIAL_SEGMENT}.parquet"))
        assert official.remove_metadata().equals(schema), component
    assert not any("return2" in name for name in spec.SCHEMAS["lidar_pose"].names)  # lidar.py:146


def test_k_is_c_minus_half_a_pixel_and_puts_each_capture_time_point_in_its_pixel(run):
    """Pixel x of Waymo spans [x, x + 1) of its coordinates: with K = (f, c − 0.5) every point's capture-time
    camera coordinates project into the pixel holding its depth (|u − col| ≤ ½) — with K = (f, c) half of them
    would miss it."""
    samples, truth = run
    f_u, f_v, c_u, c_v = INTRINSIC
    for (t, c), points in truth.items():
        s = samples[f"waymo/{SEG}/{NAMES[c]}/{t}"]
        np.testing.assert_allclose(s.intrinsics, [[f_u, 0, c_u - 0.5], [0, f_v, c_v - 0.5], [0, 0, 1]])
        if any(CAMS[c][5]):
            continue
        nearest = {}
        for x, y, depth, _, _, cam, _ in points:
            if depth < nearest.get((y, x), (np.inf,))[0]:
                nearest[(y, x)] = (depth, cam)
        for (row, col), (_, cam) in nearest.items():
            p = OPENCV_FROM_WAYMO @ cam
            u, v = (s.intrinsics @ (p / p[2]))[:2]
            assert abs(u - col) <= 0.5 + 1e-9 and abs(v - row) <= 0.5 + 1e-9, (s.key, u, col, v, row)
            assert abs(s.depth[row, col] - p[2]) <= tolerance(p[2])


def test_cam_to_world_is_the_image_pose_and_moves_in_six_degrees_of_freedom(run):
    samples, truth = run
    axes = np.eye(4)
    axes[:3, :3] = OPENCV_FROM_WAYMO.T
    poses = []
    for t in FRAMES:
        for c in CAMS:
            s = samples[f"waymo/{SEG}/{NAMES[c]}/{t}"]
            np.testing.assert_allclose(s.cam_to_world, exposure(c, t / 1e6)["pose"] @ extrinsic(c) @ axes, atol=1e-9)
            np.testing.assert_allclose(s.gravity, s.cam_to_world[:3, :3].T @ [0, 0, -1], atol=1e-12)
        poses.append(samples[f"waymo/{SEG}/FRONT_RIGHT/{t}"])
    # the global-shutter camera: each world point, through cam_to_world⁻¹ and K, lands in its depth's pixel
    for s, t in zip(poses, FRAMES, strict=True):
        camera_from_world = np.linalg.inv(s.cam_to_world)
        nearest = {}
        for x, y, depth, _, _, _, world in truth[(t, 3)]:
            if depth < nearest.get((y, x), (np.inf,))[0]:
                nearest[(y, x)] = (depth, world)
        for (row, col), (_, world) in nearest.items():
            p = camera_from_world[:3, :3] @ world + camera_from_world[:3, 3]
            u, v = (s.intrinsics @ (p / p[2]))[:2]
            assert abs(u - col) <= 0.5 + 1e-6 and abs(v - row) <= 0.5 + 1e-6
            assert abs(s.depth[row, col] - p[2]) <= tolerance(p[2])
    # between frames the camera turns about all three axes and moves along all three
    for a, b in zip(poses, poses[1:], strict=False):
        relative = np.linalg.inv(a.cam_to_world) @ b.cam_to_world
        angles = np.degrees(spec.roll_pitch_yaw(relative[:3, :3]))
        assert np.all(np.abs(angles) > 0.5) and np.all(np.abs(relative[:3, 3]) > 0.05), (angles, relative[:3, 3])


def test_lidar_pose_of_return_1_serves_both_returns(segment):
    root, _ = segment
    assert "[LiDARPoseComponent].range_image_return2.values" not in pq.read_schema(
        os.path.join(root, "training", "lidar_pose", f"{SEG}.parquet")).names
    unit = f"training/{SEG}"
    both, first, second = ([s for s in waymo.read_unit(root, unit, {**waymo.OPTIONS, "cameras": ["FRONT"],
                                                                    "returns": returns})]
                           for returns in ([1, 2], [1], [2]))
    assert all(isinstance(s, Sample) for s in both + first + second)
    for b, f, s in zip(both, first, second, strict=True):
        counts = [int(np.isfinite(x.depth).sum()) for x in (b, f, s)]
        assert counts[0] > counts[1] > counts[2] > 0


def test_capture_depth_is_camera_model_cc_for_every_readout_direction():
    rng = np.random.default_rng(3)
    for direction in (spec.TOP_TO_BOTTOM, spec.LEFT_TO_RIGHT, spec.BOTTOM_TO_TOP, spec.RIGHT_TO_LEFT,
                      spec.GLOBAL_SHUTTER):
        m = model(2, FRAMES[0] / 1e6, direction)
        cam0 = np.stack([rng.uniform(2, 80, 3000), rng.uniform(-0.8, 0.8, 3000), rng.uniform(-0.5, 0.5, 3000)], 1)
        cam0[:, 1:] *= cam0[:, :1]
        world = cam0 @ m.n_tfm_cam0[:3, :3].T + m.n_tfm_cam0[:3, 3]
        _, _, depth, valid, _ = m.world_to_image(world)
        e = exposure(2, FRAMES[0] / 1e6)
        ours = waymo.capture_depth(cam0, waymo.Calibration(
            k=None, distortion=np.array(CAMS[2][5], float), intrinsic=np.array([*INTRINSIC, *CAMS[2][5]]),
            extrinsic=extrinsic(2), width=W, height=H, readout=direction), waymo.Exposure(
            pose=e["pose"], linear_velocity=VELOCITY, angular_velocity=OMEGA, pose_timestamp=e["pose_timestamp"],
            shutter=e["shutter"], trigger_time=e["trigger"], readout_done_time=e["done"]))
        assert valid.all() and np.abs(ours - depth).max() < 2e-5, direction  # float32 solve vs the C++'s doubles
        if direction != spec.GLOBAL_SHUTTER:
            assert np.abs(ours - cam0[:, 0]).max() > 0.1  # the readout moved the camera


def test_unknown_readout_direction_is_an_error_row_naming_it(tmp_path):
    root, _ = build(tmp_path, readout={1: 0})
    items = list(waymo.read_unit(root, f"training/{SEG}", {**waymo.OPTIONS, "cameras": ["FRONT", "FRONT_LEFT"]}))
    assert [type(i).__name__ for i in items] == ["FrameError", "Sample"] * len(FRAMES)
    assert "rolling_shutter_direction 0 (UNKNOWN)" in items[0].reason and "FRONT" in items[0].reason


def test_missing_component_camera_calibration_and_returns_are_error_rows(tmp_path):
    root, _ = build(tmp_path / "a", drop=("lidar_camera_projection",))
    items = list(waymo.read_unit(root, f"training/{SEG}", waymo.OPTIONS))
    assert len(items) == 1 and "lidar_camera_projection" in items[0].reason
    root, _ = build(tmp_path / "b", cameras=(1,))
    items = list(waymo.read_unit(root, f"training/{SEG}", {**waymo.OPTIONS, "cameras": ["FRONT", "FRONT_LEFT"]}))
    assert [type(i).__name__ for i in items] == ["Sample", "FrameError"] * len(FRAMES)
    assert items[1].reason.startswith("missing_calibration") and "FRONT_LEFT" in items[1].reason
    root, _ = build(tmp_path / "c", no_returns=True)
    items = list(waymo.read_unit(root, f"training/{SEG}", {**waymo.OPTIONS, "cameras": ["FRONT"]}))
    assert len(items) == len(FRAMES) and all("no LiDAR return" in i.reason for i in items)


def test_distorted_images_are_resampled_to_the_pinhole_k(run):
    samples, _ = run
    s = samples[f"waymo/{SEG}/FRONT_LEFT/{FRAMES[0]}"]
    assert s.lineage["distortion"] == list(CAMS[2][5]) and s.lineage["readout"] == "RIGHT_TO_LEFT"
    assert s.rgb.shape == (H, W, 3)


def test_inclinations_of_a_uniform_laser_are_half_bin_centres():
    rows = waymo.inclinations({"beam_inclination.values": None, "beam_inclination.min": -1.0,
                               "beam_inclination.max": 1.0}, 4)
    assert rows.tolist() == [0.75, 0.25, -0.25, -0.75]  # row 0 is the top beam
    with pytest.raises(ValueError, match="3 beam inclinations"):
        waymo.inclinations({"beam_inclination.values": [0.1, 0.2, 0.3]}, 4)


def test_curate_sources_states_the_corrected_conventions():
    lines = run_cli("sources").stdout.splitlines()

    def facts(source):
        start = lines.index(source) + 1
        end = next((i for i in range(start, len(lines)) if not lines[i].startswith(" ")), len(lines))
        return "\n".join(lines[start:end])

    assert "K = (f_u, f_v, c_u - 0.5, c_v - 0.5)" in facts("waymo") and "capture-time depth" in facts("waymo")
    assert "lidar_pose return 1 for both" in facts("waymo")
    assert "within 51 ms" in facts("argoverse2") and "argoverse2.max_sweep_offset_ms=51.0" in facts("argoverse2")


def test_pixel_poses_that_differ_by_row_move_each_return_by_its_own_pixels_pose():
    """A lidar whose beams do not fire together: every pixel its own pose (``utils/range_image_utils.py:360-381``,
    R = Rz·Ry·Rx by ``utils/transform_utils.py:77-125``; see `waymo_spec`), turning about all three axes and moving
    along all three, then the frame's world_from_vehicle⁻¹."""
    rng = np.random.default_rng(5)
    h, w = 12, 40
    ranges = rng.uniform(3.0, 50.0, (h, w))
    ranges[rng.random((h, w)) < 0.3] = -1.0
    extrinsic = spec.rigid(spec.rotation_from_rpy(0.02, -0.03, 0.4), [1.4, 0.1, 2.1])
    inclination = np.linspace(-0.3, 0.05, h)
    calibration = {"extrinsic.transform": extrinsic.ravel(), "beam_inclination.values": inclination}
    rpy = np.stack(np.meshgrid(np.linspace(-0.02, 0.03, w), np.linspace(0.0, 0.01, h)), -1) @ rng.normal(0, 1, (2, 3))
    xyz = np.stack(np.meshgrid(np.linspace(0, 1.5, w), np.linspace(0, 0.2, h)), -1) @ rng.normal(0, 1, (2, 3))
    pixel_pose = np.concatenate([rpy, xyz + [100.0, -40.0, 3.0]], -1)
    assert not np.array_equal(pixel_pose[0], pixel_pose[1])  # rows differ: no per-column shortcut applies
    frame_pose = spec.rigid(spec.rotation_from_rpy(0.01, 0.02, 0.3), [100.5, -40.2, 3.1])
    points, pixels = waymo.range_image_points(ranges, calibration)
    moved = waymo.apply_pixel_poses(points, pixels, pixel_pose, frame_pose)
    vehicle = spec.range_image_to_vehicle(ranges, extrinsic, inclination[::-1]).reshape(-1, 3)[pixels]
    poses = pixel_pose.reshape(-1, 6)[pixels]
    world = np.stack([spec.rotation_from_rpy(*p[:3]) @ v + p[3:] for p, v in zip(poses, vehicle, strict=True)])
    expected = (world - frame_pose[:3, 3]) @ frame_pose[:3, :3]
    assert len(pixels) == int((ranges > 0).sum())
    np.testing.assert_allclose(moved, expected, atol=1e-9)


def test_by_camera_groups_both_projections_of_every_part_in_order():
    """Each seen return carries [camera, x, y, camera, x, y] (``v2/perception/lidar.py:65-95``, see `waymo_spec`:
    up to two cameras per return); a camera's group holds, part after part, the points whose first projection is
    it, then those whose second is it."""
    rng = np.random.default_rng(6)
    parts = []
    for n in (50, 30):
        points = rng.normal(0, 10, (n, 3))
        proj = np.zeros((n, 6))
        proj[:, 0], proj[:, 3] = rng.integers(0, 6, n), rng.integers(0, 6, n)
        proj[:, [1, 2, 4, 5]] = rng.integers(0, 1920, (n, 4))
        parts.append((points, proj))
    grouped = waymo.by_camera(parts)
    expected = {}
    for points, proj in parts:
        for slot in (0, 3):
            for i in range(len(points)):
                if proj[i, slot] in waymo.CAMERAS.values():
                    expected.setdefault(int(proj[i, slot]), []).append((*points[i], proj[i, slot + 1],
                                                                         proj[i, slot + 2]))
    assert sorted(grouped) == sorted(expected)
    for camera, rows in expected.items():
        got_points, x, y = grouped[camera]
        np.testing.assert_array_equal(np.column_stack([got_points, x, y]), np.array(rows))
