import numpy as np
import pytest

from curate.sample import Sample, SampleError


def make(**overrides) -> Sample:
    fields = dict(
        key="src/scene/cam0/000001",
        rgb=np.zeros((4, 6, 3), np.uint8),
        depth=np.ones((4, 6), np.float32),
        intrinsics=np.array([[5.0, 0, 3], [0, 5.0, 2], [0, 0, 1]]),
        label_type="synthetic", metric=True, source="src", scene="scene", domain="indoor",
    )
    fields.update(overrides)
    return Sample(**fields)


def test_a_valid_sample_with_unknown_and_sky_passes():
    depth = np.ones((4, 6), np.float32)
    depth[0, 0], depth[1, 1] = np.nan, np.inf
    make(depth=depth, cam_to_world=np.eye(4), gravity=np.array([0.0, 1.0, 0.0])).validate()


@pytest.mark.parametrize(
    "overrides, field, words",
    [
        (dict(depth=np.ones((4, 5), np.float32)), "depth", "does not match rgb"),
        (dict(depth=np.ones((4, 6), np.float64)), "depth", "float32"),
        (dict(rgb=np.zeros((4, 6, 3), np.float32)), "rgb", "uint8"),
        (dict(rgb=np.zeros((4, 6), np.uint8)), "rgb", "H×W×3"),
        (dict(intrinsics=np.array([[5.0, 0.1, 3], [0, 5, 2], [0, 0, 1]])), "intrinsics", "skew"),
        (dict(intrinsics=np.array([[-5.0, 0, 3], [0, 5, 2], [0, 0, 1]])), "intrinsics", "positive"),
        (dict(intrinsics=np.array([[5.0, 0, 3], [0, 5, 2], [0, 1, 1]])), "intrinsics", "bottom row"),
        (dict(intrinsics=np.eye(3, dtype=np.float32)), "intrinsics", "float64"),
        (dict(depth=-np.ones((4, 6), np.float32)), "depth", "negative"),
        (dict(depth=np.full((4, 6), -np.inf, np.float32)), "depth", "-inf"),
        (dict(label_type="stereo"), "label_type", "synthetic, sfm, lidar"),
        (dict(domain="space"), "domain", "indoor"),
        (dict(cam_to_world=np.diag([1.0, 1.0, -1.0, 1.0])), "cam_to_world", "rotation"),
        (dict(gravity=np.array([0.0, 2.0, 0.0])), "gravity", "unit"),
    ],
)
def test_validate_names_the_key_field_and_problem(overrides, field, words):
    with pytest.raises(SampleError) as info:
        make(**overrides).validate()
    message = str(info.value)
    assert message.startswith("src/scene/cam0/000001: " + field), message
    assert words in message


@pytest.mark.parametrize("key", ["a/b.c", "a//b", "a/b c", "", "/a", "a/ü"])
def test_bad_key_characters_are_refused(key):
    with pytest.raises(SampleError, match="key"):
        make(key=key).validate()


def test_a_zero_size_image_is_refused_with_a_reason():
    with pytest.raises(SampleError, match="rgb: shape must be H×W×3"):
        make(rgb=np.zeros((0, 6, 3), np.uint8), depth=np.zeros((0, 6), np.float32)).validate()


# ------------------------------------------------------------------------------------- the depth census

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from curate.sample import DepthCensus, depth_census  # noqa: E402

any_depth = hnp.arrays(np.float32, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=30),
                       elements=st.floats(-5, 5, width=32) | st.sampled_from([np.nan, np.inf, -np.inf, 0.0, 1e6]))


@settings(max_examples=200, deadline=None)
@given(any_depth, st.floats(-6, 6, width=32) | st.sampled_from([0.0, 1e6, 65504.0]))
def test_the_census_answers_what_direct_counts_answer(depth, threshold):
    census = DepthCensus(depth)
    assert census.size == depth.size
    assert census.nan == np.count_nonzero(np.isnan(depth))
    assert census.sky == np.count_nonzero(depth == np.inf)
    assert census.neginf == np.count_nonzero(depth == -np.inf)
    assert census.finite == np.count_nonzero(np.isfinite(depth))
    assert census.count_below(threshold) == np.count_nonzero(depth < threshold)
    assert census.count_finite_above(threshold) == np.count_nonzero(np.isfinite(depth) & (depth > threshold))
    assert (census.high > 0) == bool(np.any(depth > 0))


def test_the_census_is_kept_for_its_map_only_and_never_keeps_the_map_alive():
    import gc
    import weakref

    depth = np.ones((8, 8), np.float32)
    assert depth_census(depth) is depth_census(depth)
    other = depth.copy()
    other[0, 0] = np.nan
    assert depth_census(other).nan == 1 and depth_census(depth).nan == 0
    gone = weakref.ref(depth)
    del depth
    gc.collect()
    assert gone() is None  # the kept census holds its map by a weak reference


# The pose check spells np.allclose out (its overhead was most of a sample's validation); np.allclose is the judge.
_near = st.floats(-3.0, 3.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(st.lists(_near, min_size=4, max_size=4), st.lists(_near, min_size=9, max_size=9),
       st.sampled_from([1e-9, 1e-8, 1.0e-5, 2e-5]))
def test_the_pose_check_accepts_exactly_what_np_allclose_accepts(bottom, rotation_error, scale):
    from curate.geometry import quaternion_to_matrix

    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(0.9, 0.1, -0.3, 0.2) + np.asarray(rotation_error).reshape(3, 3) * scale
    pose[:3, 3] = [1.0, -2.0, 3.0]
    pose[3] += np.asarray(bottom) * scale
    rotation = pose[:3, :3]
    expected = np.allclose(pose[3], [0, 0, 0, 1]) and np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-5)
    sample = Sample("test/s/cam/0000", np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32),
                    np.array([[4.0, 0, 1.5], [0, 4.0, 1.5], [0, 0, 1]]), "synthetic", True, "test", "s", "indoor",
                    cam_to_world=pose)
    try:
        sample.validate()
        accepted = True
    except SampleError:
        accepted = False
    assert accepted == expected
