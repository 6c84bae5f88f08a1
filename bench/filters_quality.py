"""Quality and cost of the filters, on the labelled check set built from the synthetic source.

Prints each family's precision and recall, the share of each category handled correctly (degraded cases
dropped by their family, good cases kept by the whole chain), and the cost of all filters together per
640×480 sample as a ratio to the codec baseline (JPEG + EXR encode + tar write) measured in the same run.
Target: ≥ 0.95 recall on the degraded cases, no false drop of good views, cost ≤ 0.5 of the baseline.

    python bench/filters_quality.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import filters  # noqa: E402
from bench.curate_throughput import task_floor  # noqa: E402
from curate.config import resolve  # noqa: E402
from tests.filters import checkset  # noqa: E402


def filter_seconds(samples, values) -> float:
    started = time.perf_counter()
    for s in samples:
        filters.evaluate(s, values)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    values = resolve("synthetic", "x").values
    cases = checkset.build()
    per_family, per_category = checkset.quality(cases, values)
    print(f"check set: {len(cases)} cases at {checkset.SIZE[0]}x{checkset.SIZE[1]}")
    print(f"{'family':12} {'precision':>9} {'recall':>7} {'positives':>9} {'false drops':>11}")
    for name, q in per_family.items():
        print(f"{name:12} {q['precision']:9.3f} {q['recall']:7.3f} {q['positives']:9d} {q['false_drops']:11d}")
    print(f"\n{'category':20} {'correct':>8} {'n':>4}")
    for name, q in per_category.items():
        print(f"{name:20} {q['correct']:8.3f} {q['n']:4d}")
    samples = [s for category, _, s in cases if category.startswith(("sharp", "motion", "over", "dark"))][:48]
    base, cost = [], []
    with tempfile.TemporaryDirectory() as directory:
        for _ in range(args.rounds):
            base.append(task_floor(samples, directory)[0])  # wall seconds
            cost.append(filter_seconds(samples, values))
    b, c = min(base) / len(samples), min(cost) / len(samples)
    print(f"\nper 640x480 sample: codec baseline {b * 1e3:.2f} ms, all filters {c * 1e3:.2f} ms, "
          f"ratio {c / b:.2f} (target ≤ 0.50)")


if __name__ == "__main__":
    main()
