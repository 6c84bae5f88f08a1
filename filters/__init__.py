"""Filters: pure functions that score a sample and decide whether to drop it.

A filter family is a module with ``score(sample) -> dict[str, float]`` and
``decide(scores, thresholds) -> reason | None``. ``CHAIN`` lists the families that run inside ``run_task``, in
order; ``THRESHOLDS`` holds every threshold key (``filters.<family>.<name>``) with its default, so that sources'
configs and ``--set`` can override them and unknown keys fail. Scores are stored in the manifest, so a run can be
re-decided later without reading any image.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

CHAIN: tuple[ModuleType, ...] = ()
THRESHOLDS: dict[str, Any] = {}


def evaluate(sample, thresholds: dict[str, Any]) -> tuple[dict[str, float], str | None]:
    """Run every filter of the chain: all scores (prefixed with the family) and the first drop reason."""
    scores: dict[str, float] = {}
    reason: str | None = None
    for family in CHAIN:
        family_name = family.__name__.rpartition(".")[2]
        mine = family.score(sample)
        scores.update({f"{family_name}.{k}": float(v) for k, v in mine.items()})
        if reason is None:
            prefix = f"filters.{family_name}."
            reason = family.decide(mine, {k[len(prefix):]: v for k, v in thresholds.items() if k.startswith(prefix)})
    return scores, reason
