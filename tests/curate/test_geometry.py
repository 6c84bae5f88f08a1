import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from curate import geometry as g

focals = st.floats(20.0, 2000.0)
sizes = st.integers(8, 64)


@st.composite
def cameras(draw):
    w, h = draw(sizes), draw(sizes)
    k = g.make_intrinsics(draw(focals), draw(focals), draw(st.floats(0, w - 1)), draw(st.floats(0, h - 1)))
    return k, w, h


@given(cameras(), st.floats(0.01, 1000.0))
def test_depth_points_depth_round_trip(camera, scale):
    k, w, h = camera
    depth = (np.random.default_rng(0).uniform(0.1, 1.0, (h, w)) * scale).astype(np.float32)
    points = g.depth_to_points(depth, k)
    assert np.array_equal(g.points_to_depth(points).astype(np.float32), depth)
    u, v, z = g.project_points(points.reshape(-1, 3), k)
    gu, gv = g.pixel_grid(h, w)
    np.testing.assert_allclose(u, gu.ravel(), atol=1e-6 * max(w, 1))
    np.testing.assert_allclose(v, gv.ravel(), atol=1e-6 * max(h, 1))


@given(cameras())
def test_ray_distance_round_trip_and_centre_pixel(camera):
    k, w, h = camera
    depth = np.random.default_rng(1).uniform(0.5, 50.0, (h, w)).astype(np.float32)
    distance = g.depth_to_ray_distance(depth, k)
    np.testing.assert_allclose(g.ray_distance_to_depth(distance, k), depth, rtol=1e-6)
    assert (distance >= depth).all()


def test_ray_distance_of_an_off_axis_pixel_is_the_hypotenuse():
    k = g.make_intrinsics(100.0, 100.0, 0.0, 0.0)
    depth = np.full((1, 101), 2.0, np.float32)
    # pixel (0, 100) sees the direction (1, 0, 1): 45° off the axis
    assert math.isclose(g.depth_to_ray_distance(depth, k)[0, 100], 2.0 * math.sqrt(2), rel_tol=1e-6)


@given(st.floats(1.0, 179.0), st.integers(1, 8000))
def test_fov_focal_round_trip(fov, size):
    assert math.isclose(g.focal_to_fov(g.fov_to_focal(fov, size), size), fov, rel_tol=1e-9)


def test_documented_constant_90_degrees_is_half_the_width():
    assert math.isclose(g.fov_to_focal(90.0, 640), 320.0)


@given(cameras())
def test_normalise_round_trip_and_summary(camera):
    k, w, h = camera
    np.testing.assert_allclose(g.denormalize_intrinsics(g.normalize_intrinsics(k, w, h), w, h), k, atol=1e-12)
    summary = g.focal_summary(k, w, h)
    assert math.isclose(summary["fx_norm"], k[0, 0] / w)
    assert math.isclose(g.fov_to_focal(summary["hfov_deg"], w), k[0, 0], rel_tol=1e-9)


def test_normalised_intrinsics_are_moges_uv_convention():
    """MoGe's normalised K is utils3d's ``normalize_intrinsics(K, (H, W), 'integer-center')`` at the commit MoGe pins
    (EasternJournalist/utils3d@3fab839 ``utils3d/numpy/transforms.py`` lines 387–399: ``[[1/W, 0, 0.5/W],
    [0, 1/H, 0.5/H], [0, 0, 1]] @ K``), in whose uv a pixel centre (i, j) sits at ((j + 0.5)/W, (i + 0.5)/H)
    (``utils3d/numpy/maps.py`` line 68: ``u = linspace(0.5/W, 1 - 0.5/W, W)``); a centred camera is (0.5, 0.5)
    (microsoft/MoGe ``moge/model/v2.py`` line 266)."""
    w, h = 64, 48
    centred = g.make_intrinsics(50.0, 55.0, (w - 1) / 2, (h - 1) / 2)
    normalised = g.normalize_intrinsics(centred, w, h)
    np.testing.assert_allclose(normalised, [[50 / w, 0, 0.5], [0, 55 / h, 0.5], [0, 0, 1]], rtol=0, atol=1e-15)
    off_centre = g.make_intrinsics(50.0, 55.0, 20.25, 30.75)
    written = np.array([[1 / w, 0, 0.5 / w], [0, 1 / h, 0.5 / h], [0, 0, 1]]) @ off_centre  # utils3d, as written there
    np.testing.assert_allclose(g.normalize_intrinsics(off_centre, w, h), written, rtol=0, atol=1e-15)
    uv = np.stack(np.meshgrid(np.linspace(0.5 / w, 1 - 0.5 / w, w), np.linspace(0.5 / h, 1 - 0.5 / h, h)), -1)
    rays = g.ray_directions(off_centre, h, w)  # the ray through each of our pixel centres
    projected = rays @ g.normalize_intrinsics(off_centre, w, h).T
    np.testing.assert_allclose(projected[..., :2] / projected[..., 2:], uv, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g.denormalize_intrinsics(normalised, w, h), centred, rtol=0, atol=1e-12)


