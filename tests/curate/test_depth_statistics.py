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


any32 = st.floats(width=32) | st.sampled_from([np.nan, np.inf, -np.inf])


@given(arrays(np.float32, st.integers(1, 400), elements=any32),
       st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=4))
def test_finite_percentiles_equal_numpys_on_the_finite_values(values, q):
    """The manifest and the depth-range filter count NaN and ±inf instead of removing them: the judge is
    numpy on ``values[np.isfinite(values)]``; a strided probe (as they pass) gives the same."""
    from curate.geometry import finite_percentiles

    finite = values[np.isfinite(values)]
    expected = np.percentile(finite, q).tolist() if finite.size else None
    assert finite_percentiles(values, q) == expected
    assert finite_percentiles(np.repeat(values, 3)[::3], q) == expected


@given(arrays(np.float32, st.integers(1, 300), elements=any32), st.data())
def test_order_statistics_are_the_sorted_values_at_their_ranks(values, data):
    """Any set of ranks, runs of neighbours included (a rank just above a pivot is found by a minimum)."""
    from curate.geometry import order_statistics

    ranks = sorted(set(data.draw(st.lists(st.integers(0, values.size - 1), min_size=1, max_size=8))))
    if data.draw(st.booleans()):
        ranks = sorted(set(ranks) | {r + 1 for r in ranks if r + 1 < values.size})
    found = order_statistics(values, ranks)
    ordered = np.sort(values)
    for rank in ranks:  # equal values are alike: −0 and +0 may come in either order, as from a sort
        assert found[rank] == ordered[rank] or (np.isnan(found[rank]) and np.isnan(ordered[rank]))


def test_finite_percentiles_of_nothing_finite_is_none():
    from curate.geometry import finite_percentiles

    assert finite_percentiles(np.array([np.nan, np.inf, -np.inf], np.float32), [50]) is None
    assert finite_percentiles(np.zeros(0, np.float32), [50]) is None


nonnegative32 = st.floats(0, 1e6, width=32) | st.sampled_from([0.0, np.inf, np.nan])


@given(arrays(np.float32, st.integers(1, 3000), elements=nonnegative32), st.data())
def test_selection_on_the_bits_of_nonnegative_floats_is_numpys(values, data):
    """Depth is never negative, so selection partitions its bits as integers (numpy's vectorised path): the
    ranks, percentiles and finite percentiles still equal numpy's on the floats, NaN last, +inf before it."""
    from curate.geometry import finite_percentiles, order_statistics

    ranks = sorted(set(data.draw(st.lists(st.integers(0, values.size - 1), min_size=1, max_size=6))))
    ordered = np.sort(values)
    found = order_statistics(values, ranks)
    assert all(found[r] == ordered[r] or (np.isnan(found[r]) and np.isnan(ordered[r])) for r in ranks)
    q = data.draw(st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=4))
    finite = values[np.isfinite(values)]
    assert finite_percentiles(values, q) == (np.percentile(finite, q).tolist() if finite.size else None)
    if finite.size:
        assert percentile(finite, q[0]) == float(np.percentile(finite, q[0]))


def test_a_sign_bit_anywhere_keeps_the_float_order():
    """−0, a negative NaN or a negative number would sort wrongly as integers (first, not equal or last)."""
    from curate.geometry import order_statistics

    negative_nan = np.array([0xFFC00000], np.uint32).view(np.float32)[0]
    for odd in (np.float32(-0.0), negative_nan, np.float32(-2.5)):
        values = np.array([3.0, odd, 1.0, np.inf, 0.0, 2.0, np.nan], np.float32)
        ordered = np.sort(values)
        found = order_statistics(values, list(range(values.size)))
        for rank in range(values.size):
            assert found[rank] == ordered[rank] or (np.isnan(found[rank]) and np.isnan(ordered[rank])), (odd, rank)
        assert percentile(values[np.isfinite(values)], 50) == float(np.percentile(values[np.isfinite(values)], 50))
