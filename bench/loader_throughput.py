"""Loader throughput, locally and from object storage: `sharding.stream.Stream` / `TorchStream` beside plain
webdataset on the same shards, every loader decoding with the same `curate.codecs` functions and cropping
640×480 → 512×384 the same way; figures are medians of interleaved rounds measured in this run.

The corpus: ``--unique`` synthetic 640×480 samples, exported and replicated ``--copies`` times under new keys,
curated again from the folder format into ``--shards`` shards (so building it costs a few renders, not hundreds).
"S3" is moto on loopback (`bench/s3_proxy.py`), which adds ``--delay`` (20 ms) before every response and
counts requests and bytes; the Stream reads it through its shard cache (in one process a fresh directory per
round), plain webdataset streams each shard with one ``curl`` GET (the usual ``pipe:`` way). Loaders with 2
DataLoader workers keep them (``persistent_workers``, as `train.data` does): each is made once, its first epoch
(fork, S3 clients) timed and printed apart, and every round times one more epoch; the TorchStream goes on to the
next epoch each time, its cache emptied before each, so every epoch fetches every shard, as at 10 M samples where
the cache holds a small part (but the shards its workers fetched for that epoch's start while the last one ended,
and still hold). The Streams' ``max_open`` is two shuffle blocks, as at scale a small part of the corpus.

Printed, each with its target and PASS/FAIL: local Stream ÷ decode floor (≥ 0.9), like for like: the Stream with the
crop ÷ the floor with the crop, and the Stream without the crop ÷ the floor (which split the loader's own cost from the
crop's; on some machines the crop alone is a quarter of the floor; the Stream with the crop ÷ the floor without it is
printed too, with no verdict); the crc32 check's cost (checked ÷ unchecked ≥ 0.95). Those three ratios are measured with
the two loaders taking turns of 32 samples through an epoch each (`paired_ratio`), so that both meet the machine as it
is in the same tenth of a second; their whole-epoch ratios are printed beside them. Stream from S3 ÷ its own local rate
(≥ 0.9), in one process and with 2 DataLoader workers: each round runs each of the two S3 Streams ``--s3-pairs`` (5)
times beside its local one, and the ratio is the median of those pairs' ratios (35 at 7 rounds; on a 2-core VM one
pair's ratio moves by ±15–20 %, so that a median of 7 put a true 0.93 below 0.9 about a time in four; webdataset's S3
pair runs once a round); bytes read ÷ bytes needed per epoch (≤ 1.05); TorchStream ÷ plain webdataset, 2 workers each,
locally (≥ 1.0); catalogue requests per run (constant: ≤ 4); over ``--handle-shards`` (64) shards: open shard handles ≤
``max_open`` and the cache never above ``cache_bytes``. Also printed: the TorchStream with a fresh shared-memory block
per batch (``reuse_memory=False``, as torch's ``default_collate``) beside the one that reuses them, requests per sample,
the store's CPU per epoch (on the loaders' cores), webdataset's figures, the first epoch's S3 ÷ local rates, how long 2
workers take to their first batch (first and later epochs) locally and on S3 and the S3 ÷ local rate after it (an epoch
here is about a second long, so the start weighs as it never does at 10 M samples), the reading process's CPU per MB of
whole-shard downloads (the Stream's presigned GETs; s3fs with and without botocore's CRC32 of the body), peak RSS per
DataLoader worker, and the order's locality (neighbouring samples from one scene, scenes per batch) for several
``block_bytes`` (in shards' worth) against the full shuffle.

glibc malloc's thresholds are fixed for the whole run (`steady_heap`), so that no loader's cost depends on
what ran before it in the process.

Mosaic Streaming and LitData are not run: ``pip install mosaicml-streaming`` would downgrade the shared
environment's numpy (2.4 → 2.1), and LitData pulls torchvision, which this project does not install.

    python bench/loader_throughput.py --store s3       # everything (local figures are its baselines)
    python bench/loader_throughput.py --store local    # local figures only
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import resource
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import OpenEXR  # noqa: E402
import webdataset as wds  # noqa: E402

from bench.s3_proxy import loopback_s3  # noqa: E402
from curate.codecs import decode_depth_exr, decode_rgb  # noqa: E402
from curate.config import resolve  # noqa: E402
from curate.export import export  # noqa: E402
from curate.run import run  # noqa: E402
from sharding.augment import Augment, crop_resize  # noqa: E402
from sharding.format import sample_crc32  # noqa: E402
from sharding.index import read_index  # noqa: E402
from sharding.shard_io import ShardCache, presigned_get, shard_options  # noqa: E402
from sharding.stream import Stream  # noqa: E402

AUGMENT = Augment(512, 384, fov_scale=(0.8, 1.0), aspect_jitter=(1.0, 1.0), colour=0, blur_prob=0, jpeg_prob=0)
BATCH = 8
TARGET_PAIRS = ("stream", "torch2")  # the local loaders whose S3 ÷ local ratio carries a target
BUCKET = "bench"


STORE_PIDS: set[int] = set()  # the loopback store's process: its CPU is not the loaders'


def cpu_seconds() -> float:
    """CPU time of this process (all threads), of its finished children, and of its live descendants with their
    finished children (persistent DataLoader workers, their curl), the store's process excepted."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime + _live_descendants_seconds()