def test_normalised_intrinsics_read_back_by_the_moge_folder_layout(tmp_path):
    """The folder adapter's MoGe layout (``.index.txt``, normalised ``intrinsics``) gives back the K that
    `normalize_intrinsics` wrote: one convention on both sides."""
    import json

    from adapters import folder
    from curate.codecs import encode_depth_moge, encode_rgb

    w, h = 40, 30
    k = g.make_intrinsics(33.0, 31.0, 18.25, 15.5)
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "image.png").write_bytes(encode_rgb(np.zeros((h, w, 3), np.uint8), "png"))
    (tmp_path / "a" / "depth.png").write_bytes(encode_depth_moge(np.full((h, w), 2.0, np.float32)))
    (tmp_path / "a" / "meta.json").write_text(json.dumps({"intrinsics": g.normalize_intrinsics(k, w, h).tolist()}))
    (tmp_path / ".index.txt").write_text("a\n")
    options = {**folder.OPTIONS, "label_type": "synthetic", "metric": "true"}
    (sample,) = list(folder.read_unit(str(tmp_path), folder.list_units(str(tmp_path), options)[0], options))
    np.testing.assert_allclose(sample.intrinsics, k, rtol=0, atol=1e-12)


@settings(max_examples=60)
@given(cameras(), st.floats(0.25, 4.0), st.floats(0.25, 4.0), st.integers(0, 5), st.integers(0, 5))
def test_a_point_projects_to_the_same_image_location_after_resize_and_crop(camera, sx, sy, x0, y0):
    k, w, h = camera
    point = np.array([[0.3, -0.2, 2.0]])
    u, v, _ = g.project_points(point, k)
    ur, vr, _ = g.project_points(point, g.resize_intrinsics(k, sx, sy))
    # a continuous image location x (pixel centres at integers) maps to s·(x + 0.5) − 0.5
    np.testing.assert_allclose([ur[0], vr[0]], [sx * (u[0] + 0.5) - 0.5, sy * (v[0] + 0.5) - 0.5], rtol=1e-9)
    uc, vc, _ = g.project_points(point, g.crop_intrinsics(k, x0, y0))
    np.testing.assert_allclose([uc[0], vc[0]], [u[0] - x0, v[0] - y0], rtol=1e-9, atol=1e-9)


def test_resize_by_two_keeps_pixel_edges_aligned():
    k = g.make_intrinsics(100.0, 100.0, 31.5, 23.5)  # centred on a 64×48 image
    k2 = g.resize_intrinsics(k, 0.5, 0.5)
    assert (k2[0, 2], k2[1, 2], k2[0, 0]) == (15.5, 11.5, 50.0)  # still centred on 32×24


def test_crop_and_resize_images_update_k_consistently():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    depth = rng.uniform(1, 5, (48, 64)).astype(np.float32)
    k = g.make_intrinsics(60.0, 60.0, 31.5, 23.5)
    rgb_c, depth_c, k_c = g.crop(rgb, depth, k, 10, 5, 20, 30)
    assert depth_c.shape == (30, 20) and depth_c[0, 0] == depth[5, 10] and k_c[0, 2] == 21.5
    rgb_r, depth_r, k_r = g.resize(rgb, depth, k, 128, 96)
    assert depth_r.shape == (96, 128) and set(np.unique(depth_r)) <= set(np.unique(depth))
    assert k_r[0, 0] == 120.0 and k_r[0, 2] == 63.5


