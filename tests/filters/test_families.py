import dataclasses
import math

import cv2
import numpy as np
import pytest
from skimage.measure import blur_effect

import filters
from adapters import synthetic
from curate.config import resolve
from filters import blur, coverage, depth_range, exposure, topdown

VALUES = resolve("synthetic", "x").values
OPTIONS = {**synthetic.OPTIONS, "resolutions": ["160x120"], "frames_per_scene": 1}


def sample(unit="room_0000", **changes):
    s = next(synthetic.read_unit("", unit, OPTIONS))
    return dataclasses.replace(s, **changes)


def th(name):
    return filters.family_thresholds(VALUES, name)


def test_the_blur_effect_is_scikit_images_to_float64s_rounding():
    """Crete's re-blur ratio as scikit-image computes it in float64 (skimage 0.26, skimage/measure/_blur_effect.py
    lines 83–96: ``ndi.uniform_filter1d``, ``sobel`` along each axis, sums over ``slice(2, s − 1)``), on noise,
    smooth, binary and plain images of every small size, for odd window lengths. The float32 computation it
    replaced was 4·10⁻⁷ off; where there is no gradient at all skimage's ε floor (line 90) gives 1, ours NaN."""
    rng = np.random.default_rng(1)
    worst = 0.0
    for trial in range(160):
        h, w = (int(v) for v in rng.integers(4, 70, 2))
        gray = rng.integers(0, 256, (h, w)).astype(np.uint8)
        if trial % 4 == 1:
            gray = cv2.GaussianBlur(gray, (5, 5), 2)
        if trial % 4 == 2:
            gray = np.where(rng.random((h, w)) < 0.5, 0, 255).astype(np.uint8)
        if trial % 4 == 3:
            gray = np.ascontiguousarray(np.repeat(gray, 2, axis=1)[:, :w])  # steps of two pixels
        for h_size in (1, 3, 11, 31):
            ours = blur.crete_blur(gray, h_size)
            theirs = blur_effect(gray, h_size=h_size, reduce_func=None)
            for mine, reference in zip(ours, theirs, strict=True):
                worst = max(worst, abs(mine - reference) / reference)
    assert worst < 1e-12
    rotated = blur.rotated_centre(np.random.default_rng(2).integers(0, 256, (240, 320)).astype(np.uint8))
    np.testing.assert_allclose(blur.crete_blur(rotated), blur_effect(rotated, h_size=11, reduce_func=None), rtol=1e-12)
    assert all(math.isnan(v) for v in blur.crete_blur(np.full((40, 60), 7, np.uint8)))
    with pytest.raises(ValueError, match="h_size"):
        blur.crete_blur(rotated, 12)


def test_all_nan_depth_is_dropped_for_coverage_with_a_clear_reason():
    s = sample(depth=np.full((120, 160), np.nan, np.float32))
    _, scores, reason = filters.evaluate(s, VALUES)
    assert reason == "coverage_low" and scores["coverage.valid_frac"] == 0.0


def test_a_constant_image_is_low_contrast_not_an_exception():
    s = sample(rgb=np.full((120, 160, 3), 128, np.uint8))
    _, scores, reason = filters.evaluate(s, VALUES)
    assert reason == "exposure_low_contrast"
    assert math.isnan(scores["blur.b4"])


def test_sparse_lidar_needs_points_not_a_fraction():
    depth = np.full((120, 160), np.nan, np.float32)
    depth[::10, ::10] = 5.0  # 192 points, 1 % of the image
    lidar = sample(depth=depth, label_type="lidar")
    assert coverage.decide(coverage.score(lidar, th("coverage")), th("coverage")) is None
    dense = sample(depth=depth)
    assert coverage.decide(coverage.score(dense, th("coverage")), th("coverage")) == "coverage_low"


