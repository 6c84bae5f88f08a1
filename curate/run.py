"""The one task loop: plan → tasks → run_task → finalize.

Every sample an adapter yields gets exactly one manifest row (kept, dropped or error, with a reason); only kept
samples are encoded and written to shards. A task publishes its shards and its manifest by rename and writes its
``_done`` marker last, so a task either finished completely or is redone from scratch.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import adapters
import filters
from curate.codecs import CodecError
from curate.config import ConfigError, RunConfig
from curate.rundir import finalize
from curate.sample import FrameError, Sample, SampleError
from curate.stats import TaskStats
from curate.store import Store
from manifests.schema import error_row, sample_row
from manifests.writer import ManifestWriter
from sharding.format import encode_sample, encode_thumbnail
from sharding.writer import ShardWriter

Progress = Callable[[int], None]


class StrictError(RuntimeError):
    """Raised under ``--strict`` at the first error row; names the key."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(key, reason)  # both in args, so it survives pickling across processes
        self.key, self.reason = key, reason

    def __str__(self) -> str:
        return f"{self.key}: {self.reason}"


class RunDirError(RuntimeError):
    pass


# ---------------------------------------------------------------------------------------------------- plan


def plan(cfg: RunConfig) -> list[dict]:
    """Split the source's sorted units into tasks; with ``limit``, share it out evenly over the tasks."""
    adapter = adapters.get(cfg.source)
    units = sorted(adapter.list_units(cfg.root, cfg.section(adapter.NAME)))
    if not units:
        raise ConfigError(f"source {cfg.source!r} found no units under root {cfg.root!r}")
    per = cfg.values["run.units_per_task"]
    tasks = [{"task": i, "units": units[j:j + per]} for i, j in enumerate(range(0, len(units), per))]
    if cfg.limit is not None:
        base, extra = divmod(cfg.limit, len(tasks))
        for task in tasks:
            task["budget"] = base + (1 if task["task"] < extra else 0)
        tasks = [t for t in tasks if t["budget"] > 0]
    return tasks


RUN_FOLDERS = ("manifests", "shards", "thumbs", "logs", "_done", "report", ".staging")
RUN_FILES = ("config.json", "plan.json", "index.json", "stats.json", "filters.json", "weights.parquet",
             "catalogue.parquet")


def prepare_run_dir(cfg: RunConfig, tasks: list[dict], *, force: bool = False) -> Store:
    """Create the run directory, or check that an existing one was made by the same config and plan."""
    store = Store(cfg.out)
    if store.exists("config.json") and force:
        for name in RUN_FOLDERS + RUN_FILES:
            store.remove(name)
    elif store.exists("config.json"):
        _check_same_run(cfg, tasks, store)
    store.makedirs("manifests", "shards", "thumbs", "logs", "_done")
    store.write_json("config.json", {"config": cfg.to_dict(), "hash": cfg.hash()})
    store.write_json("plan.json", {"source": cfg.source, "tasks": tasks})
    return store


def _check_same_run(cfg: RunConfig, tasks: list[dict], store: Store) -> None:
    old = store.read_json("config.json")
    if old.get("hash") != cfg.hash():
        old_cfg = old.get("config", {})
        new_cfg = cfg.to_dict()
        changed = [k for k in ("source", "root", "limit") if old_cfg.get(k) != new_cfg[k]]
        old_values, new_values = old_cfg.get("values", {}), new_cfg["values"]
        changed += [k for k in sorted(set(old_values) | set(new_values)) if old_values.get(k) != new_values.get(k)]
        raise RunDirError(
            f"{cfg.out} was made with another config (changed: {', '.join(changed) or 'unknown'}); "
            "use another --out, or --force to start over"
        )
    if store.read_json("plan.json").get("tasks") != tasks:
        raise RunDirError(f"{cfg.out}: the source's units changed since the run began; use --force to start over")


# ------------------------------------------------------------------------------------------------ run_task


def run_task(cfg_dict: dict, task: dict, progress: Progress | None = None) -> dict:
    """Run one task to completion and return its ``_done`` marker (published last)."""
    cfg = RunConfig.from_dict(cfg_dict)
    adapter = adapters.get(cfg.source)
    store = Store(cfg.out)
    task_id, stem = task["task"], f"{adapter.NAME}-{task['task']:05d}"
    remove_unpublished(store, stem)
    staging = store.staging(task_id)
    for folder in ("shards", "thumbs", "manifests", "logs"):
        os.makedirs(os.path.join(staging, folder))
    shards = ShardWriter(os.path.join(staging, "shards"), adapter.NAME, task_id, cfg.values["shard.max_bytes"])
    thumbs = ShardWriter(os.path.join(staging, "thumbs"), adapter.NAME, task_id, 1 << 62) \
        if cfg.values["run.thumbnails"] else None
    manifest = ManifestWriter(os.path.join(staging, "manifests", f"{stem}.parquet"))
    log = TaskLog(os.path.join(staging, "logs", f"{stem}.log"), task)
    stats, budget = TaskStats(), task.get("budget")
    context = _Context(cfg, adapter.NAME, task_id, shards, thumbs, set())
    started = time.perf_counter()
    try:
        for unit in task["units"]:
            for item in _unit_items(adapter, cfg, unit):
                row = _process(item, unit, context)
                manifest.add(row)
                stats.count(row)
                log.row(row)
                if progress is not None:
                    progress(1)
                if cfg.strict and row["status"] == "error":
                    raise StrictError(row["key"], row["reason"])
                if budget is not None and stats.seen >= budget:
                    break
            if budget is not None and stats.seen >= budget:
                break
        records = shards.close()
        thumb_records = thumbs.close() if thumbs is not None else []
        manifest.close()
        log.close(stats.to_dict(), time.perf_counter() - started)
    except BaseException:
        shards.abort()
        if thumbs is not None:
            thumbs.abort()
        raise
    published = [f"shards/{r.name}" for r in records] + [f"thumbs/{r.name}" for r in thumb_records]
    published += [f"manifests/{stem}.parquet", f"logs/{stem}.log"]
    for rel in published:
        store.publish(os.path.join(staging, rel), rel)
    shutil.rmtree(staging, ignore_errors=True)
    marker = {
        "task": task_id,
        "units": task["units"],
        "manifest": f"{stem}.parquet",
        "published": published,
        "shards": [r.to_dict() for r in records],
        "counts": stats.to_dict(),
        "seconds": round(time.perf_counter() - started, 3),
    }
    store.write_json(f"_done/{task_id:05d}.json", marker)
    return marker


