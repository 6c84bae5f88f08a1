"""The run's shard index, ``RUN/index.json``: every shard with its count, bytes, sha256, sources, focal bins."""

from __future__ import annotations

import json
import os
from bisect import bisect_right
from collections import Counter

# Coarse horizontal-FOV bins (degrees) for the per-shard camera summary; the focal stage has finer ones.
FOCAL_BIN_EDGES_DEG = (0, 30, 45, 60, 75, 90, 105, 120, 180)


def focal_bin(hfov_deg: float) -> str:
    """Label of the horizontal-FOV bin holding ``hfov_deg``, like ``"45-60"``."""
    edges = FOCAL_BIN_EDGES_DEG
    i = min(max(bisect_right(edges, hfov_deg) - 1, 0), len(edges) - 2)
    return f"{edges[i]}-{edges[i + 1]}"


def build_index(shard_records: list[dict]) -> dict:
    """Merge per-task shard records into the run index (shards sorted by name)."""
    shards = sorted(shard_records, key=lambda r: r["name"])
    sources: Counter = Counter()
    bins: Counter = Counter()
    for record in shards:
        sources.update(record["sources"])
        bins.update(record["focal_bins"])
    return {
        "format": "curate-webdataset/1",
        "members": ["rgb.jpg|rgb.png", "depth.exr", "meta.json"],
        "num_shards": len(shards),
        "num_samples": sum(r["count"] for r in shards),
        "bytes": sum(r["bytes"] for r in shards),
        "sources": dict(sorted(sources.items())),
        "focal_bins": dict(sorted(bins.items(), key=lambda kv: float(kv[0].split("-")[0]))),
        "shards": shards,
    }


def write_index(run_dir: str, index: dict) -> str:
    path = os.path.join(run_dir, "index.json")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(index, f, indent=1, sort_keys=True)
    os.replace(tmp, path)
    return path


def read_index(path_or_run_dir: str) -> dict:
    """Read ``index.json`` given its path or its run directory."""
    path = path_or_run_dir
    if os.path.isdir(path):
        path = os.path.join(path, "index.json")
    with open(path) as f:
        return json.load(f)
