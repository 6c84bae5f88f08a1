"""Counters of a task and their merge over a run. Reasons are counted by their code: the text before ':'."""

from __future__ import annotations

from collections import Counter, defaultdict


def reason_code(reason: str | None) -> str:
    return (reason or "").partition(":")[0].strip() or "unspecified"


class TaskStats:
    """Per-source counts of seen / kept / dropped / error, with drop and error reasons."""

    def __init__(self) -> None:
        self.by_source: dict[str, Counter] = defaultdict(Counter)

    @property
    def seen(self) -> int:
        return sum(c["seen"] for c in self.by_source.values())

    def count(self, row: dict) -> None:
        counter = self.by_source[row["source"]]
        counter["seen"] += 1
        counter[row["status"]] += 1
        if row["status"] != "kept":
            counter[f"{row['status']}:{reason_code(row['reason'])}"] += 1

    def to_dict(self) -> dict:
        return {source: dict(sorted(c.items())) for source, c in sorted(self.by_source.items())}


def merge(task_counts: list[dict]) -> dict:
    """Totals and per-source breakdowns (``dropped`` and ``errors`` by reason code) of many tasks."""
    per_source: dict[str, Counter] = defaultdict(Counter)
    for counts in task_counts:
        for source, counter in counts.items():
            per_source[source].update(counter)
    by_source = {}
    totals: Counter = Counter()
    for source, counter in sorted(per_source.items()):
        entry = {name: counter.get(name, 0) for name in ("seen", "kept", "dropped", "error")}
        entry["dropped_reasons"] = _reasons(counter, "dropped:")
        entry["error_reasons"] = _reasons(counter, "error:")
        by_source[source] = entry
        totals.update({k: entry[k] for k in ("seen", "kept", "dropped", "error")})
    return {"totals": {k: totals.get(k, 0) for k in ("seen", "kept", "dropped", "error")}, "by_source": by_source}


def _reasons(counter: Counter, prefix: str) -> dict[str, int]:
    found = {k[len(prefix):]: v for k, v in counter.items() if k.startswith(prefix)}
    return dict(sorted(found.items(), key=lambda kv: (-kv[1], kv[0])))