class TaskLog:
    """``logs/{source}-{task}.log``: when the task ran, every row that was not kept, its counters at the end."""

    def __init__(self, path: str, task: dict) -> None:
        self.file = open(path, "w")  # noqa: SIM115 - closed in close(), published with the task's files
        self.file.write(f"task {task['task']} units {' '.join(task['units'])}\n")

    def row(self, row: dict) -> None:
        if row["status"] != "kept":
            self.file.write(f"{row['status']} {row['key']}: {row['reason']}\n")

    def close(self, counts: dict, seconds: float) -> None:
        self.file.write(f"done in {seconds:.2f} s: {json.dumps(counts, sort_keys=True)}\n")
        self.file.close()


@dataclass
class _Context:
    cfg: RunConfig
    source: str
    task: int
    shards: ShardWriter
    thumbs: ShardWriter | None
    keys: set[str]


def remove_unpublished(store: Store, stem: str) -> None:
    """Delete whatever an earlier, unfinished attempt of this task published without its marker."""
    for pattern in (f"shards/{stem}-*.tar*", f"thumbs/{stem}-*.tar*", f"manifests/{stem}.parquet*",
                    f"logs/{stem}.log"):
        for rel in store.glob(pattern):
            store.remove(rel)


def _unit_items(adapter, cfg: RunConfig, unit: str) -> Iterator[Sample | FrameError]:
    """The adapter's items for a unit; a unit that fails mid-way ends with one FrameError naming the failure."""
    try:
        yield from adapter.read_unit(cfg.root, unit, cfg.section(adapter.NAME))
    except Exception as exc:  # one bad unit must not end the run: it becomes an error row
        yield FrameError(f"{adapter.NAME}/{unit}", f"unit_error: reading unit {unit}: {type(exc).__name__}: {exc}",
                         scene=unit)


def _process(item: Any, unit: str, ctx: _Context) -> dict:
    """Validate, filter, encode and write one item; return its manifest row."""
    def failed(key: str, reason: str, scene: str = "") -> dict:
        return error_row(key, source=ctx.source, unit=unit, task=ctx.task, reason=reason, scene=scene)

    if isinstance(item, FrameError):
        reason = item.reason if ":" in item.reason else f"frame_error: {item.reason}"
        return failed(item.key, reason, item.scene)
    if not isinstance(item, Sample):
        return failed(f"{ctx.source}/{unit}", f"adapter_error: yielded {type(item).__name__}, not a Sample")
    try:
        item.validate()
    except SampleError as exc:
        return failed(str(item.key), f"invalid_sample: {exc}", str(item.scene))
    if item.key in ctx.keys:
        return failed(item.key, "duplicate_key: the adapter yielded this key twice", item.scene)
    ctx.keys.add(item.key)
    item, scores, reason = filters.evaluate(item, ctx.cfg.values)
    values = ctx.cfg.values
    if ctx.thumbs is not None:
        ctx.thumbs.write(encode_thumbnail(item), source=item.source, hfov_deg=0.0)
    if reason is not None and not values["shard.store_dropped"]:
        return sample_row(item, unit=unit, task=ctx.task, status="dropped", reason=reason, scores=scores)
    try:
        members = encode_sample(
            item, rgb_format=values["shard.rgb_format"], jpeg_quality=values["shard.jpeg_quality"],
            depth_precision=values["shard.depth_precision"], extra_meta={"scores": scores},
        )
    except CodecError as exc:
        return failed(item.key, f"encode_error: {exc}", item.scene)
    status = "kept" if reason is None else "dropped"
    row = sample_row(item, unit=unit, task=ctx.task, status=status, reason=reason, scores=scores)
    row["shard"], row["offset"], row["size"], row["crc32"] = ctx.shards.write(
        members, source=item.source, hfov_deg=row["hfov_deg"])
    return row


# ------------------------------------------------------------------------------------------------ finalize


def run(cfg: RunConfig, *, force: bool = False, progress: Progress | None = None,
        on_task_done: Callable[[dict], None] | None = None) -> dict:
    """Plan, run every unfinished task, finalize. Returns the stats (plus ``skipped_tasks``)."""
    from curate.executor import run_tasks

    tasks = plan(cfg)
    store = prepare_run_dir(cfg, tasks, force=force)
    pending = [t for t in tasks if not store.exists(f"_done/{t['task']:05d}.json")]
    run_tasks(run_task, cfg.to_dict(), pending, cfg.workers, progress=progress, on_done=on_task_done,
              executor=cfg.executor, address=cfg.address)
    if pending and store.exists("filters.json"):  # a `curate filter` came before: its thresholds hold for all
        from curate.filtering import refilter

        refilter(cfg.out, [], record=False)
    stats = finalize(cfg.out)
    stats["skipped_tasks"] = len(tasks) - len(pending)
    return stats
