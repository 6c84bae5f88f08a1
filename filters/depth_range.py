"""Depth range: each source's physical range ``[min, max]`` in metres (``filters.depth_range.range`` in
``configs/<source>.toml``). Pixels outside it become unknown (``mode = "invalidate"``, the default: clamping
would invent geometry) or are clipped to the bounds (``mode = "clip"``). Sky (+inf) is left alone. Non-metric
sources are not ranged (their units are arbitrary).

The scores are taken on the depth as the adapter gave it, before invalidation: ``below_frac`` and ``above_frac``
(fractions of the finite pixels), ``median`` and ``p99`` (metres, estimated from ≤ 16384 evenly strided finite
pixels). Reasons: ``depth_range_median`` (median above the range: probably the wrong source or units) and
``depth_range_scale`` (p99 beyond ``max_p99_ratio`` × max: a unit or scale error). Too little valid depth after
invalidation is the coverage filter's call.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from curate.geometry import finite_percentiles
from curate.sample import depth_census

NAME = "depth_range"
THRESHOLDS = {"range": [0.0, 1.0e6], "mode": "invalidate", "max_p99_ratio": 1.5}
CHOICES = {"mode": ("invalidate", "clip")}
_STRIDE_TARGET = 1 << 14


def score(sample, thresholds: dict) -> dict[str, float]:
    low, high = thresholds["range"]
    depth = sample.depth
    scores = {"metric": 1.0 if sample.metric else 0.0, "range_max": float(high),
              "below_frac": 0.0, "above_frac": 0.0, "median": math.nan, "p99": math.nan}
    found = finite_percentiles(depth.ravel()[:: max(1, depth.size // _STRIDE_TARGET)], [50, 99])
    if found is None:
        return scores
    median, p99 = found
    census = depth_census(depth)
    finite = max(census.finite + census.neginf, 1)  # validated maps have no -inf
    scores.update(median=float(median), p99=float(p99), below_frac=census.count_below(low) / finite,
                  above_frac=census.count_finite_above(high) / finite)
    return scores


def transform(sample, thresholds: dict):
    """The sample with out-of-range pixels invalidated (NaN) or clipped; unchanged for relative depth."""
    if not sample.metric:
        return sample
    low, high = thresholds["range"]
    depth = sample.depth
    census = depth_census(depth)
    if not census.count_below(low) and not census.count_finite_above(high):
        return sample
    outside = (depth < low) | (np.isfinite(depth) & (depth > high))
    if thresholds["mode"] == "clip":
        fixed = np.where(np.isinf(depth), depth, np.clip(depth, low, high)).astype(np.float32)
    else:
        fixed = np.where(outside, np.float32(np.nan), depth).astype(np.float32)
    return dataclasses.replace(sample, depth=fixed)


def decide(scores: dict[str, float], thresholds: dict) -> str | None:
    if not scores["metric"] or math.isnan(scores["median"]):
        return None
    high = thresholds["range"][1]
    if scores["median"] > high:
        return "depth_range_median"
    if scores["p99"] > thresholds["max_p99_ratio"] * high:
        return "depth_range_scale"
    return None