def _stat_fields(pid: int | str) -> list[str]:
    """The fields of ``/proc/PID/stat`` after the command name (so field 1 is the parent, 11–14 utime, stime,
    cutime, cstime in clock ticks)."""
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()


def process_seconds(pid: int) -> float:
    """CPU time (user + system) of one live process."""
    fields = _stat_fields(pid)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _live_descendants_seconds() -> float:
    parent_of, ticks = {}, {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = _stat_fields(entry)
            except OSError:  # gone meanwhile
                continue
            parent_of[int(entry)] = int(fields[1])
            ticks[int(entry)] = sum(int(x) for x in fields[11:15])  # utime stime cutime cstime

    def descends(pid: int) -> bool:
        while pid in parent_of and pid not in STORE_PIDS:
            pid = parent_of[pid]
            if pid == os.getpid():
                return True
        return False

    return sum(t for pid, t in ticks.items() if descends(pid)) / os.sysconf("SC_CLK_TCK")


def single_threaded() -> None:
    cv2.setNumThreads(1)
    OpenEXR.set_global_thread_count(1)


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's malloc.h


def steady_heap() -> str:
    """Fix glibc malloc's thresholds for this process and the workers it forks (blocks up to 32 MiB from the heap,
    whose top goes back to the kernel only when more than 512 MiB of it is free), so that no loader's cost per
    sample depends on what ran before it in this process. By default glibc moves its mmap threshold as blocks
    are freed and gives the top of the heap back to the kernel once more than twice that is free; whether a
    sample's 1–2 MB arrays then come back as fresh pages (a fault and a zeroed page per 4 KiB) depends on the
    heap's history. Measured on a 2-core VM: the
    decode + crop floor ran at 124–143 samples/s in ``--store local`` runs and at 255–294 in ``--store s3`` runs;
    run alone after the plain floor, at 131–139 with 910 page faults per sample, and at 226–266 with 0–2 once
    the thresholds are fixed. Returns what was done, for the report."""
    import ctypes

    try:
        libc = ctypes.CDLL(None)
        done = libc.mallopt(M_MMAP_THRESHOLD, 32 << 20) and libc.mallopt(M_TRIM_THRESHOLD, 512 << 20)
    except (OSError, AttributeError):  # not glibc
        done = 0
    return ("glibc malloc: mmap threshold 32 MiB, trim threshold 512 MiB (see steady_heap)" if done
            else "malloc left as it is (no glibc mallopt)")


# --------------------------------------------------------------------------------------------------- corpus


def build_corpus(directory: str, unique: int, copies: int, shards: int, resolution: str) -> str:
    """A run of ``unique × copies`` samples in ``shards`` shards (see the module docstring); returns its path."""
    base, folder, root = (os.path.join(directory, name) for name in ("base", "folder", "root"))
    run(resolve("synthetic", base, limit=unique, workers=2,
                sets=[f"synthetic.resolutions={resolution}", "filters.enabled=", "run.thumbnails=false"]))
    export(base, folder)
    samples = sorted(os.path.relpath(d, folder) for d, _, files in os.walk(folder) if "meta.json" in files)
    for copy in range(copies):
        for rel in samples:
            scene, rest = rel.split(os.sep, 1)
            target = os.path.join(root, f"c{copy:02d}_{scene}", rest)
            os.makedirs(target)
            for name in os.listdir(os.path.join(folder, rel)):
                os.link(os.path.join(folder, rel, name), os.path.join(target, name))
    per_unit = math.ceil(len(samples) * copies / shards)
    out = os.path.join(directory, "RUN")
    run(resolve("folder", out, root=root, workers=2, sets=[
        f"folder.samples_per_unit={per_unit}", "run.units_per_task=1", "filters.enabled=", "run.thumbnails=false",
        "folder.label_type=synthetic", "folder.metric=true"]))
    return out


def corpus(directory: str, unique: int, copies: int, shards: int, resolution: str) -> str:
    """The corpus in ``directory``, built unless an earlier run with the same sizes left it there."""
    out, stamp = os.path.join(directory, "RUN"), os.path.join(directory, "sizes.json")
    sizes = [unique, copies, shards, resolution]
    if os.path.exists(stamp) and json.load(open(stamp)) == sizes:
        return out
    shutil.rmtree(directory, ignore_errors=True)
    build_corpus(directory, unique, copies, shards, resolution)
    json.dump(sizes, open(stamp, "w"))
    return out


def upload(store, run_dir: str, bucket: str) -> tuple[str, list[str]]:
    """Put a run's catalogue, index and shards into a bucket; returns its URL and each shard's presigned URL
    through the proxy. The filesystems are dropped before any DataLoader forks (see `load_catalogue`)."""
    import gc

    import fsspec

    fs = fsspec.filesystem("s3", skip_instance_cache=True, **store.storage_options(direct=True))
    fs.mkdir(bucket)
    for name in ("catalogue.parquet", "index.json"):
        fs.put_file(os.path.join(run_dir, name), f"{bucket}/RUN/{name}")
    fs.put(os.path.join(run_dir, "shards") + "/", f"{bucket}/RUN/shards/", recursive=True)
    proxied = fsspec.filesystem("s3", skip_instance_cache=True, **store.storage_options())
    urls = [proxied.url(f"{bucket}/RUN/shards/{n}", expires=86400) for n in shard_names(run_dir)]
    del fs, proxied
    gc.collect()
    return f"s3://{bucket}/RUN", urls


# -------------------------------------------------------------------------------------------------- loaders


def shard_names(run_dir: str) -> list[str]:
    return [s["name"] for s in read_index(run_dir)["shards"]]


def decode_and_crop(item: dict, position: int) -> dict:
    rgb, depth = decode_rgb(item["rgb.jpg"]), decode_depth_exr(item["depth.exr"])
    k = np.array(json.loads(item["meta.json"])["intrinsics"])
    rgb, depth, k = crop_resize(rgb, depth, k, 512, 384, np.random.default_rng([0, 0, position, 1]), (0.8, 1.0),
                                (1.0, 1.0))
    return {"rgb": rgb, "depth": depth, "intrinsics": k}


def floor_samples(run_dir: str, crop: bool = False) -> Iterator[tuple | dict]:
    """The decode floor, one sample at a time: every sample's JPEG and EXR decoded from bytes already in memory
    (read here, before the first sample), with the loaders' crop if ``crop`` (the least work that gives their
    output). Each sample's arrays are handed out together, as a loader's are, so the consumer holds one sample
    while the next decodes. A floor that dropped each image before decoding its depth, and each sample before the
    next, reuses one sample's memory while it is still in cache, which no loader can: on a 2-core VM it ran 2.6 %
    faster (median of 9 rounds of `paired_ratio`, 0.5–7.5 %)."""
    urls = [f"{run_dir}/shards/{n}" for n in shard_names(run_dir)]
    items = list(wds.WebDataset(urls, shardshuffle=False, empty_check=False))

    def decoded() -> Iterator[tuple | dict]:
        for position, item in enumerate(items):
            if crop:
                yield decode_and_crop(item, position)
            else:
                yield decode_rgb(item["rgb.jpg"]), decode_depth_exr(item["depth.exr"])

    return decoded()


def timed(samples: Iterator) -> tuple[int, float]:
    started = time.perf_counter()
    n = sum(1 for _ in samples)
    return n, time.perf_counter() - started


def webdataset_one(urls: list[str]) -> tuple[int, float]:
    def decoded() -> Iterator[dict]:  # opening and reading the shards is timed too: webdataset does it lazily
        for position, item in enumerate(wds.WebDataset(urls, shardshuffle=False, empty_check=False)):
            yield decode_and_crop(item, position)

    return timed(decoded())


def _wds_sample(item: dict) -> dict:
    return decode_and_crop(item, int.from_bytes(item["__key__"].encode()[-4:], "little"))


def webdataset_workers(urls: list[str], workers: int = 2) -> Callable[[], tuple[int, float]]:
    """One epoch of a DataLoader whose workers persist (the loader is made, and its cold first epoch run, here)."""
    import torch

    dataset = wds.WebDataset(urls, shardshuffle=False, empty_check=False, workersplitter=wds.split_by_worker,
                             nodesplitter=None).map(_wds_sample)
    loader = torch.utils.data.DataLoader(dataset, batch_size=BATCH, num_workers=workers, prefetch_factor=4,
                                         persistent_workers=True)
    return _persistent(loader, "rgb", f"webdataset {'S3' if urls[0].startswith('pipe:') else 'local'}")


FIRST_BATCH: dict[str, list[float]] = {}  # loader → seconds from the DataLoader's start to its first batch, per epoch
STEADY: dict[str, list[float]] = {}  # loader → samples/s after its first batch, per epoch
COLD: dict[str, float] = {}  # loader → samples/s of its first epoch (workers forked, filesystems made)


def _persistent(loader, field: str, name: str, before_epoch: Callable[[], None] = lambda: None):
    """Run the loader's cold first epoch now (noted in COLD and FIRST_BATCH), and return a function that times
    one more epoch of its persistent workers."""
    before_epoch()
    n, seconds = _timed_epoch(loader, field, f"{name} cold")
    COLD[name] = n / seconds

    def epoch() -> tuple[int, float]:
        before_epoch()
        return _timed_epoch(loader, field, name)

    return epoch


def _timed_epoch(loader, field: str, name: str) -> tuple[int, float]:
    """(samples, seconds) of one epoch, noting when its first batch came (the workers' start-up and first fetches)
    and the rate after it."""
    started, n, first, after = time.perf_counter(), 0, 0.0, 0
    for batch in loader:
        if not n:
            first = time.perf_counter()
            FIRST_BATCH.setdefault(name, []).append(first - started)
        else:
            after += len(batch[field])
        n += len(batch[field])
    ended = time.perf_counter()
    STEADY.setdefault(name, []).append(after / max(ended - first, 1e-9))
    return n, ended - started


STALLS: list[dict] = []  # per Stream epoch: how often and how long the decode loop waited for a fetch


def crc32_seconds(run_dir: str) -> float:
    """CPU seconds of the stream's check (`sample_crc32`) over every sample's bytes, in memory (the least of 5
    passes)."""
    catalogue = Stream([run_dir], decode=False).catalogue
    blobs = []
    for shard in range(catalogue.num_shards):
        with open(os.path.join(run_dir, "shards", catalogue.shard_names[shard]), "rb") as f:
            data = f.read()
        rows = range(catalogue.shard_rows[shard], catalogue.shard_rows[shard + 1])
        blobs += [data[catalogue.offset[r]: catalogue.offset[r] + catalogue.size[r]] for r in rows]
    passes = []
    for _ in range(5):
        started = time.process_time()
        for blob in blobs:
            sample_crc32(blob)
        passes.append(time.process_time() - started)
    return min(passes)


def stream_samples(runs: list[str], augment: Augment | None = AUGMENT, **options) -> Iterator[dict]:
    """One epoch of a Stream, its catalogue read here (once per job: not timed); a remote run's waits for fetches
    are noted in STALLS at its end."""
    stream = Stream(runs, augment=augment, seed=0, **options)

    def epoch() -> Iterator[dict]:
        yield from stream
        stats = stream.io_stats()
        if "fetches" in stats:  # a remote run
            STALLS.append({"waits": stats.get("waits", 0), "wait_ms": stats.get("wait_ms", 0)})
        stream.close()

    return epoch()


def stream_one(runs: list[str], augment: Augment | None = AUGMENT, **options) -> tuple[int, float]:
    return timed(stream_samples(runs, augment, **options))


PAIR_CHUNK = 32  # samples a paired loader streams before the other's turn


def paired_ratio(first: Iterator, second: Iterator, chunk: int = PAIR_CHUNK,
                 clock: Callable[[], float] = time.perf_counter) -> float:
    """Rate of ``second`` ÷ rate of ``first`` over an epoch of each, taken in turns of ``chunk`` samples (which
    of the two goes first alternates), so both run on the machine as it is in the same tenth of a second. On this
    2-core VM consecutive one-second epochs of one loader differ by up to a third, more than the gaps measured;
    loaders that only read local files and decode keep no work going between their turns."""
    iterators, seconds, counts = (first, second), [0.0, 0.0], [0, 0]
    turn, progressed = 0, True
    while progressed:
        progressed = False
        for i in (turn % 2, 1 - turn % 2):
            started = clock()
            n = sum(1 for _ in itertools.islice(iterators[i], chunk))
            seconds[i] += clock() - started
            counts[i] += n
            progressed |= n > 0
        turn += 1
    return (counts[1] / seconds[1]) / (counts[0] / seconds[0])


class _Measured:
    """A TorchStream whose workers write their peak and private memory when their part of the epoch ends."""

    def __new__(cls, stream: Stream, folder: str):
        from sharding.torch_stream import TorchStream

        class Measured(TorchStream):
            def __iter__(self):
                yield from super().__iter__()
                from torch.utils.data import get_worker_info

                info = get_worker_info()
                with open(os.path.join(folder, f"worker-{info.id if info else 0}.json"), "w") as f:
                    json.dump({"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                               "private_mb": private_mb()}, f)

        return Measured(stream)


def private_mb() -> float:
    try:
        with open("/proc/self/smaps_rollup") as f:
            fields = dict(line.split(":", 1) for line in f if ":" in line)
        return sum(int(fields[k].split()[0]) for k in ("Private_Clean", "Private_Dirty")) / 1024
    except OSError:
        return float("nan")


def torch_stream_workers(runs: list[str], memory: str | None = None, workers: int = 2, reuse_memory: bool = True,
                         **options):
    """As `webdataset_workers`, through `TorchStream.loader` (persistent workers, as `train.data` makes them),
    each epoch the next one (epoch 0, 1, …). A remote run's cache is emptied before every epoch: at 10 M samples
    the cache holds a small part of the corpus, so every epoch fetches every shard again (but the shards its
    workers fetched for the next epoch while this one ended, which they hold)."""
    stream = Stream(runs, augment=AUGMENT, seed=0, batch_size=BATCH, **options)
    dataset = _Measured(stream, memory or tempfile.mkdtemp())
    where = "S3" if any(r.startswith("s3://") for r in runs) else "local"
    cache = options.get("cache_dir")
    epochs = iter(range(1 << 30))

    def next_epoch() -> None:  # as a training job goes from one epoch to the next
        dataset.set_epoch(next(epochs))
        if cache:
            empty_cache(cache)

    name = f"TorchStream {where}" + ("" if reuse_memory else " fresh")
    return _persistent(dataset.loader(workers, reuse_memory=reuse_memory), "key", name, next_epoch)


def empty_cache(directory: str) -> None:
    for name in os.listdir(directory):
        if name.endswith(".tar"):
            os.unlink(os.path.join(directory, name))


# ------------------------------------------------------------------------------------------------ reporting


def verdict(value: float, target: float, at_least: bool = True) -> str:
    ok = value >= target if at_least else value <= target
    return f"(target {'≥' if at_least else '≤'} {target:g}) {'PASS' if ok else 'FAIL'}"


def locality(run_dir: str) -> list[tuple[str, float, float, float]]:
    """Per block size: P(neighbouring positions share a scene), scenes per batch of 8, shards per 32 positions."""
    rows = []
    mean_shard = int(np.mean(Stream([run_dir], decode=False).catalogue.shard_bytes))
    for shards in (1, 2, 4, 8, 0):
        stream = Stream([run_dir], decode=False, seed=0, block_bytes=shards * mean_shard)
        order = stream.rows_at(np.arange(len(stream.catalogue)))
        scenes = np.array([k.split("/")[1] for k in stream.catalogue.key.to_pylist()])[order]
        shard_of = stream.catalogue.shard[order]
        same = float(np.mean(scenes[1:] == scenes[:-1]))
        per_batch = float(np.mean([len(set(scenes[i:i + BATCH])) for i in range(0, len(scenes) - BATCH + 1, BATCH)]))
        windows = [len(set(shard_of[i:i + 32].tolist())) for i in range(0, len(shard_of) - 31, 32)]
        live = float(np.mean(windows)) if windows else float("nan")
        rows.append(("full shuffle" if shards == 0 else f"{shards} shard(s)", same, per_batch, live))
    return rows


# ----------------------------------------------------------------------------------------------------- main


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", choices=("local", "s3"), default="s3")
    parser.add_argument("--unique", type=int, default=24, help="Distinct rendered samples.")
    parser.add_argument("--copies", type=int, default=12, help="Copies of each under new keys.")
    parser.add_argument("--shards", type=int, default=16)
    parser.add_argument("--handle-shards", type=int, default=64, help="Shards of the handle and cache check.")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--s3-pairs", type=int, default=5, help="Each round, how many times the Stream's S3 "
                        "loaders run beside their local ones (their S3 ÷ local ratio, a target, is the median over "
                        "all these pairs; webdataset's pair runs once a round).")
    parser.add_argument("--block-shards", type=int, default=4, help="The Stream's shuffle block, in shards' worth of "
                        "bytes of this corpus.")
    parser.add_argument("--delay", type=float, default=0.020, help="Seconds the proxy adds before each response.")
    parser.add_argument("--corpus", default=None, help="Keep the two corpora in this folder and reuse them on the "
                        "next run (default: a temporary folder, removed).")
    args = parser.parse_args()
    single_threaded()
    heap = steady_heap()
    work = tempfile.mkdtemp(prefix="curate-loader-bench-")
    corpora = args.corpus or work
    try:
        started = time.perf_counter()
        run_dir = corpus(os.path.join(corpora, "main"), args.unique, args.copies, args.shards, "640x480")
        small = corpus(os.path.join(corpora, "small"), 16, math.ceil(2 * args.handle_shards / 16),
                       args.handle_shards, "160x120")
        print(f"corpus: {read_index(run_dir)['num_samples']} samples 640x480 in {read_index(run_dir)['num_shards']} "
              f"shards; handle check: {read_index(small)['num_shards']} shards (built in "
              f"{time.perf_counter() - started:.0f} s)")
        print(heap)
        if args.store == "local":
            report(run_dir, small, args, work, None)
        else:
            with loopback_s3(args.delay) as store:
                STORE_PIDS.add(store.pid)
                report(run_dir, small, args, work, store)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def loaders(run_dir: str, work: str, store, memory: str, order: dict) -> dict:
    """Name → a function that streams the corpus once and returns (samples, seconds); ``order``: the Streams'
    ``block_bytes`` and ``max_open``."""
    local_urls = [f"{run_dir}/shards/{n}" for n in shard_names(run_dir)]
    measures = {
        "floor": lambda: timed(floor_samples(run_dir)),
        "crop floor": lambda: timed(floor_samples(run_dir, crop=True)),
        "wds": lambda: webdataset_one(local_urls),
        "stream": lambda: stream_one([run_dir], **order),
        "stream decode": lambda: stream_one([run_dir], augment=None, **order),
        "unchecked": lambda: stream_one([run_dir], verify=False, **order),
        "wds2": webdataset_workers(local_urls),
        "torch2": torch_stream_workers([run_dir], **order),
        "torch2 fresh": torch_stream_workers([run_dir], reuse_memory=False, **order),
    }
    if store is not None:
        remote, presigned = upload(store, run_dir, BUCKET)
        urls = [f"pipe:curl -s -f '{url}'" for url in presigned]
        options = store.storage_options()
        measures.update({
            "s3 stream": lambda: stream_one([remote], cache_dir=tempfile.mkdtemp(dir=work), storage_options=options,
                                            **order),
            "s3 wds": lambda: webdataset_one(urls),
            "s3 torch2": torch_stream_workers([remote], memory, cache_dir=tempfile.mkdtemp(dir=work),
                                              storage_options=options, **order),
            "s3 wds2": webdataset_workers(urls)})
    return measures


def round_order(names: list[str], number: int, pairs: dict[str, int] | None = None) -> list[str]:
    """The loaders of round ``number`` in the order they run: each S3 loader (``s3 NAME``) beside its local one
    ``NAME``, since the machine's speed drifts within seconds, ``pairs[NAME]`` times in a row (once if not named);
    which of the two goes first alternates from pair to pair and from round to round."""
    order = []
    for name in names:
        if name.startswith("s3 "):
            continue
        partner = f"s3 {name}"
        if partner not in names:
            order.append(name)
            continue
        for turn in range((pairs or {}).get(name, 1)):
            order += [name, partner] if (number + turn) % 2 == 0 else [partner, name]
    return order


def report(run_dir: str, small: str, args, work: str, store) -> None:
    """Every loader once per round, interleaved (`round_order`), but the Stream's S3 loaders (`TARGET_PAIRS`)
    ``--s3-pairs`` times beside their local ones; a loader's rate in a round is the median of its measures there.
    Each ratio is the median over rounds of that round's ratio, but S3 ÷ local, the median over all its pairs."""
    memory = os.path.join(work, "memory")
    os.makedirs(memory)
    block_bytes = int(args.block_shards * Stream([run_dir], decode=False).catalogue.shard_bytes.mean())
    order = {"block_bytes": block_bytes, "max_open": 2 * args.block_shards}
    print(f"Stream order: shuffle blocks of {args.block_shards} shards' worth (stream.block_bytes={block_bytes}; "
          f"the default 4 GiB is 8 shards of 512 MB), stream.max_open={order['max_open']} (two blocks: as at "
          "scale, the window holds a small part of the corpus, where the default 32 would hold all of this one "
          "and workers that prefetch into the next epoch would never fetch a shard again)")
    measures = loaders(run_dir, work, store, memory, order)
    in_turn_pairs = {  # (the baseline's samples, the measured loader's), made anew each round
        "no crop": (lambda: floor_samples(run_dir), lambda: stream_samples([run_dir], augment=None, **order)),
        "crop": (lambda: floor_samples(run_dir, crop=True), lambda: stream_samples([run_dir], **order)),
        "check": (lambda: stream_samples([run_dir], verify=False, **order), lambda: stream_samples([run_dir], **order)),
    }
    in_turns = {name: [] for name in in_turn_pairs}
    rates = {name: [] for name in measures}  # per round: the median of its measures
    cpu_rates = {name: [] for name in measures}
    beside = {name: [] for name in measures if name.startswith("s3 ")}  # s3 X ÷ X, a ratio per pair
    traffic = {name: [] for name in measures}
    for number in range(args.rounds):
        this_round = {name: ([], []) for name in measures}
        for name in round_order(list(measures), number, dict.fromkeys(TARGET_PAIRS, args.s3_pairs)):
            measure = measures[name]
            if store is not None:
                store.reset()
            cpu, store_cpu = cpu_seconds(), process_seconds(store.pid) if store is not None else 0.0
            n, seconds = measure()
            this_round[name][0].append(n / seconds)
            this_round[name][1].append(n / (cpu_seconds() - cpu))
            if store is not None and name.startswith("s3"):
                traffic[name].append({**store.stats(), "samples": n,
                                      "store_cpu": process_seconds(store.pid) - store_cpu})
        for name, (wall, cpu) in this_round.items():
            rates[name].append(statistics.median(wall))
            cpu_rates[name].append(statistics.median(cpu))
        for name in beside:
            remote, local = this_round[name][0], this_round[name[3:]][0]
            beside[name] += [x / y for x, y in zip(remote, local, strict=True)]
        for name, (baseline, measured) in in_turn_pairs.items():
            in_turns[name].append(paired_ratio(baseline(), measured()))

    def rate(name):
        return statistics.median(rates[name])

    def ratio(a, b, of=rates):
        return statistics.median(x / y for x, y in zip(of[a], of[b], strict=True))

    print(f"\nlocal, one process, medians of {args.rounds} interleaved rounds (samples/s):")
    print(f"  decode-only floor (JPEG + EXR)      {rate('floor'):7.1f}")
    print(f"  plain webdataset + decode + crop    {rate('wds'):7.1f}   ({ratio('wds', 'floor'):.2f} of floor)")
    print(f"  Stream (crc32 checked) + crop       {rate('stream'):7.1f}   ({ratio('stream', 'floor'):.2f} of floor, "
          "which does not crop: the two like-for-like ratios below carry the ≥ 0.9 target)")
    crop_cost = 1 - ratio("crop floor", "floor")
    turns = {name: statistics.median(values) for name, values in in_turns.items()}
    print(f"  decode + the same crop, in memory   {rate('crop floor'):7.1f}   (the crop costs {crop_cost:.0%} of the "
          f"floor); Stream + crop ÷ it {turns['crop']:.2f} {verdict(turns['crop'], 0.9)} (whole epochs: "
          f"{ratio('stream', 'crop floor'):.2f}), webdataset ÷ it {ratio('wds', 'crop floor'):.2f}")
    print(f"  Stream without the crop             {rate('stream decode'):7.1f}   {turns['no crop']:.2f} of the decode "
          f"floor (the loader's own cost) {verdict(turns['no crop'], 0.9)} (whole epochs: "
          f"{ratio('stream decode', 'floor'):.2f})")
    print(f"  Stream, crc32 not checked           {rate('unchecked'):7.1f}   checked ÷ unchecked {turns['check']:.3f} "
          f"{verdict(turns['check'], 0.95)} (whole epochs: {ratio('stream', 'unchecked'):.3f})")
    print(f"  (the three verdicts' ratios: the two loaders in turns of {PAIR_CHUNK} samples through one epoch each "
          f"(`paired_ratio`), median of {args.rounds} rounds; "
          + ", ".join(f"{name} {min(v):.2f}–{max(v):.2f}" for name, v in in_turns.items()) + ")")
    share = crc32_seconds(run_dir) * statistics.median(cpu_rates["stream"]) / len(Stream([run_dir]).catalogue)
    print(f"  the check alone: the crc32 of an epoch's sample bytes takes {share:.1%} of the Stream's CPU time per "
          f"epoch, i.e. checked ÷ unchecked = {1 - share:.3f} {verdict(1 - share, 0.95)}")
    print(f"local, 2 DataLoader workers, batches of {BATCH} (samples/s):")
    print(f"  plain webdataset                    {rate('wds2'):7.1f}")
    print(f"  TorchStream                         {rate('torch2'):7.1f}   ÷ webdataset {ratio('torch2', 'wds2'):.2f} "
          f"{verdict(ratio('torch2', 'wds2'), 1.0)}")
    print(f"  TorchStream, a fresh shared block   {rate('torch2 fresh'):7.1f}   ÷ webdataset "
          f"{ratio('torch2 fresh', 'wds2'):.2f}; reused blocks ÷ fresh {ratio('torch2', 'torch2 fresh'):.2f} "
          "(reuse_memory=False: every batch in new shared memory, as torch's default_collate puts it)")
    if store is not None:
        report_s3(run_dir, args, store, rates, beside, traffic, memory)
    print("\nthe same ratios per CPU-second (this process, its workers and their curl; not the store's): on a busy "
          "machine a loader with more threads gets more of the cores, which wall-clock ratios then reward")
    cpu_pairs = [("Stream without the crop ÷ decode floor", "stream decode", "floor"),
                 ("Stream + crop ÷ crop floor", "stream", "crop floor"),
                 ("crc32 checked ÷ unchecked", "stream", "unchecked"),
                 ("TorchStream ÷ webdataset, 2 workers", "torch2", "wds2")]
    if store is not None:
        cpu_pairs += [("Stream S3 ÷ local", "s3 stream", "stream"), ("TorchStream S3 ÷ local", "s3 torch2", "torch2"),
                      ("webdataset S3 ÷ local, 2 workers", "s3 wds2", "wds2")]
    for label, a, b in cpu_pairs:
        print(f"  {label:<38} {ratio(a, b, cpu_rates):.2f}")
    report_handles([small], "local", work)
    if store is not None:
        small_remote, _ = upload(store, small, f"{BUCKET}-small")
        report_handles([small_remote], "S3", work, store.storage_options())
    print("\norder locality (this corpus; a shard holds few scenes), stream.block_bytes in shards' worth:")
    print("  block            P(neighbours share a scene)   scenes per batch of 8   shards per 32 positions")
    for name, same, per_batch, live in locality(run_dir):
        print(f"  {name:<16} {same:27.3f} {per_batch:23.2f} {live:25.2f}")


def report_s3(run_dir: str, args, store, rates, beside, traffic, memory: str) -> None:
    needed = int(Stream([run_dir], decode=False).catalogue.size.sum())
    store.reset()
    Stream([f"s3://{BUCKET}/RUN"], decode=False, storage_options=store.storage_options())
    catalogue_requests = store.stats()["requests"]
    print(f"\nS3 (moto on loopback, +{args.delay * 1000:.0f} ms per response), {args.rounds} rounds; ÷ own local: "
          f"the median over pairs, each S3 epoch beside a local one ({args.s3_pairs} pairs a round for the Stream, "
          f"{len(beside['s3 stream'])} in all; 1 for webdataset):")
    print("  loader                          samples/s  ÷ own local   bytes read ÷ needed   requests/sample   "
          "store CPU s/epoch (ms/request)")
    rows = (("Stream, one process", "stream"), ("plain webdataset, one process", "wds"),
            ("TorchStream, 2 workers", "torch2"), ("plain webdataset, 2 workers", "wds2"))
    read = {}
    for label, key in rows:
        name = f"s3 {key}"
        read[key] = statistics.median(t["bytes"] for t in traffic[name]) / needed
        per_sample = statistics.median(t["requests"] / t["samples"] for t in traffic[name])
        store_cpu = statistics.median(t["store_cpu"] for t in traffic[name])
        per_request = statistics.median(t["store_cpu"] * 1000 / max(t["requests"], 1) for t in traffic[name])
        print(f"  {label:<31} {statistics.median(rates[name]):9.1f} {statistics.median(beside[name]):12.2f} "
              f"{read[key]:21.3f} {per_sample:17.3f} {store_cpu:19.3f} ({per_request:.1f})")
    print("  (store CPU: moto's process, on the same cores as the loaders, where a cloud store's is not theirs)")

    def verdict_beside(name: str) -> str:
        ratios = sorted(beside[name])
        middle = statistics.median(ratios)
        quartiles = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else [middle] * 3
        return (f"{middle:.2f} {verdict(middle, 0.9)} (pairs {ratios[0]:.2f}–{ratios[-1]:.2f}, middle half "
                f"{quartiles[0]:.2f}–{quartiles[2]:.2f})")

    print(f"  Stream from S3 ÷ local, one process: {verdict_beside('s3 stream')}")
    print("  TorchStream from S3 ÷ local, 2 persistent workers, an epoch after the first (the cache emptied): "
          f"{verdict_beside('s3 torch2')}")
    print(f"  the first epoch (workers forked, each making its S3 client; one run, not a median): TorchStream "
          f"{COLD['TorchStream S3'] / COLD['TorchStream local']:.2f}, webdataset "
          f"{COLD['webdataset S3'] / COLD['webdataset local']:.2f}")
    print(f"  bytes read ÷ needed, Stream one process: {read['stream']:.3f} {verdict(read['stream'], 1.05, False)}; "
          f"2 workers: {read['torch2']:.3f} {verdict(read['torch2'], 1.05, False)} (below 1 where a shard an epoch "
          "ends with is one the next epoch opens with: held across the boundary, it is not fetched again; with "
          f"{len(shard_names(run_dir))} shards that is often, with 4,000 rarely)")
    print(f"  catalogue requests per run: {catalogue_requests} {verdict(catalogue_requests, 4, False)}")
    first = {name: statistics.median(times) for name, times in FIRST_BATCH.items()}
    for when, tag in (("the first epoch: fork, filesystems, first fetches", " cold"), ("later epochs", "")):
        print(f"  first batch after ({when}): TorchStream {first[f'TorchStream local{tag}']:.2f} s local, "
              f"{first[f'TorchStream S3{tag}']:.2f} s S3; webdataset {first[f'webdataset local{tag}']:.2f} s local, "
              f"{first[f'webdataset S3{tag}']:.2f} s S3")
    print(f"  (an epoch here is {len(Stream([run_dir], decode=False).catalogue)} samples: at 10 M samples the "
          "start is nothing)")
    steady = {name: statistics.median(x / y for x, y in zip(STEADY[f"{name} S3"], STEADY[f"{name} local"], strict=True))
              for name in ("TorchStream", "webdataset")}
    print(f"  after the first batch, S3 ÷ local, 2 workers: TorchStream {steady['TorchStream']:.2f}, webdataset "
          f"{steady['webdataset']:.2f} (the rate a long epoch keeps; not the target's measure)")
    waits = statistics.median(s["waits"] for s in STALLS)
    print(f"  Stream, one process: the decode loop waited for a fetch {waits:g} time(s) per epoch, "
          f"{statistics.median(s['wait_ms'] for s in STALLS):g} ms in all (median)")
    report_fetch_cpu(store, run_dir, os.path.dirname(memory))
    for name in sorted(os.listdir(memory)):
        figures = json.load(open(os.path.join(memory, name)))
        print(f"  {name[:-5]} (S3, 2 workers): peak RSS {figures['peak_rss_mb']:.0f} MB, private at its end "
              f"{figures['private_mb']:.0f} MB")


def report_fetch_cpu(store, run_dir: str, work: str, rounds: int = 3) -> None:
    """CPU time of this process per MB of whole-shard downloads: the Stream's presigned GET (`presigned_get`),
    and s3fs's ``get_file`` (the Stream's fallback) with botocore's whole-body CRC32 check (the options as
    given) and without it (`shard_options`, what a Stream that checks every sample's crc32 uses); each
    filesystem is made and warmed by one fetch first."""
    import fsspec

    names = shard_names(run_dir)
    sizes = {n: os.path.getsize(os.path.join(run_dir, "shards", n)) for n in names}
    megabytes = sum(sizes.values()) / 2**20
    systems = {"kept": store.storage_options(), "skipped": shard_options(store.storage_options())}
    systems = {k: fsspec.filesystem("s3", skip_instance_cache=True, **o) for k, o in systems.items()}
    target = os.path.join(tempfile.mkdtemp(dir=work), "shard")

    def presigned(name: str) -> None:
        fs = systems["skipped"]
        with open(target, "wb", buffering=0) as f:
            presigned_get(fs.url(f"{BUCKET}/RUN/shards/{name}", expires=600), f.fileno(), sizes[name] + 1)

    fetches = {"presigned": presigned, **{k: (lambda n, fs=fs: fs.get_file(f"{BUCKET}/RUN/shards/{n}", target))
                                          for k, fs in systems.items()}}
    cpu = {k: [] for k in fetches}
    for fetch in fetches.values():
        fetch(names[0])
    for _ in range(rounds):
        for key, fetch in fetches.items():
            started = cpu_seconds()
            for name in names:
                fetch(name)
            cpu[key].append((cpu_seconds() - started) * 1000 / megabytes)
    ms = {k: statistics.median(v) for k, v in cpu.items()}
    print(f"  whole-shard fetch CPU in the reading process (ms/MB): the Stream's presigned GET {ms['presigned']:.2f}; "
          f"s3fs get_file (its fallback) {ms['skipped']:.2f} without botocore's CRC32 of the body, {ms['kept']:.2f} "
          "with it")


def report_handles(runs: list[str], where: str, work: str, storage_options: dict | None = None) -> None:
    """An epoch over many shards with a small handle bound and (remote) a cache of a few shards."""
    cache_dir = tempfile.mkdtemp(dir=work)
    probe = Stream(runs, decode=False, storage_options=storage_options)
    limit = int(8 * probe.catalogue.shard_bytes.max())
    stream = Stream(runs, seed=0, max_open=4, block_bytes=int(2 * probe.catalogue.shard_bytes.mean()),
                    cache_dir=cache_dir, cache_bytes=limit, storage_options=storage_options)
    cache = ShardCache(cache_dir, limit)
    peak_handles = peak_cache = 0
    for _ in stream:
        peak_handles = max(peak_handles, stream.io_stats()["open_handles"])
        peak_cache = max(peak_cache, cache.usage())
    after = stream.io_stats()
    print(f"\n{where}: an epoch over {probe.catalogue.num_shards} shards with max_open=4, cache_bytes={limit}:")
    print(f"  open shard handles: peak {peak_handles}, after the epoch {after['open_handles']} "
          f"{verdict(peak_handles, 4, False)}")
    if where != "local":
        print(f"  cache: peak {peak_cache} bytes {verdict(peak_cache, limit, False)}; "
              f"{after.get('fetches', 0)} whole-shard fetches, {after.get('range_requests', 0)} ranged reads")


if __name__ == "__main__":
    main()
