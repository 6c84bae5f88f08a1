"""Counters of a task (written to its ``_done`` marker). Reasons are counted by their code: the text before ':'."""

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
