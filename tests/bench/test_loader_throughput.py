"""The loader benchmark's order of measurement (`bench/loader_throughput.py`): `paired_ratio`, two loaders in turns
of ``chunk`` samples, which of them goes first alternating, and the ratio of their rates over the whole epoch; and
`round_order`, each S3 loader beside its local one."""

from __future__ import annotations

import itertools

import pytest

from bench.loader_throughput import paired_ratio, round_order


def test_paired_ratio_alternates_turns_and_divides_the_rates():
    clock, order = [0.0], []

    def samples(name: str, seconds_each: float, count: int):
        for _ in range(count):
            clock[0] += seconds_each
            order.append(name)
            yield None

    ratio = paired_ratio(samples("a", 1.0, 100), samples("b", 4.0, 70), chunk=32, clock=lambda: clock[0])

    assert ratio == pytest.approx((70 / 280) / (100 / 100))
    # a, b | b, a | a, b (6 left) | b (none left), a (4 left) | both done
    assert [(name, len(list(run))) for name, run in itertools.groupby(order)] == [
        ("a", 32), ("b", 64), ("a", 64), ("b", 6), ("a", 4)]


def test_paired_ratio_reads_both_to_their_end_whatever_their_lengths():
    clock = [0.0]

    def samples(count: int):
        for _ in range(count):
            clock[0] += 0.5
            yield None

    assert paired_ratio(samples(3), samples(200), chunk=8, clock=lambda: clock[0]) == pytest.approx(1.0)


def test_each_s3_loader_runs_beside_its_local_one_and_the_pair_alternates():
    names = ["floor", "wds", "stream", "stream decode", "torch2", "s3 stream", "s3 wds", "s3 torch2"]
    assert round_order(names, 0) == ["floor", "wds", "s3 wds", "stream", "s3 stream", "stream decode", "torch2",
                                     "s3 torch2"]
    assert round_order(names, 1) == ["floor", "s3 wds", "wds", "s3 stream", "stream", "stream decode", "s3 torch2",
                                     "torch2"]
    assert round_order(["floor", "stream"], 3) == ["floor", "stream"]  # a local-only run


def test_several_pairs_a_round_alternate_which_goes_first_and_the_next_round_starts_the_other_way():
    names = ["floor", "wds", "stream", "s3 wds", "s3 stream"]
    assert round_order(names, 0, {"stream": 3}) == ["floor", "wds", "s3 wds", "stream", "s3 stream", "s3 stream",
                                                    "stream", "stream", "s3 stream"]
    assert round_order(names, 1, {"stream": 3}) == ["floor", "s3 wds", "wds", "s3 stream", "stream", "stream",
                                                    "s3 stream", "s3 stream", "stream"]
    assert round_order(names, 0, {"stream": 1}) == round_order(names, 0)