@settings(max_examples=40)
@given(st.floats(0.5, 50.0), st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), cameras())
def test_a_projected_plane_has_the_analytic_depth(distance, tilt_x, tilt_y, camera):
    k, w, h = camera
    # plane n·X = d with n = normalise(tilt_x, tilt_y, 1): along the ray r = K⁻¹[u,v,1], z = d / (n·r)
    n = np.array([tilt_x, tilt_y, 1.0])
    n /= np.linalg.norm(n)
    rays = g.ray_directions(k, h, w)
    analytic = distance / (rays @ n)
    ok = analytic > 0
    points = (rays * analytic[..., None])[ok]
    splat = g.project_to_depth(points, k, h, w)
    np.testing.assert_allclose(splat[ok], analytic[ok], rtol=1e-6)
    assert np.isnan(splat[~ok]).all()


def test_z_buffer_keeps_the_nearest_point_per_pixel():
    k = g.make_intrinsics(10.0, 10.0, 2.0, 2.0)
    points = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 2.0], [0.0, 0.0, 9.0], [0.1, 0.0, 1.0], [0.0, 0.0, -1.0]])
    depth = g.project_to_depth(points, k, 5, 5)
    assert depth[2, 2] == 2.0  # nearest of 5, 2, 9 at the centre
    assert depth[2, 3] == 1.0  # x/z = 0.1 → u = 3
    assert np.isnan(depth).sum() == 23  # the point behind the camera lands nowhere


def test_undistortion_moves_distorted_projections_back_to_the_pinhole_ones():
    import cv2

    k = g.make_intrinsics(300.0, 300.0, 160.0, 120.0)
    dist = np.array([-0.25, 0.08, 0.001, -0.0005, 0.0])
    rng = np.random.default_rng(3)
    points = np.column_stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(-0.3, 0.3, 50), np.ones(50)])
    distorted, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), k, dist)
    u, v = g.undistort_pixels(distorted[:, 0, 0], distorted[:, 0, 1], k, dist, k)
    pu, pv, _ = g.project_points(points, k)
    np.testing.assert_allclose(u, pu, atol=1e-3)
    np.testing.assert_allclose(v, pv, atol=1e-3)


def test_undistorting_an_image_puts_a_distorted_dot_at_its_pinhole_place():
    import cv2

    k = g.make_intrinsics(200.0, 200.0, 100.0, 80.0)
    dist = np.array([-0.3, 0.1, 0.0, 0.0, 0.0])
    point = np.array([[0.35, 0.25, 1.0]])
    (du, dv), = cv2.projectPoints(point, np.zeros(3), np.zeros(3), k, dist)[0][:, 0]
    image = np.zeros((160, 200), np.float32)
    image[int(round(dv)), int(round(du))] = 1.0
    undistorted, k_new = g.undistort_image(image, k, dist, nearest=True)
    rows, cols = np.nonzero(undistorted == 1.0)
    pu, pv, _ = g.project_points(point, k_new)
    assert abs(cols.mean() - pu[0]) < 1.5 and abs(rows.mean() - pv[0]) < 1.5


def _one_area_resize(image, long_side):
    import cv2

    h, w = image.shape[:2]
    scale = long_side / max(h, w)
    return cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)


def test_shrinking_by_one_exact_halving_is_opencvs_area_resize_pixel_for_pixel():
    rng = np.random.default_rng(0)
    for shape, long_side in (((480, 640), 320), ((480, 640, 3), 320), ((240, 320, 3), 160), ((96, 128), 64)):
        image = rng.integers(0, 256, shape, dtype=np.uint8)
        assert np.array_equal(g.shrink_area(image, long_side), _one_area_resize(image, long_side))


def test_shrinking_far_keeps_the_size_and_stays_within_a_level_of_the_area_resize_on_average():
    from adapters import synthetic

    options = {**synthetic.OPTIONS, "resolutions": ["1920x1280"], "frames_per_scene": 1, "scenes": 2}
    for sample in (s for u in synthetic.list_units("", options) for s in synthetic.read_unit("", u, options)):
        for long_side in (320, 160):
            small, reference = g.shrink_area(sample.rgb, long_side), _one_area_resize(sample.rgb, long_side)
            assert small.shape == reference.shape
            assert np.abs(small.astype(int) - reference).mean() < 1.5
    image = np.zeros((10, 12, 3), np.uint8)
    assert g.shrink_area(image, 64) is image  # never enlarged
