"""Dynamic Replica, from its own loader (facebookresearch/dynamic_stereo at c5077aa) and the PyTorch3D conventions
its annotations are written in (facebookresearch/pytorch3d at 9381c401):

- annotations: ``datasets/dynamic_stereo_datasets.py`` lines 329–351: ``{split}/frame_annotations_{split}.jgz``
  (gzip'd JSON), paths joined to ``ROOT/{split}``, records grouped by ``sequence_name`` and ``camera_name``;
  the record is implicitron's ``FrameAnnotation`` (``pytorch3d/implicitron/dataset/types.py`` lines 37–98);
- depth: uint16 PNG reinterpreted as float16 (``_load_16big_png_depth``, lines 65–74), times
  ``scale_adjustment`` (``types.py`` line 48), below 1e-5 invalid (lines 63, 200);
- pose: ``X_cam = X_world @ R + T`` (``types.py`` line 66) in PyTorch3D view axes, +X left, +Y up, +Z forward
  (``cameras.py`` line 1770);
- intrinsics: NDC, ``x_ndc = fx·X/Z + px`` (``PerspectiveCameras``, ``cameras.py`` lines 1130–1136), rescaled by
  (W/2, H/2) (``ndc_norm_image_bounds``) or min(W, H)/2 (``ndc_isotropic``) (dynamic_stereo lines 92–102);
  NDC → image ``screen = W/2 − s·x_ndc`` (``get_ndc_to_screen_transform``, lines 1763–1830) with the centre of pixel
  i at screen i + 0.5 (``csrc/rasterize_points/rasterization_utils.cuh`` lines 36–42).
"""

import gzip
import json

import cv2
import numpy as np
import pytest

from adapters import dynamic_replica
from curate.codecs import encode_rgb
from tests.adapters import scene_truth as truth

W, H = 160, 120
FOCAL_PX, PRINCIPAL_PX = (118.0, 121.0), (81.5, 57.25)  # a camera in pixels, stored below in NDC


def pytorch3d_camera(c2w_opencv, fmt):
    """The annotation ``viewpoint`` of a camera (centre, and its right/down/forward axes), per the docstring."""
    centre, right, down, forward = c2w_opencv[:3, 3], c2w_opencv[:3, 0], c2w_opencv[:3, 1], c2w_opencv[:3, 2]
    rotation = np.stack([-right, -down, forward], axis=1)  # X_cam = X_world @ R + T: columns = left, up, forward
    scale = np.array([W / 2, H / 2]) if fmt == "ndc_norm_image_bounds" else np.array([min(W, H) / 2] * 2)
    # screen = half − s·ndc, and the screen position of our pixel-centre coordinate u is u + 0.5
    principal = (np.array([W / 2, H / 2]) - (np.array(PRINCIPAL_PX) + 0.5)) / scale
    return {"R": rotation.tolist(), "T": (-centre @ rotation).tolist(), "focal_length": (FOCAL_PX / scale).tolist(),
            "principal_point": principal.tolist(), "intrinsics_format": fmt}


def pytorch3d_pixels(viewpoint, world):
    """(col, row, Z) of world points through a viewpoint, with PyTorch3D's own projection chain."""
    view = world @ np.array(viewpoint["R"]) + np.array(viewpoint["T"])
    fmt = viewpoint["intrinsics_format"]
    scale = np.array([W / 2, H / 2]) if fmt == "ndc_norm_image_bounds" else np.array([min(W, H) / 2] * 2)
    ndc = np.array(viewpoint["focal_length"]) * view[:, :2] / view[:, 2:] + np.array(viewpoint["principal_point"])
    screen = np.array([W / 2, H / 2]) - scale * ndc
    return screen[:, 0] - 0.5, screen[:, 1] - 0.5, view[:, 2]


