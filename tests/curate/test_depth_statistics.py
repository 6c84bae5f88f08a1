"""The per-sample statistics keep numpy's values to the last bit while costing less (issue 19)."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import filters
from curate.config import resolve
from curate.geometry import percentile, percentiles

finite32 = st.floats(-1e6, 1e6, width=32, allow_nan=False)


@given(arrays(np.float32, st.integers(1, 400), elements=finite32),
       st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=4))
def test_percentiles_equal_numpys_to_the_bit(values, q):
    assert percentiles(values, q) == np.percentile(values, q).tolist()


@given(arrays(np.float32, st.integers(1, 400), elements=finite32), st.floats(0, 100, allow_nan=False))
def test_one_percentile_equals_numpys_to_the_bit_in_the_values_dtype(values, q):
    assert percentile(values, q) == float(np.percentile(values, q))


def test_percentiles_of_ties_and_of_one_value():
    assert percentiles(np.array([3.0, 3.0, 3.0], np.float32), [5, 50, 95]) == [3.0, 3.0, 3.0]
    assert percentiles(np.array([7.5], np.float32), [0, 100]) == [7.5, 7.5]


def test_thresholds_reach_each_family_as_in_the_config():
    values = resolve("synthetic", "x", sets=["filters.blur.max=0.4", "filters.depth_range.range=[0.5,80]"]).values
    assert filters._thresholds_by_family(values) == {f.NAME: filters.family_thresholds(values, f.NAME)
                                                    for f in filters.CHAIN}
