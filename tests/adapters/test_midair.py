"""Mid-Air, from its authors' own code (montefiore-institute/midair-dataset at df55d45; michael-fonder/M4Depth at
0f7e229, the authors' depth network):

- records: ``hdf5-depth_viewer.py`` lines 22–38: ``sensor_records.hdf5`` next to the image folders, one group per
  trajectory with ``camera_data/{color_left, depth}`` path lists and ``groundtruth/position`` read at ``i*4``
  for camera frame i; M4Depth ``scripts/midair-split-generator.py`` names the files
  ``{sensor}/{trajectory}/{i:06d}.{JPEG|PNG}`` and "4 IMU measurements are made between 2 camera frames";
- maps: float16 bits in a 16-bit PNG (viewer lines 8–11); depth = 512 / disparity (M4Depth
  ``dataloaders/midair.py`` lines 52–53);
- camera: f = W/2 (``dataloaders/midair.py`` line 20), the engine's symmetric frustum rasterising pixel (i, j) at
  (j + 0.5, i + 0.5) from the image corner (learn.microsoft.com, "Coordinate Systems (Direct3D 10)"): the camera ray
  of pixel (i, j) is ((j + 0.5 − W/2)/f, (i + 0.5 − H/2)/f, 1);
- pose: ``attitude`` (w, x, y, z) rotates body vectors into the NED world (``tools/IMU-data_generator.py`` lines
  53–54 rotate world vectors into the body with its conjugate, and add gravity as (0, 0, −9.81): z is down); the
  camera is the body with axes renamed, camera (x, y, z) = body (y, z, x) (split generator lines 89–92).
"""

import cv2
import h5py
import numpy as np
import pytest

from adapters import midair
from curate.codecs import encode_rgb
from tests.adapters import scene_truth as truth

W = H = 256
F = W / 2
NED_FROM_ZUP = np.diag([1.0, -1.0, -1.0])  # the test scene's z-up world as north-east-down
CAMERA_FROM_BODY = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # (x, y, z)_cam = (y, z, x)_body


def float16_png(values) -> bytes:
    return cv2.imencode(".png", np.asarray(values, np.float16).view(np.uint16))[1].tobytes()


def body_pose(c2w_zup):
    """(NED position, body-to-NED attitude quaternion) of a camera at ``c2w_zup`` (OpenCV axes, z-up world)."""
    world_from_camera = NED_FROM_ZUP @ c2w_zup[:3, :3]
    world_from_body = world_from_camera @ CAMERA_FROM_BODY
    return NED_FROM_ZUP @ c2w_zup[:3, 3], truth.quaternion_wxyz(world_from_body)


def project_ned(position, attitude, world_ned):
    """(col, row, z) of NED world points in the camera at (position, attitude), inverting the camera ray."""
    from curate.geometry import quaternion_to_matrix  # the Hamilton quaternion → matrix map, nothing Mid-Air

    body = (world_ned - position) @ quaternion_to_matrix(*attitude)
    camera = body @ CAMERA_FROM_BODY.T
    return F * camera[:, 0] / camera[:, 2] + W / 2 - 0.5, F * camera[:, 1] / camera[:, 2] + H / 2 - 0.5, camera[:, 2]


def write_trajectory(root, poses, stream="stereo_disparity"):
    condition = root / "Kite_training" / "sunny"
    for sensor in ("color_left", stream):
        (condition / sensor / "trajectory_0000").mkdir(parents=True, exist_ok=True)
    rows, cols = truth.pixel_grid(H, W)
    colour, maps, positions, attitudes, worlds = [], [], [], [], []
    for i, c2w in enumerate(poses):
        world = truth.trace(c2w[:3, 3], truth.camera_rays(c2w, cols + 0.5, rows + 0.5, F, F, W / 2, H / 2))
        z = truth.to_camera(c2w, world)[..., 2]
        values = np.where(np.isfinite(z), 512.0 / z, 0.0) if stream == "stereo_disparity" else np.nan_to_num(z)
        c, m = f"color_left/trajectory_0000/{i:06d}.JPEG", f"{stream}/trajectory_0000/{i:06d}.PNG"
        (condition / c).write_bytes(encode_rgb(truth.texture(world), "png"))
        (condition / m).write_bytes(float16_png(values))
        colour.append(c)
        maps.append(m)
        worlds.append(NED_FROM_ZUP @ world.reshape(-1, 3).T)
        for step in range(4):  # four ground-truth samples per camera frame; only the first is the frame's
            position, attitude = body_pose(truth.pose(c2w[:3, 3] + [0.3 * step, 0, 0], 20.0 * step, 0, 0)
                                           if step else c2w)
            positions.append(position)
            attitudes.append(attitude)
    with h5py.File(condition / "sensor_records.hdf5", "w") as f:
        f["trajectory_0000/camera_data/color_left"] = np.array(colour, dtype="S")
        f[f"trajectory_0000/camera_data/{stream}"] = np.array(maps, dtype="S")
        f["trajectory_0000/groundtruth/position"] = np.array(positions)
        f["trajectory_0000/groundtruth/position"].attrs["sampling_frequency"] = 100.0
        f["trajectory_0000/groundtruth/attitude"] = np.array(attitudes)
    return [w.T.reshape(H, W, 3) for w in worlds], positions[::4], attitudes[::4]


