"""The manifest: one parquet row for every sample a run saw, kept, dropped or error.

Focal length is given in three forms: pixels (fx, fy, cx, cy at the stored width × height), ``fx_norm`` =
fx / width, and ``hfov_deg``. Depth statistics are over finite depth (metres when ``metric``); ``valid_frac``
counts finite pixels, ``sky_frac`` the +inf ones. ``shard``, ``offset`` and ``size`` locate a stored sample's
members in its tar (byte offset of the first header, bytes spanned), so a loader can read any one sample
directly; ``crc32`` is ``zlib.crc32`` of exactly those bytes, so a reader can check what it fetched. ``scores``
holds every filter score by name.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from curate.geometry import finite_percentiles, focal_summary
from curate.sample import depth_census

STATUSES = ("kept", "dropped", "error")

SCHEMA = pa.schema([
    ("key", pa.string()),
    ("source", pa.string()),
    ("scene", pa.string()),
    ("unit", pa.string()),
    ("task", pa.int32()),
    ("status", pa.string()),
    ("reason", pa.string()),
    ("width", pa.int32()),
    ("height", pa.int32()),
    ("fx", pa.float64()),
    ("fy", pa.float64()),
    ("cx", pa.float64()),
    ("cy", pa.float64()),
    ("fx_norm", pa.float64()),
    ("hfov_deg", pa.float64()),
    ("label_type", pa.string()),
    ("metric", pa.bool_()),
    ("domain", pa.string()),
    ("valid_frac", pa.float64()),
    ("sky_frac", pa.float64()),
    ("depth_p5", pa.float64()),
    ("depth_p50", pa.float64()),
    ("depth_p95", pa.float64()),
    ("shard", pa.string()),
    ("offset", pa.int64()),
    ("size", pa.int64()),
    ("crc32", pa.int64()),
    ("scores", pa.map_(pa.string(), pa.float64())),
])


PERCENTILE_SAMPLE = 1 << 16


def depth_stats(depth: np.ndarray) -> dict[str, float]:
    """Valid and sky fractions, and the 5/50/95th percentiles of the finite depth (NaN when there is none).

    Fractions are exact; percentiles are estimated from the finite pixels among at most 65536 taken at an
    even stride over the image (deterministic).
    """
    census = depth_census(depth)
    stats = {"valid_frac": (census.finite + census.neginf) / depth.size, "sky_frac": census.sky / depth.size}
    found = finite_percentiles(depth.ravel()[:: max(1, depth.size // PERCENTILE_SAMPLE)], [5, 50, 95])
    p5, p50, p95 = found if found is not None else [float("nan")] * 3
    stats.update(depth_p5=float(p5), depth_p50=float(p50), depth_p95=float(p95))
    return stats


def sample_row(sample, *, unit: str, task: int, status: str, reason: str | None = None,
               shard: str | None = None, scores: dict[str, float] | None = None) -> dict[str, Any]:
    """The manifest row of a sample that passed validation."""
    focal = focal_summary(sample.intrinsics, sample.width, sample.height)
    return {
        "key": sample.key, "source": sample.source, "scene": sample.scene, "unit": unit, "task": task,
        "status": status, "reason": reason, "width": sample.width, "height": sample.height,
        "fx": focal["fx"], "fy": focal["fy"], "cx": focal["cx"], "cy": focal["cy"],
        "fx_norm": focal["fx_norm"], "hfov_deg": focal["hfov_deg"], "label_type": sample.label_type,
        "metric": bool(sample.metric), "domain": sample.domain, **depth_stats(sample.depth),
        "shard": shard, "scores": sorted((scores or {}).items()),
    }


def error_row(key: str, *, source: str, unit: str, task: int, reason: str, scene: str = "") -> dict[str, Any]:
    """The manifest row of something that never became a valid sample: only what is known is filled in."""
    row = {name: None for name in SCHEMA.names}
    row.update(key=key, source=source, scene=scene or unit, unit=unit, task=task, status="error",
               reason=reason, scores=[])
    return row
