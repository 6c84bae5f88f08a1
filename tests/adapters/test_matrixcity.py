"""MatrixCity, from its own specification (city-super/MatrixCity at 778775c):

- layout: ``README.md`` lines 78–108 (``small_city/{aerial,street}/{split}/<block>/transforms.json``, the
  ``<block>.tar`` PNGs unzipped into ``<block>``, separate ``small_city_depth`` (float16) and
  ``small_city_depth_float32`` trees "which share the same camera poses"); the block's frames are
  ``{frame_index, rot_mat}`` and its images ``{frame_index:04d}.png`` (``scripts/load_street.py`` lines 28–31), the
  depth file the image's name with ``exr`` (``scripts/rgbd2pc.py`` line 73), in the release's ``<block>_depth``
  folders;
- depth: "Z-depth ... along the Z-axis, which is aligned with the camera's direction of view" (README line 53), in
  cm (lines 99–103), the same value in every channel (``scripts/load_data.py`` line 7 reads channel 0), 65504 invalid
  in the float16 files (line 9);
- pose: camera-to-world with NeRF's camera axes, "X axis points to the right, the Y axis upwards, and the Z axis
  backwards" (README line 65), position in metres and rotation scaled by 0.01 in the block files (lines 83, 91;
  ``load_street.py`` line 30 multiplies it by 100); ``camera_angle_x`` is the horizontal FOV in radians (line 67);
- pixels: UE5 renders a symmetric frustum and rasterises pixel (i, j) at (j + 0.5, i + 0.5) from the image corner
  (learn.microsoft.com, "Coordinate Systems (Direct3D 10)"), so in NeRF camera axes the ray of pixel (i, j) is
  ((j + 0.5 − W/2)/f, −(i + 0.5 − H/2)/f, −1) with f = W / (2·tan(camera_angle_x / 2)).
"""

import json
import math

import numpy as np
import OpenEXR

from adapters import matrixcity
from curate.codecs import encode_rgb
from tests.adapters import scene_truth as truth

W, H = 160, 120
FOCAL = 110.0
ANGLE_X = 2 * math.atan(W / 2 / FOCAL)
OPENCV_TO_NERF = np.diag([1.0, -1.0, -1.0, 1.0])  # the README's axes: y up and z backward instead of down, forward


def nerf_rays(c2w_nerf, rows, cols):
    """World rays through pixel centres, per the module docstring (NeRF camera axes)."""
    d = np.stack([(cols + 0.5 - W / 2) / FOCAL, -(rows + 0.5 - H / 2) / FOCAL, -np.ones(rows.shape)], axis=-1)
    return d @ c2w_nerf[:3, :3].T


def nerf_project(c2w_nerf, world):
    """(col, row, Z-depth) of world points in the same camera, inverting ``nerf_rays``."""
    p = (world - c2w_nerf[:3, 3]) @ c2w_nerf[:3, :3]
    z = -p[:, 2]
    return FOCAL * p[:, 0] / z + W / 2 - 0.5, -FOCAL * p[:, 1] / z + H / 2 - 0.5, z


def write_exr(path, centimetres, pixel_type):
    channels = {c: np.ascontiguousarray(centimetres.astype(pixel_type)) for c in "RGB"}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels).write(str(path))


def write_block(root, block, poses, *, float32=False, nested=False, far_cm=None):
    """A block of frames rendered at ``poses`` (OpenCV camera-to-world in the z-up world); returns the world
    points of every pixel per frame."""
    unit = root / "small_city" / "street" / "train" / block
    images = unit / block if nested else unit
    depth = root / f"small_city_depth{'_float32' if float32 else ''}" / "street" / "train" / f"{block}_depth"
    depth = depth / f"{block}_depth" if nested else depth
    images.mkdir(parents=True)
    depth.mkdir(parents=True)
    rows, cols = truth.pixel_grid(H, W)
    frames, worlds = [], []
    for index, c2w in enumerate(poses):
        c2w_nerf = c2w @ OPENCV_TO_NERF
        world = truth.trace(c2w_nerf[:3, 3], nerf_rays(c2w_nerf, rows, cols))
        z_cm = -((world - c2w_nerf[:3, 3]) @ c2w_nerf[:3, :3])[..., 2] * 100
        sky_cm = far_cm if far_cm is not None else 65504.0  # float16's maximum marks the sky
        z_cm = np.where(np.isfinite(z_cm), z_cm, sky_cm)
        (images / f"{index:04d}.png").write_bytes(encode_rgb(truth.texture(world), "png"))
        write_exr(depth / f"{index:04d}.exr", z_cm, np.float32 if float32 else np.float16)
        stored = c2w_nerf.copy()
        stored[:3, :3] *= 0.01  # "the rotation matrix needs to be multiplied by 100 to normalize it"
        frames.append({"frame_index": index, "rot_mat": stored.tolist()})
        worlds.append(world)
    (unit / "transforms.json").write_text(json.dumps({"camera_angle_x": ANGLE_X, "frames": frames}))
    return worlds