def test_depth_range_invalidates_or_clips_and_leaves_sky_alone():
    depth = np.array([[0.001, 1.0, 3000.0, np.inf]], np.float32)
    s = sample(depth=depth, rgb=np.zeros((1, 4, 3), np.uint8))
    t = {"range": [0.01, 2500.0], "mode": "invalidate", "max_p99_ratio": 1.5}
    out = depth_range.transform(s, t).depth
    assert np.isnan(out[0, 0]) and out[0, 1] == 1.0 and np.isnan(out[0, 2]) and np.isposinf(out[0, 3])
    clipped = depth_range.transform(s, {**t, "mode": "clip"}).depth
    assert clipped.tolist() == [[np.float32(0.01), 1.0, 2500.0, np.inf]]
    assert s.depth[0, 2] == 3000.0  # the input is not modified
    scores = depth_range.score(s, t)
    assert scores["below_frac"] == scores["above_frac"] == 1 / 3


def test_depth_in_millimetres_is_caught_as_a_scale_error():
    s = sample()
    t = {"range": [0.01, 20.0], "mode": "invalidate", "max_p99_ratio": 1.5}
    in_mm = dataclasses.replace(s, depth=s.depth * 1000)
    assert depth_range.decide(depth_range.score(in_mm, t), t) == "depth_range_median"
    assert depth_range.decide(depth_range.score(s, t), t) is None


def test_relative_depth_is_not_ranged():
    s = sample(metric=False)
    s = dataclasses.replace(s, depth=s.depth * 1e4)
    t = {"range": [0.01, 20.0], "mode": "invalidate", "max_p99_ratio": 1.5}
    assert depth_range.transform(s, t) is s and depth_range.decide(depth_range.score(s, t), t) is None


def test_topdown_says_which_evidence_it_used():
    s = sample()
    assert topdown.score(s, th("topdown"))["evidence_gravity"] == 1.0
    blind = dataclasses.replace(s, gravity=None)
    scores = topdown.score(blind, th("topdown"))
    assert scores["evidence_gravity"] == 0.0 and not math.isnan(scores["plane_inliers"])


def test_a_wall_close_up_has_no_ordering_without_gravity():
    wall = synthetic.Scene("wall", "room", [synthetic.Primitive("plane", np.full(3, 0.5),
                                                                 normal=np.array([1.0, 0, 0]), offset=2.5)], False)
    pose = synthetic.look_at(np.array([0.0, 0, 1.5]), np.array([1.0, 0, 1.5]))
    k = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    rgb, depth = synthetic.render(wall, pose, k, 120, 160, np.random.default_rng(0))
    scores = topdown.geometry_scores(depth, k)
    assert scores["plane_inliers"] == 1.0 and scores["normal_angle_deg"] < 1.0 and scores["spread"] < 1.01
    assert topdown.decide({"evidence_gravity": 0.0, "elevation_deg": math.nan, **scores},
                          th("topdown")) == "topdown_no_ordering"


@pytest.mark.parametrize("shape", [(480, 640, 3), (481, 643, 3), (1, 1, 3), (5, 3, 3), (7, 9, 4), (6, 6, 1)])
def test_the_exposure_probe_is_every_fourth_pixel(shape):
    rgb = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    for image in (rgb, rgb[:, ::-1], rgb[1:]):  # contiguous, and views that are not
        probe = exposure.every_fourth_pixel(image)
        assert probe.flags.c_contiguous and np.array_equal(probe, image[::4, ::4])


def test_exposure_percentiles_come_from_the_histogram():
    s = sample(rgb=np.tile(np.arange(256, dtype=np.uint8)[None, :, None], (4, 1, 3)))
    scores = exposure.score(dataclasses.replace(s, depth=np.ones((4, 256), np.float32)), th("exposure"))
    assert scores["median"] in (127.0, 128.0) and scores["p1"] <= 3 and scores["p99"] >= 252


@pytest.mark.parametrize("key", ["filters.blur.max=0.5", "filters.enabled=exposure,coverage"])
def test_thresholds_are_config_keys(key):
    values = resolve("synthetic", "x", sets=[key]).values
    name, _, text = key.partition("=")
    assert values[name] in (0.5, ["exposure", "coverage"])


def test_unknown_family_or_mode_is_refused():
    from curate.config import ConfigError

    with pytest.raises(ConfigError, match="choose from depth_range, coverage, exposure, blur, topdown"):
        resolve("synthetic", "x", sets=["filters.enabled=blurr"])
    with pytest.raises(ConfigError, match="invalidate, clip"):
        resolve("synthetic", "x", sets=["filters.depth_range.mode=clamp"])
