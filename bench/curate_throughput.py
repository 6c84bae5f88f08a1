"""Throughput of `curate run` on the synthetic source at 640×480 with one worker, against a same-run baseline.

Baseline: the unavoidable work alone, i.e. JPEG encode + EXR encode + tar write of the same samples.
Pipeline: the real `run_task` (validate, filters, manifest row with depth statistics, encode, shard write,
thumbnail, parquet manifest, `_done` marker) fed the same pre-rendered samples, so scene generation is not
counted; it is timed separately. It runs once without filters (the spine's own cost) and once with the default
chain. Rounds alternate; the best round of each is reported.

    python bench/curate_throughput.py [--samples 48] [--rounds 7]
"""

from __future__ import annotations

import argparse
import io
import sys
import tarfile
import tempfile
import time
import types

from adapters import synthetic
from curate.codecs import encode_depth_exr, encode_rgb
from curate.config import resolve
from curate.run import plan, prepare_run_dir, run_task


def generate(n: int) -> tuple[list, float]:
    options = {**synthetic.OPTIONS, "resolutions": ["640x480"], "frames_per_scene": 8,
               "scenes": (n + 7) // 8}
    started = time.perf_counter()
    samples = [s for u in synthetic.list_units("", options) for s in synthetic.read_unit("", u, options)][:n]
    return samples, time.perf_counter() - started


def baseline(samples, directory: str) -> float:
    started = time.perf_counter()
    with tarfile.open(f"{directory}/baseline.tar", "w") as tar:
        for s in samples:
            for name, data in ((f"{s.key}.rgb.jpg", encode_rgb(s.rgb, "jpg", 95)),
                               (f"{s.key}.depth.exr", encode_depth_exr(s.depth, "half"))):
                info = tarfile.TarInfo(name)
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
    return time.perf_counter() - started


def pipeline(samples, directory: str, round_index: int, sets: tuple[str, ...] = ()) -> float:
    adapter = types.ModuleType("bench_cached_source")
    adapter.NAME, adapter.OPTIONS = "cached", {}
    adapter.list_units = lambda root, options: ["cached"]
    adapter.read_unit = lambda root, unit, options: iter(samples)
    sys.modules["bench_cached_source"] = adapter
    cfg = resolve("bench_cached_source", f"{directory}/run{round_index}-{len(sets)}", workers=1, sets=sets)
    tasks = plan(cfg)
    prepare_run_dir(cfg, tasks)
    started = time.perf_counter()
    for task in tasks:
        run_task(cfg.to_dict(), task)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=48)
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    samples, gen_seconds = generate(args.samples)
    n = len(samples)
    base_times, bare_times, full_times = [], [], []
    with tempfile.TemporaryDirectory() as directory:
        for r in range(args.rounds):
            base_times.append(baseline(samples, directory))
            bare_times.append(pipeline(samples, directory, r, ("filters.enabled=",)))
            full_times.append(pipeline(samples, directory, r))
    base_rate, bare_rate, full_rate = (n / min(t) for t in (base_times, bare_times, full_times))
    print(f"samples: {n} at 640x480, best of {args.rounds} rounds, one worker")
    print(f"synthetic generation (not counted): {n / gen_seconds:8.1f} samples/s")
    print(f"baseline (jpeg + exr + tar):        {base_rate:8.1f} samples/s")
    print(f"run_task without filters:           {bare_rate:8.1f} samples/s   ratio {bare_rate / base_rate:.2f}"
          "  (target ≥ 0.70)")
    # The filters' own budget is half the baseline's time, so with them the bound is 1 / (1 / 0.70 + 0.5).
    print(f"run_task with the default filters:  {full_rate:8.1f} samples/s   ratio {full_rate / base_rate:.2f}"
          "  (target ≥ 0.52: the 0.70 above plus the filters' budget of half the baseline time)")


if __name__ == "__main__":
    main()