def write_sequence(root, fmt, scale_adjustment=None):
    """Two left frames (the six-DoF poses) and one right frame of sequence ``seqA``; returns their world points."""
    seq = root / "train" / "seqA"
    for folder in ("images", "depths"):
        (seq / folder).mkdir(parents=True, exist_ok=True)
    rows, cols = truth.pixel_grid(H, W)
    records, worlds = [], []
    for i, (camera, c2w) in enumerate([("left", truth.POSES[0]), ("left", truth.POSES[1]), ("right", truth.POSES[0])]):
        viewpoint = pytorch3d_camera(c2w, fmt)
        rays = truth.camera_rays(c2w, cols, rows, *FOCAL_PX, *PRINCIPAL_PX)  # our pixel centres, the K above
        world = truth.trace(c2w[:3, 3], rays)
        z = truth.to_camera(c2w, world)[..., 2] / (scale_adjustment or 1.0)
        bits = np.where(np.isfinite(z), z, 0.0).astype(np.float16).view(np.uint16)
        name = f"{camera}_{i:04d}"
        (seq / "images" / f"{name}.png").write_bytes(encode_rgb(truth.texture(world), "png"))
        (seq / "depths" / f"{name}.png").write_bytes(cv2.imencode(".png", bits)[1].tobytes())
        depth = {"path": f"seqA/depths/{name}.png", "mask_path": None}
        if scale_adjustment is not None:
            depth["scale_adjustment"] = scale_adjustment
        records.append({"sequence_name": "seqA", "frame_number": i % 2, "frame_timestamp": 0.1 * i,
                        "camera_name": camera, "image": {"path": f"seqA/images/{name}.png", "size": [H, W]},
                        "depth": depth, "viewpoint": viewpoint})
        worlds.append(world)
    (root / "train" / "frame_annotations_train.jgz").write_bytes(gzip.compress(json.dumps(records).encode()))
    return records, worlds


def read(root, **options):
    dynamic_replica.annotations.cache_clear()
    opts = {**dynamic_replica.OPTIONS, **options}
    units = dynamic_replica.list_units(str(root), opts)
    return [i for u in units for i in dynamic_replica.read_unit(str(root), u, opts)]


@pytest.mark.parametrize("fmt", ["ndc_isotropic", "ndc_norm_image_bounds"])
def test_ndc_intrinsics_pytorch3d_poses_and_float16_depth(tmp_path, fmt):
    records, worlds = write_sequence(tmp_path, fmt)
    items = read(tmp_path)
    assert [i.key for i in items] == ["dynamic_replica/seqA/left/000000", "dynamic_replica/seqA/left/000001"]
    k = [[FOCAL_PX[0], 0, PRINCIPAL_PX[0]], [0, FOCAL_PX[1], PRINCIPAL_PX[1]], [0, 0, 1]]
    for item, world, c2w in zip(items, worlds[:2], truth.POSES, strict=True):
        item.validate()
        np.testing.assert_allclose(item.intrinsics, k, atol=1e-9)
        np.testing.assert_allclose(item.cam_to_world, c2w, atol=1e-12)
        assert item.gravity is None
        truth.assert_points(item, world, atol=1e-3, centre=c2w[:3, 3])  # float16 depth: 2^-11 relative


def test_a_point_lands_where_pytorch3d_projects_it_in_the_other_frame(tmp_path):
    records, worlds = write_sequence(tmp_path, "ndc_isotropic")
    first, second = read(tmp_path)
    rows, cols = truth.pixel_grid(H, W, step=3)
    world = worlds[0][rows, cols]
    keep = np.isfinite(world).all(-1)
    truth.assert_lands_where_the_source_projects(
        first, second, rows[keep], cols[keep], pytorch3d_pixels(records[1]["viewpoint"], world[keep]),
        truth.visible_from(truth.POSES[1][:3, 3], world[keep]), atol=0.1, rtol=1e-3)


def test_scale_adjustment_right_camera_and_bad_records(tmp_path):
    records, worlds = write_sequence(tmp_path, "ndc_isotropic", scale_adjustment=0.5)
    items = read(tmp_path, cameras=["left", "right"])
    assert [i.key.split("/", 2)[2] for i in items] == ["left/000000", "left/000001", "right/000000"]
    truth.assert_points(items[0], worlds[0], atol=1e-3, centre=truth.POSES[0][:3, 3])  # png × 0.5 = metres
    records[1]["viewpoint"]["intrinsics_format"] = "screen"
    records[2]["image"]["size"] = [H // 2, W // 2]
    (tmp_path / "train" / "frame_annotations_train.jgz").write_bytes(gzip.compress(json.dumps(records).encode()))
    first, second, third = read(tmp_path, cameras=["left", "right"])
    first.validate()
    assert "intrinsics_format 'screen'" in second.reason and "annotated size" in third.reason
