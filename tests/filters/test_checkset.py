"""The filters on the labelled check set: degraded cases are dropped by the right family, good ones are kept."""

import pytest

from curate.config import resolve
from tests.filters import checkset


@pytest.fixture(scope="module")
def results():
    return checkset.quality(checkset.build(), resolve("synthetic", "x").values)


@pytest.mark.parametrize("category", ["motion_blur", "defocus", "over_exposed", "under_exposed", "topdown_gravity",
                                      "depth_in_millimetres", "depth_too_sparse"])
def test_degraded_cases_are_caught_with_at_least_95_percent_recall(results, category):
    assert results[1][category]["correct"] >= 0.95, results[1][category]


def test_without_gravity_most_top_down_views_are_still_caught(results):
    assert results[1]["topdown_geometry"]["correct"] >= 0.9


@pytest.mark.parametrize("category", ["sharp_textured", "sharp_textureless", "dark_night", "oblique_gravity",
                                      "oblique_geometry", "forward_gravity", "forward_geometry"])
def test_no_false_drops_of_good_views(results, category):
    assert results[1][category]["correct"] == 1.0, results[1][category]


def test_each_family_is_precise(results):
    for name in ("blur", "exposure", "topdown", "depth_range", "coverage"):
        assert results[0][name]["precision"] == 1.0, (name, results[0][name])
