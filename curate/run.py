"""The one task loop: plan → tasks → run_task → finalize.

Every sample an adapter yields gets exactly one manifest row (kept, dropped or error, with a reason); only kept
samples are encoded and written to shards. A task publishes its shards and its manifest by rename and writes its
``_done`` marker last, so a task either finished completely or is redone from scratch.
"""

from __future__ import annotations

import glob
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
from curate.rundir import RunPaths, finalize, read_json, write_json
from curate.sample import FrameError, Sample, SampleError
from curate.stats import TaskStats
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


def prepare_run_dir(cfg: RunConfig, tasks: list[dict], *, force: bool = False) -> RunPaths:
    """Create the run directory, or check that an existing one was made by the same config and plan."""
    paths = RunPaths(cfg.out)
    config_path = os.path.join(cfg.out, "config.json")
    if os.path.exists(config_path) and force:
        for name in ("manifests", "shards", "thumbs", "_done", "report"):
            shutil.rmtree(os.path.join(cfg.out, name), ignore_errors=True)
        for name in ("config.json", "plan.json", "index.json", "stats.json", "filters.json"):
            if os.path.exists(os.path.join(cfg.out, name)):
                os.remove(os.path.join(cfg.out, name))
    elif os.path.exists(config_path):
        _check_same_run(cfg, tasks, config_path)
    for directory in (paths.manifests, paths.shards, paths.thumbs, paths.done):
        os.makedirs(directory, exist_ok=True)
    write_json(config_path, {"config": cfg.to_dict(), "hash": cfg.hash()})
    write_json(os.path.join(cfg.out, "plan.json"), {"source": cfg.source, "tasks": tasks})
    return paths


def _check_same_run(cfg: RunConfig, tasks: list[dict], config_path: str) -> None:
    old = read_json(config_path)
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
    old_plan = read_json(os.path.join(cfg.out, "plan.json")).get("tasks")
    if old_plan != tasks:
        raise RunDirError(f"{cfg.out}: the source's units changed since the run began; use --force to start over")


# ------------------------------------------------------------------------------------------------ run_task


def run_task(cfg_dict: dict, task: dict, progress: Progress | None = None) -> dict:
    """Run one task to completion and return its ``_done`` marker (also written to disk, last)."""
    cfg = RunConfig.from_dict(cfg_dict)
    adapter = adapters.get(cfg.source)
    paths = RunPaths(cfg.out)
    task_id = task["task"]
    remove_unpublished(paths, adapter.NAME, task_id)
    shards = ShardWriter(paths.shards, adapter.NAME, task_id, cfg.values["shard.max_bytes"])
    thumbs = ShardWriter(paths.thumbs, adapter.NAME, task_id, 1 << 62) if cfg.values["run.thumbnails"] else None
    manifest = ManifestWriter(paths.manifest(adapter.NAME, task_id))
    stats = TaskStats()
    budget = task.get("budget")
    context = _Context(cfg, adapter.NAME, task_id, shards, thumbs, set())
    started = time.perf_counter()
    try:
        for unit in task["units"]:
            for item in _unit_items(adapter, cfg, unit):
                row = _process(item, unit, context)
                manifest.add(row)
                stats.count(row)
                if progress is not None:
                    progress(1)
                if cfg.strict and row["status"] == "error":
                    raise StrictError(row["key"], row["reason"])
                if budget is not None and stats.seen >= budget:
                    break
            if budget is not None and stats.seen >= budget:
                break
        records = shards.close()
        if thumbs is not None:
            thumbs.close()
        manifest.close()
    except BaseException:
        shards.abort()
        if thumbs is not None:
            thumbs.abort()
        raise
    marker = {
        "task": task_id,
        "units": task["units"],
        "manifest": os.path.basename(manifest.path),
        "shards": [r.to_dict() for r in records],
        "counts": stats.to_dict(),
        "seconds": round(time.perf_counter() - started, 3),
    }
    write_json(paths.marker(task_id), marker)
    return marker


@dataclass
class _Context:
    cfg: RunConfig
    source: str
    task: int
    shards: ShardWriter
    thumbs: ShardWriter | None
    keys: set[str]


def remove_unpublished(paths: RunPaths, source: str, task: int) -> None:
    """Delete whatever an earlier, unfinished attempt of this task left behind."""
    stem = f"{source}-{task:05d}"
    for directory in (paths.shards, paths.thumbs):
        for path in glob.glob(os.path.join(directory, f"{stem}-*.tar*")):
            os.remove(path)
    for path in glob.glob(os.path.join(paths.manifests, f"{stem}.parquet*")):
        os.remove(path)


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
    row["shard"], row["offset"], row["size"] = ctx.shards.write(members, source=item.source, hfov_deg=row["hfov_deg"])
    return row


# ------------------------------------------------------------------------------------------------ finalize


def run(cfg: RunConfig, *, force: bool = False, progress: Progress | None = None,
        on_task_done: Callable[[dict], None] | None = None) -> dict:
    """Plan, run every unfinished task, finalize. Returns the stats (plus ``skipped_tasks``)."""
    from curate.executor import run_tasks

    tasks = plan(cfg)
    paths = prepare_run_dir(cfg, tasks, force=force)
    pending = [t for t in tasks if not os.path.exists(paths.marker(t["task"]))]
    run_tasks(run_task, cfg.to_dict(), pending, cfg.workers, progress=progress, on_done=on_task_done)
    stats = finalize(cfg.out)
    stats["skipped_tasks"] = len(tasks) - len(pending)
    return stats
