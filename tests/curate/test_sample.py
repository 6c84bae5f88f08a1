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