def read(root):
    opts = matrixcity.OPTIONS
    return [i for u in matrixcity.list_units(str(root), opts) for i in matrixcity.read_unit(str(root), u, opts)]


def test_block_files_cm_z_depth_nerf_poses_and_pixel_centres(tmp_path):
    worlds = write_block(tmp_path, "block_A", truth.POSES)
    items = read(tmp_path)
    assert [i.key for i in items] == ["matrixcity/small_city_street_train_block_A/cam0/0000",
                                      "matrixcity/small_city_street_train_block_A/cam0/0001"]
    for item, world, c2w in zip(items, worlds, truth.POSES, strict=True):
        item.validate()
        np.testing.assert_allclose(item.intrinsics, [[FOCAL, 0, (W - 1) / 2], [0, FOCAL, (H - 1) / 2], [0, 0, 1]])
        np.testing.assert_allclose(item.cam_to_world, c2w, atol=1e-12)
        np.testing.assert_allclose(item.gravity, c2w[:3, :3].T @ [0, 0, -1], atol=1e-12)  # Blender's z-up world
        truth.assert_points(item, world, atol=1e-3, centre=c2w[:3, 3])  # float16 cm: 2^-11 relative
        assert np.isnan(item.depth[~np.isfinite(world).all(-1)]).all()  # 65504: sky or too far, unknown


def test_a_point_seen_in_one_frame_lands_where_the_nerf_camera_of_the_other_puts_it(tmp_path):
    worlds = write_block(tmp_path, "block_A", truth.POSES, float32=True)
    first, second = read(tmp_path)
    rows, cols = truth.pixel_grid(H, W, step=3)
    world = worlds[0][rows, cols]
    keep = np.isfinite(world).all(-1)
    truth.assert_lands_where_the_source_projects(
        first, second, rows[keep], cols[keep], nerf_project(truth.POSES[1] @ OPENCV_TO_NERF, world[keep]),
        truth.visible_from(truth.POSES[1][:3, 3], world[keep]), atol=1e-3, rtol=1e-6)


def test_float32_tree_nested_folders_keep_depth_beyond_655_m(tmp_path):
    worlds = write_block(tmp_path, "block_B", truth.POSES[:1], float32=True, nested=True, far_cm=70000.0)
    (item,) = read(tmp_path)
    item.validate()
    assert item.lineage["depth"] == "small_city_depth_float32/street/train/block_B_depth/block_B_depth/0000.exr"
    far = ~np.isfinite(worlds[0]).all(-1)
    assert far.any() and np.allclose(item.depth[far], 700.0)  # the float32 release exists for these
    truth.assert_points(item, worlds[0], atol=1e-6, centre=truth.POSES[0][:3, 3])


def test_readme_style_frames_and_bad_entries_cost_only_their_frame(tmp_path):
    write_block(tmp_path, "block_A", truth.POSES)
    meta_path = tmp_path / "small_city" / "street" / "train" / "block_A" / "transforms.json"
    meta = json.loads(meta_path.read_text())
    good = {"file_path": "./0000.png", "transform_matrix": meta["frames"][0]["rot_mat"]}
    meta["frames"] = [good, {"frame_index": 1}]  # the second lacks its rot_mat
    meta_path.write_text(json.dumps(meta))
    first, second = read(tmp_path)
    first.validate()
    np.testing.assert_allclose(first.cam_to_world, truth.POSES[0], atol=1e-12)
    assert "frame 0001" in second.reason and "rot_mat" in second.reason
    (tmp_path / "small_city_depth").rename(tmp_path / "elsewhere")
    assert all("no depth folder small_city_depth/street/train/block_A_depth" in r.reason for r in read(tmp_path))
