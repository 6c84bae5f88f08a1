"""Spring, from its own toolkit (cv-stuttgart/spring_utils at 9e9ff91, cv-stuttgart/flow_library at 8454aed) and
map-anything's converter (facebookresearch/map-anything at f7ebafb,
``data_processing/wai_processing/scripts/conversion/spring.py``):

- layout: the converter's docstring tree (``train/0001/{frame_left, disp1_left, cam_data, maps}``); ``.dsp5`` is HDF5
  with dataset ``disparity`` (flow_library ``flow_IO.py`` lines 405–409), NaN where there is no ground truth
  (line 336), positive for the left view (spring_utils ``dataloader.py`` lines 127–128);
- resolution: the disparity is the "full 4K resolution" of the 1920 × 1080 frames (``dataloader.py`` line 81), i.e.
  the same camera on a grid twice as fine: fine sample (r, c) looks through image position
  ((c + 0.5)/2 − 0.5, (r + 0.5)/2 − 0.5) in the frame's pixel coordinates;
- camera: ``intrinsics.txt`` line ``frame − 1`` is ``fx fy cx cy`` (``pointcloud.py`` line 76), applied to integer
  pixel indices (flow_library ``flow_utils.py`` ``inv_project``, lines 17–30: ``(x − cx) / fx``); depth =
  fx · 0.065 / disparity (``pointcloud.py`` lines 9–16); ``extrinsics.txt`` one row-major 4×4 world → camera per line
  in OpenCV axes (the converter: line 31 ``reshape(-1, 4, 4)``, line 262 ``inv(left_w2c_pose)``, line 261 the right
  camera at ``w2c[0, 3] -= baseline``, i.e. along camera +x);
- sky: ``maps/skymap_left/skymap_left_N.png`` (converter line 195), binary.
"""

import h5py
import numpy as np

from adapters import spring
from curate.codecs import encode_rgb
from tests.adapters import scene_truth as truth

W, H = 192, 128
FX, FY, CX, CY = 160.0, 160.0, 95.25, 63.5  # any values: the adapter must take them as the toolkit does
BASELINE = 0.065


def rays_at(c2w, u, v):
    """World rays through frame positions (u, v) in Spring's pixel coordinates (``inv_project``)."""
    return truth.camera_rays(c2w, u, v, FX, FY, CX, CY)


def spring_frame(c2w):
    """(rgb, 4K disparity, fine camera points, pixel-centre world points, pixels whose four sub-pixels see one
    plane) of a Spring camera at ``c2w``."""
    rows, cols = truth.pixel_grid(2 * H, 2 * W)
    fine, plane = truth.trace(c2w[:3, 3], rays_at(c2w, (cols + 0.5) / 2 - 0.5, (rows + 0.5) / 2 - 0.5), surfaces=True)
    fine_camera = truth.to_camera(c2w, fine)
    with np.errstate(invalid="ignore"):
        disparity = np.where(np.isfinite(fine_camera[..., 2]), FX * BASELINE / fine_camera[..., 2], 0.0)
    rows, cols = truth.pixel_grid(H, W)
    centre = truth.trace(c2w[:3, 3], rays_at(c2w, cols, rows))
    planes = blocks(plane)
    one_plane = (planes >= 0).all(-1) & (planes == planes[..., :1]).all(-1)
    return truth.texture(centre), disparity.astype(np.float32), fine_camera, centre, one_plane


def write_sequence(root, poses, sky_at_4k=(False, True), split="train"):
    seq = root / split / "0001"
    for folder in ("frame_left", "disp1_left", "cam_data", "maps/skymap_left"):
        (seq / folder).mkdir(parents=True, exist_ok=True)
    written = []
    for n, (c2w, fine_sky) in enumerate(zip(poses, sky_at_4k, strict=True), start=1):
        rgb, disparity, fine_camera, centre, one_plane = spring_frame(c2w)
        (seq / "frame_left" / f"frame_left_{n:04d}.png").write_bytes(encode_rgb(rgb, "png"))
        if split == "train":
            with h5py.File(seq / "disp1_left" / f"disp1_left_{n:04d}.dsp5", "w") as f:
                f["disparity"] = disparity
            sky = ~np.isfinite(fine_camera[..., 2]) if fine_sky else ~np.isfinite(centre[..., 2])
            sky_rgb = np.repeat(sky[..., None], 3, axis=2).astype(np.uint8) * 255
            (seq / "maps" / "skymap_left" / f"skymap_left_{n:04d}.png").write_bytes(encode_rgb(sky_rgb, "png"))
        written.append((fine_camera, centre, one_plane))
    (seq / "cam_data" / "intrinsics.txt").write_text("".join(f"{FX} {FY} {CX} {CY}\n" for _ in poses))
    if split == "train":
        lines = (" ".join(f"{x:.17g}" for x in np.linalg.inv(c2w).ravel()) for c2w in poses)  # world → camera
        (seq / "cam_data" / "extrinsics.txt").write_text("".join(f"{line}\n" for line in lines))
    return written


