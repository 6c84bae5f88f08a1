"""The stream's catalogue at scale: a simulated run of 10 M kept samples over 4,000 shards (manifests with the
real schema, ``_done`` markers and ``index.json``; no images), then — each in a fresh process pinned to one
core — loading its catalogue file (target ≤ 10 s and ≤ 2 GB peak RSS), building a `Stream` over it and
computing batches (what a training job does before its first sample), and, for comparison, loading the same
rows from the 4,000 manifests (the fallback for runs without a catalogue file). Also timed: writing the
catalogue file at finalize. The files read per run are printed (the catalogue: one, whatever the run's size).

    python bench/catalogue_scale.py [--rows 10000000] [--shards 4000] [--no-fallback]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from manifests.schema import SCHEMA  # noqa: E402
from sharding.catalogue import CATALOGUE, write_catalogue  # noqa: E402

SOURCES = ("argoverse2", "hypersim", "tartanair", "waymo", "synthetic")
KEPT_SHARE = 0.95  # the rest are dropped rows, which the catalogue leaves out
IMPORTED = {"cpu": 0.0, "rss": 0}


def simulate(run_dir: str, rows: int, shards: int, seed: int = 0) -> list[dict]:
    """One task per shard: its manifest (every row of the schema; kept rows located in the shard) and marker."""
    os.makedirs(os.path.join(run_dir, "manifests"))
    os.makedirs(os.path.join(run_dir, "_done"))
    rng = np.random.default_rng(seed)
    per_task = -(-rows // shards)
    markers, records = [], []
    for task in range(shards):
        n = min(per_task, rows - task * per_task)
        source = SOURCES[task % len(SOURCES)]
        shard = f"{source}-{task:05d}-0000.tar"
        stem = f"{source}-{task:05d}"
        kept = rng.random(n) < KEPT_SHARE
        size = rng.integers(150_000, 400_000, n) // 512 * 512
        offset = np.concatenate([[0], np.cumsum(size)[:-1]])
        columns = {name: pa.nulls(n, SCHEMA.field(name).type) for name in SCHEMA.names}
        columns.update(
            key=pa.array([f"{source}/segment-{task:06d}_with_camera_labels/FRONT/{i:06d}" for i in range(n)]),
            source=pa.array([source] * n), scene=pa.array([f"segment-{task:06d}"] * n), task=pa.array(
                np.full(n, task, np.int32)), status=pa.array(np.where(kept, "kept", "dropped")),
            fx_norm=pa.array(rng.uniform(0.3, 3.0, n)), shard=pa.array(np.where(kept, shard, None)),
            offset=pa.array(np.where(kept, offset, 0)).cast(pa.int64()), size=pa.array(size.astype(np.int64)),
            crc32=pa.array(rng.integers(0, 1 << 32, n, dtype=np.int64)),
            scores=pa.array([[]] * n, SCHEMA.field("scores").type))
        table = pa.table([columns[name] for name in SCHEMA.names], schema=SCHEMA)
        pq.write_table(table, os.path.join(run_dir, "manifests", f"{stem}.parquet"), compression="zstd")
        record = {"name": shard, "count": int(kept.sum()), "bytes": int(offset[-1] + size[-1] + 1024),
                  "sha256": f"{task:064x}", "sources": {source: int(kept.sum())}, "focal_bins": {}}
        marker = {"task": task, "manifest": f"{stem}.parquet", "shards": [record]}
        with open(os.path.join(run_dir, "_done", f"{task:05d}.json"), "w") as f:
            json.dump(marker, f)
        markers.append(marker)
        records.append(record)
    with open(os.path.join(run_dir, "index.json"), "w") as f:
        json.dump({"shards": records, "num_shards": shards}, f)
    return markers


def measure(run_dir: str, what: str) -> dict:
    """(In a child pinned to one core.) Time and peak RSS of loading, or of a Stream and its first batches."""
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    import fsspec.implementations.local  # noqa: F401 - imported by every load: not part of its cost

    from sharding.catalogue import load_catalogue
    from sharding.stream import Stream

    usage = resource.getrusage(resource.RUSAGE_SELF)
    IMPORTED.update(cpu=usage.ru_utime + usage.ru_stime, rss=peak_rss_kb())

    started = time.perf_counter()
    if what == "stream":
        stream = Stream([run_dir], decode=False, batch_size=64, by="source")
        built = time.perf_counter() - started
        positions = np.arange(0, 64 * 16)
        first = time.perf_counter()
        stream.rows_at(positions)
        later = np.arange(len(stream.catalogue) // 2, len(stream.catalogue) // 2 + 64 * 16)
        stream.rows_at(later)
        result = {"seconds": built, "batches_seconds": time.perf_counter() - first, "rows": len(stream.catalogue)}
    else:
        catalogue = load_catalogue([run_dir])
        result = {"seconds": time.perf_counter() - started, "rows": len(catalogue), "files": catalogue.requests}
    usage = resource.getrusage(resource.RUSAGE_SELF)
    result["peak_rss_gb"] = peak_rss_kb() / 2**20
    result["cpu_seconds"] = usage.ru_utime + usage.ru_stime - IMPORTED["cpu"]
    result["imports_gb"] = IMPORTED["rss"] / 2**20
    return result


def peak_rss_kb() -> int:
    """This process's peak resident memory since it started (VmHWM: unlike ru_maxrss, not inherited from the
    process that forked it)."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def child(run_dir: str, what: str) -> dict:
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--measure", what, "--run", run_dir],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def verdict(value: float, target: float) -> str:
    return f"(target ≤ {target:g}) {'PASS' if value <= target else 'FAIL'}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=10_000_000)
    parser.add_argument("--shards", type=int, default=4000)
    parser.add_argument("--no-fallback", action="store_true", help="Skip loading from the manifests.")
    parser.add_argument("--measure", choices=("catalogue", "stream", "manifests"), help=argparse.SUPPRESS)
    parser.add_argument("--run", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure:
        print(json.dumps(measure(args.run, args.measure)))
        return
    work = tempfile.mkdtemp(prefix="curate-catalogue-bench-")
    try:
        run_dir = os.path.join(work, "RUN")
        started = time.perf_counter()
        markers = simulate(run_dir, args.rows, args.shards)
        print(f"simulated {args.rows:,} rows ({KEPT_SHARE:.0%} kept) in {args.shards:,} manifests and shards "
              f"({time.perf_counter() - started:.0f} s)")
        started = time.perf_counter()
        write_catalogue(run_dir, markers)
        size = os.path.getsize(os.path.join(run_dir, CATALOGUE))
        print(f"finalize writes {CATALOGUE}: {time.perf_counter() - started:.1f} s, {size / 2**20:.0f} MiB")
        loaded = child(run_dir, "catalogue")
        print(f"load the catalogue, one core: {loaded['seconds']:.2f} s {verdict(loaded['seconds'], 10)}, of which "
              f"{loaded['cpu_seconds']:.2f} s on the CPU {verdict(loaded['cpu_seconds'], 10)} (they differ by the time "
              f"spent waiting for the core on a busy machine); peak RSS {loaded['peak_rss_gb']:.2f} GB "
              f"{verdict(loaded['peak_rss_gb'], 2)} (of which {loaded['imports_gb']:.2f} GB the imports); "
              f"{loaded['rows']:,} kept rows; {loaded['files']} file read")
        stream = child(run_dir, "stream")
        print(f"Stream over it (by source), one core: built in {stream['seconds']:.2f} s "
              f"({stream['cpu_seconds']:.2f} s of CPU, loading included), peak RSS "
              f"{stream['peak_rss_gb']:.2f} GB; 32 batches of 64 (start and middle of the epoch) in "
              f"{stream['batches_seconds'] * 1000:.0f} ms")
        if not args.no_fallback:
            os.rename(os.path.join(run_dir, CATALOGUE), os.path.join(run_dir, CATALOGUE + ".aside"))
            fallback = child(run_dir, "manifests")
            print(f"for comparison, from the {args.shards:,} manifests (runs without a catalogue file): "
                  f"{fallback['seconds']:.2f} s ({fallback['cpu_seconds']:.2f} s of CPU), peak RSS "
                  f"{fallback['peak_rss_gb']:.2f} GB, {fallback['files']:,} files read")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
