"""The run directory's summaries (index.json, stats.json), built from its markers and manifests.

The manifests are the source of truth for what was kept: ``stats.json`` and each shard's ``skip_keys`` in
``index.json`` (samples stored in a shard whose status is not ``kept``, after a later ``curate filter``) are
derived from them, so a run and a re-filtered run are summarised the same way.
"""

from __future__ import annotations

from collections import Counter, defaultdict

from curate.stats import reason_code
from manifests.read import read_manifests
from sharding.catalogue import write_catalogue
from sharding.index import build_index


def manifest_stats(run_dir: str, names: list[str] | None = None) -> tuple[dict, dict[str, list[str]]]:
    """Counts per source (seen / kept / dropped / error, reasons by code) and, per shard, its non-kept keys."""
    table = read_manifests(run_dir, columns=["key", "source", "status", "reason", "shard"], names=names).to_pydict()
    per_source: dict[str, Counter] = defaultdict(Counter)
    skip: dict[str, list[str]] = defaultdict(list)
    for key, source, status, reason, shard in zip(*table.values(), strict=True):
        counter = per_source[source]
        counter["seen"] += 1
        counter[status] += 1
        if status != "kept":
            counter[f"{status}:{reason_code(reason)}"] += 1
            if shard:
                skip[shard].append(key)
    by_source, totals = {}, Counter()
    for source, counter in sorted(per_source.items()):
        entry = {name: counter.get(name, 0) for name in ("seen", "kept", "dropped", "error")}
        for status in ("dropped", "error"):
            found = {k.split(":", 1)[1]: v for k, v in counter.items() if k.startswith(status + ":")}
            entry[f"{status}_reasons"] = dict(sorted(found.items(), key=lambda kv: (-kv[1], kv[0])))
        by_source[source] = entry
        totals.update({k: entry[k] for k in ("seen", "kept", "dropped", "error")})
    stats = {"totals": {k: totals.get(k, 0) for k in ("seen", "kept", "dropped", "error")}, "by_source": by_source}
    return stats, {shard: sorted(keys) for shard, keys in skip.items()}


def duplicate_keys(run_dir: str, names: list[str]) -> list[str]:
    """Keys that rows of more than one task carry (two samples named alike), sorted."""
    table = read_manifests(run_dir, columns=["key", "task"], names=names)
    if not table.num_rows:
        return []
    counts = table.group_by("key").aggregate([("task", "count_distinct")])
    return sorted(k for k, n in zip(counts["key"].to_pylist(), counts["task_count_distinct"].to_pylist(),
                                    strict=True) if n > 1)


def finalize(run_dir: str) -> dict:
    """Write ``index.json`` (from the tasks' markers: shards with skip lists from the manifests, thumbnail
    tars, the list of manifests) and ``stats.json`` (the run directory may be any fsspec URL). Keys that more
    than one task stored are listed in ``stats.json`` as ``duplicate_keys``."""
    from curate.store import Store

    store = Store(run_dir)
    markers = [store.read_json(f"_done/{name}") for name in store.listdir("_done") if name.endswith(".json")]
    planned = store.read_json("plan.json")["tasks"]
    names = sorted(m["manifest"] for m in markers)
    stats, skip = manifest_stats(run_dir, names)
    records = []
    for record in (s for m in markers for s in m["shards"]):
        keys = skip.get(record["name"], [])
        records.append({**record, "skip_keys": keys, "num_kept": record["count"] - len(keys)})
    index = build_index(records)
    index["num_kept"] = sum(r["num_kept"] for r in records)
    index["manifests"] = names
    index["thumbs"] = sorted((t for m in markers for t in m.get("thumbs", [])), key=lambda r: r["name"])
    write_catalogue(run_dir, markers)  # the stream's one-file catalogue of the kept samples
    store.write_json("index.json", index)
    duplicates = duplicate_keys(run_dir, names)
    if duplicates:
        stats["duplicate_keys"] = duplicates
    stats.update(
        tasks_planned=len(planned),
        tasks_done=len(markers),
        shards=index["num_shards"],
        shard_bytes=index["bytes"],
        focal_bins=index["focal_bins"],
    )
    store.write_json("stats.json", stats)
    return stats