def read(root):
    opts = spring.OPTIONS
    return [i for u in spring.list_units(str(root), opts) for i in spring.read_unit(str(root), u, opts)]


def blocks(fine):
    """H×W×4: the 2 × 2 sub-pixel values of each frame pixel."""
    return fine.reshape(H, 2, W, 2).transpose(0, 2, 1, 3).reshape(H, W, 4)


def test_depth_is_resampled_at_the_pixel_centre_from_the_4k_disparity(tmp_path):
    written = write_sequence(tmp_path, truth.POSES)
    items = read(tmp_path)
    assert [i.key for i in items] == ["spring/train_0001/left/0001", "spring/train_0001/left/0002"]
    for item, (fine_camera, centre, one_plane) in zip(items, written, strict=True):
        item.validate()
        np.testing.assert_array_equal(item.intrinsics, [[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
        sub = blocks(fine_camera[..., 2])
        agree = np.isfinite(sub).all(-1) & (sub.max(-1) <= sub.min(-1) * 1.01)  # the adapter's "one surface"
        assert (one_plane & agree).mean() > 0.3
        # a quarter pixel off (the top-left sub-pixel) is ~1e-3 of the depth on these surfaces
        truth.assert_points(item, centre, atol=2e-6, where=one_plane & agree, centre=item.cam_to_world[:3, 3])
        edge = np.isfinite(sub).any(-1) & ~agree & np.isfinite(item.depth)
        assert edge.sum() > 50
        nearest = np.nanmin(np.abs(sub[edge] - item.depth[edge][:, None].astype(np.float64)), axis=-1)
        assert (nearest <= 1e-6 * item.depth[edge]).all()  # a sub-pixel's own depth: never a mix of two surfaces


def test_sky_at_image_or_4k_resolution_poses_and_six_dof_reprojection(tmp_path):
    written = write_sequence(tmp_path, truth.POSES, sky_at_4k=(False, True))
    first, second = read(tmp_path)
    for item, c2w, (fine_camera, centre, _) in zip((first, second), truth.POSES, written, strict=True):
        np.testing.assert_allclose(item.cam_to_world, c2w, atol=1e-12)
        assert item.gravity is None  # Spring does not document its world axes
        sub_sky = ~np.isfinite(blocks(fine_camera[..., 2]))
        sky = sub_sky.sum(-1) >= 3 if item is second else ~np.isfinite(centre[..., 2])
        assert sky.any() and np.isposinf(item.depth[sky]).all() and not np.isposinf(item.depth[~sky]).any()
    # a point seen at a frame-1 pixel centre lands where Spring's own projection puts it in frame 2
    sub = blocks(written[0][0][..., 2])
    rows, cols = np.nonzero(written[0][2] & (sub.max(-1) <= sub.min(-1) * 1.01))
    world = written[0][1][rows, cols]
    camera = truth.to_camera(truth.POSES[1], world)  # extrinsics.txt of frame 2 is its world → camera
    u, v = FX * camera[:, 0] / camera[:, 2] + CX, FY * camera[:, 1] / camera[:, 2] + CY
    truth.assert_lands_where_the_source_projects(
        first, second, rows, cols, (u, v, camera[:, 2]), truth.visible_from(truth.POSES[1][:3, 3], world),
        atol=1e-4, rtol=2e-6, inside_more_than=500, minimum=500)


def test_test_sequences_without_disparity_are_error_rows_and_a_bad_file_costs_one_frame(tmp_path):
    write_sequence(tmp_path, truth.POSES, split="test")
    rows = read(tmp_path)
    assert len(rows) == 2 and all("disp1_left_000" in r.reason for r in rows)
    write_sequence(tmp_path, truth.POSES)
    (tmp_path / "train" / "0001" / "disp1_left" / "disp1_left_0002.dsp5").write_bytes(b"not hdf5")
    first, second = (i for i in read(tmp_path) if i.key.startswith("spring/train"))
    first.validate()
    assert "disp1_left_0002.dsp5" in second.reason