def read(root, **options):
    opts = {**midair.OPTIONS, **options}
    return [i for u in midair.list_units(str(root), opts) for i in midair.read_unit(str(root), u, opts)]


def test_ned_poses_camera_axes_disparity_and_pixel_centres(tmp_path):
    worlds, positions, attitudes = write_trajectory(tmp_path, truth.POSES)
    items = read(tmp_path)
    assert [i.key for i in items] == [f"midair/Kite_training_sunny_trajectory_0000/color_left/00000{i}" for i in (0, 1)]
    for item, world, c2w, position in zip(items, worlds, truth.POSES, positions, strict=True):
        item.validate()
        np.testing.assert_allclose(item.intrinsics, [[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])
        np.testing.assert_allclose(item.cam_to_world[:3, 3], position)  # the NED world, as stored
        np.testing.assert_allclose(item.gravity, c2w[:3, :3].T @ [0, 0, -1], atol=1e-12)  # down, in the camera
        truth.assert_points(item, world, atol=1e-3, centre=position)  # float16 disparity: 2^-11 relative
        assert np.isnan(item.depth[~np.isfinite(world).all(-1)]).all()  # disparity 0: no depth


def test_a_point_seen_in_one_frame_lands_where_the_authors_camera_model_puts_it_in_the_other(tmp_path):
    worlds, positions, attitudes = write_trajectory(tmp_path, truth.POSES)
    first, second = read(tmp_path)
    rows, cols = truth.pixel_grid(H, W, step=4)
    world = worlds[0][rows, cols]
    keep = np.isfinite(world).all(-1)
    # the adapter's own depth (float16 disparity) back-projected in frame 1 and projected into frame 2, and frame
    # 2's own depth where it sees the point (visibility traced in z-up: the scene's frame)
    truth.assert_lands_where_the_source_projects(
        first, second, rows[keep], cols[keep], project_ned(positions[1], attitudes[1], world[keep]),
        truth.visible_from(truth.POSES[1][:3, 3], world[keep] @ NED_FROM_ZUP), atol=0.2, rtol=2e-3)


@pytest.mark.parametrize("bad", ["truncated", "no_ground_truth"])
def test_depth_stream_option_and_bad_frames(tmp_path, bad):
    worlds, positions, _ = write_trajectory(tmp_path, truth.POSES, stream="depth")
    condition = tmp_path / "Kite_training" / "sunny"
    items = read(tmp_path, depth_from="depth")
    truth.assert_points(items[0], worlds[0], atol=1e-3, centre=positions[0])
    if bad == "truncated":
        png = condition / "depth" / "trajectory_0000" / "000001.PNG"
        png.write_bytes(png.read_bytes()[:40])
        expected = "000001.PNG"
    else:
        with h5py.File(condition / "sensor_records.hdf5", "a") as f:
            gt = f["trajectory_0000/groundtruth"]
            for name in ("position", "attitude"):
                kept = gt[name][:4]
                del gt[name]
                gt[name] = kept
        expected = "no ground truth sample 4"
    first, second = read(tmp_path, depth_from="depth")
    first.validate()
    assert expected in second.reason
    with pytest.raises(ValueError, match="midair.depth_from"):
        read(tmp_path, depth_from="ray")
