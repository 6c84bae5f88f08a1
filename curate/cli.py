"""`curate`: the command line. Each command parses its flags, builds its config, and calls one function."""

from __future__ import annotations

import os
import sys
import time

import click
from rich.console import Console
from rich.table import Table

console = Console(stderr=True)


class ListingCommand(click.Command):
    """A command whose 'no such option' error lists the options it does have."""

    def make_context(self, info_name, args, parent=None, **extra):
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except click.NoSuchOption as exc:
            allowed = sorted(o for p in self.params for o in getattr(p, "opts", []) if o.startswith("-"))
            exc.message = f"{exc.message}\nAllowed options: {', '.join(allowed)}"
            raise


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """Curate public depth datasets into point-map shards for monocular metric-geometry training."""


@main.command(cls=ListingCommand)
@click.option("--source", required=True, help="Adapter name (see `curate sources`) or a dotted module path.")
@click.option("--out", "out", required=True, help="Run directory to write: a path or an fsspec URL (s3://…).")
@click.option("--root", default=None, help="Source root (native layout; a path or fsspec URL). "
              "Default: source.root of the config.")
@click.option("--limit", type=int, default=None, help="At most N samples, shared evenly over the tasks.")
@click.option("--workers", type=int, default=min(4, os.cpu_count() or 1), show_default=True,
              help="Parallel worker processes (1 = run in this process).")
@click.option("--strict", is_flag=True, help="Stop at the first error row and exit non-zero naming the key.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, exists=True),
              help="TOML file of overrides (above configs/<source>.toml, below --set).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override one config key, e.g. --set synthetic.seed=3 (repeatable; last wins).")
@click.option("--force", is_flag=True, help="Start over if --out holds a run made with another config.")
@click.option("--executor", default="local", show_default=True,
              help="local (process pool) | ray (Ray tasks; pip install '.[ray]').")
@click.option("--address", default=None, help="With --executor ray: a cluster address (auto | HOST:PORT); "
              "default: a local Ray instance with --workers CPUs.")
@click.option("--follow-symlinks", is_flag=True, help="Read through symlinks that lead outside --root "
              "(default: refused, each such file an error row); same as --set source.follow_symlinks=true.")
def run(source, out, root, limit, workers, strict, config_file, sets, force, executor, address,
        follow_symlinks) -> None:
    """Turn a source into manifests, shards, an index and stats under --out.

    A rerun of the same command skips the tasks already done (their `_done` markers) and redoes the rest.
    Exit status: 0 done (error rows included), 2 bad flags or run directory, 3 --strict stopped at an error row,
    4 tasks failed or two tasks stored one key, 5 another process is using --out.
    """
    from curate import config as config_module
    from curate.executor import TaskFailures
    from curate.run import DuplicateKeysError, RunDirError, StrictError
    from curate.run import run as run_pipeline
    from curate.store import RunLockedError

    if follow_symlinks:
        sets = (*sets, "source.follow_symlinks=true")
    try:
        cfg = config_module.resolve(source, out, root=root, limit=limit, workers=workers, strict=strict,
                                    config_file=config_file, sets=sets, executor=executor, address=address)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    started = time.perf_counter()
    try:
        with _progress() as (advance, task_done):
            stats = run_pipeline(cfg, force=force, progress=advance, on_task_done=task_done)
    except StrictError as exc:
        console.print(f"[bold red]strict:[/] error at key [bold]{exc.key}[/]: {exc.reason}")
        sys.exit(3)
    except (RunDirError, config_module.ConfigError) as exc:
        raise click.UsageError(str(exc)) from None
    except (TaskFailures, DuplicateKeysError) as exc:
        console.print(str(exc), style="bold red", markup=False)
        sys.exit(4)
    except RunLockedError as exc:
        console.print(str(exc), style="bold red", markup=False)
        sys.exit(5)
    _print_summary(cfg, stats, time.perf_counter() - started)


class _progress:
    """A rich progress bar over samples and tasks; yields (advance(n), task_done(marker)) callbacks."""

    def __enter__(self):
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(TextColumn("[bold]curate run"), BarColumn(), TextColumn("{task.description}"),
                                 TimeElapsedColumn(), console=console, transient=False)
        self.progress.__enter__()
        self.samples, self.tasks, self.started = 0, 0, time.perf_counter()
        self.bar = self.progress.add_task("starting", total=None)
        return self.advance, self.task_done

    def _update(self) -> None:
        rate = self.samples / max(time.perf_counter() - self.started, 1e-9)
        self.progress.update(self.bar, description=f"{self.samples} samples · {self.tasks} tasks · {rate:.1f}/s")

    def advance(self, n: int) -> None:
        self.samples += n
        self._update()

    def task_done(self, marker: dict) -> None:
        self.tasks += 1
        self._update()

    def __exit__(self, *exc):
        return self.progress.__exit__(*exc)


def _print_summary(cfg, stats: dict, seconds: float) -> None:
    table = Table(title=f"curate run → {cfg.out}", title_justify="left")
    for column in ("source", "seen", "kept", "dropped", "error", "top reasons"):
        table.add_column(column, justify="left" if column in ("source", "top reasons") else "right")
    for source, entry in stats["by_source"].items():
        reasons = {**entry["dropped_reasons"], **entry["error_reasons"]}
        top = ", ".join(f"{k} {v}" for k, v in list(reasons.items())[:3]) or "-"
        table.add_row(source, *(str(entry[k]) for k in ("seen", "kept", "dropped", "error")), top)
    out = Console()
    out.print(table)
    totals = stats["totals"]
    out.print(
        f"{totals['seen']} samples in {seconds:.1f} s ({totals['seen'] / max(seconds, 1e-9):.1f}/s); "
        f"{stats['shards']} shards, {stats['shard_bytes'] / 1e6:.1f} MB; tasks {stats['tasks_done']}/"
        f"{stats['tasks_planned']} done ({stats['skipped_tasks']} already done before this run)"
    )
    bins = " ".join(f"{k}°:{v}" for k, v in stats["focal_bins"].items())
    out.print(f"horizontal FOV of kept samples: {bins or '-'}")
    out.print(f"manifests: {cfg.out}/manifests   shards: {cfg.out}/shards   index: {cfg.out}/index.json   "
              f"stats: {cfg.out}/stats.json")


@main.command(cls=ListingCommand)
def sources() -> None:
    """List the adapters with their facts and options (set with --set NAME.OPTION=VALUE)."""
    import adapters
    from curate.config import source_defaults_file

    for name in sorted(adapters.SOURCES):
        adapter = adapters.get(name)
        facts = source_defaults_file(name)
        options = {**adapter.OPTIONS, **{k.split(".", 1)[1]: v for k, v in facts.items() if k.startswith(f"{name}.")}}
        click.secho(name, bold=True)
        depth_range = facts.get("filters.depth_range.range", "?")
        click.echo(f"  label type {facts.get('source.label_type', '?')}, metric {facts.get('source.metric', '?')}, "
                   f"domain {facts.get('source.domain', '?')}, depth range {depth_range} m")
        if facts.get("source.notes"):
            click.echo(f"  {facts['source.notes']}")
        for key, value in options.items():
            click.echo(f"  --set {name}.{key}={_as_flag_value(value)}")


def _as_flag_value(value) -> str:
    """A value written the way --set reads it back."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list):
        return ",".join(str(v) for v in value)
    return str(value)


@main.command(name="filter", cls=ListingCommand)
@click.argument("run_dir")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="A new filter threshold, e.g. --set filters.blur.max=0.6 (repeatable).")
def filter_command(run_dir, sets) -> None:
    """Re-decide kept/dropped from the stored scores (no image is read); rewrites manifests, index and stats."""
    from curate.config import ConfigError
    from curate.filtering import refilter
    from curate.store import NotARunError, RunLockedError
    from manifests.read import ManifestError

    try:
        result = refilter(run_dir, sets)
    except (ConfigError, NotARunError, ManifestError) as exc:
        raise click.UsageError(str(exc)) from None
    except RunLockedError as exc:
        console.print(str(exc), style="bold red", markup=False)
        sys.exit(5)
    except PermissionError as exc:
        raise click.UsageError(f"cannot write to {run_dir}: {exc.strerror or exc} ({exc.filename or ''})") from None
    except FileNotFoundError as exc:
        raise click.UsageError(f"{run_dir} is not a curate run directory ({exc})") from None
    changes = ", ".join(f"{k} {v}" for k, v in result["changes"].items()) or "no decision changed"
    totals = result["stats"]["totals"]
    click.echo(f"{changes}; now kept {totals['kept']}, dropped {totals['dropped']}, error {totals['error']}")


@main.command(cls=ListingCommand)
@click.argument("runs", nargs=-1, required=True)
@click.option("--benchmarks", default="nyuv2,kitti,eth3d,ibims1,ddad,diode,hammer", show_default=True,
              help="Benchmark presets (configs/benchmarks.toml), comma-separated.")
@click.option("--benchmark-dir", "benchmark_dirs", multiple=True, type=click.Path(exists=True, file_okay=False),
              help="Also a benchmark read from its own files (annotation json or MoGe meta.json folders).")
@click.option("--benchmark-view", default="eval", show_default=True,
              help="Preset cameras as evaluated (eval: MoGe's crop) or as shot (native).")
@click.option("--target", default="mix", show_default=True, help="mix | benchmarks | uniform (over the corpus span).")
@click.option("--mix", type=float, default=0.7, show_default=True, help="Benchmarks' share of the mix target.")
@click.option("--clip", type=float, default=10.0, show_default=True, help="Largest weight (relative to mean 1).")
@click.option("--ess-floor", type=float, default=0.3, show_default=True, help="Refuse weights under this ESS/N.")
@click.option("--tolerance", type=float, default=0.1, show_default=True, help="±relative focal for coverage.")
@click.option("--resolution", default="640x480", show_default=True, help="Working W×H of the pixel-focal view.")
@click.option("--balance", default="none", show_default=True, help="none | source (match the target per source).")
@click.option("--out", "out", default=None, type=click.Path(file_okay=False), help="Report folder (RUN/report).")
def focal(runs, benchmarks, benchmark_dirs, benchmark_view, target, mix, clip, ess_floor, tolerance, resolution,
          balance, out) -> None:
    """Camera coverage of RUNS against the benchmarks; sampling weights; render plan; report."""
    from curate.benchmarks import BenchmarkError, from_directory, load_presets
    from curate.focal import FocalError
    from curate.focal_report import run_focal

    try:
        w, h = (int(v) for v in resolution.lower().replace("×", "x").split("x"))
        chosen = load_presets([b for b in benchmarks.split(",") if b], benchmark_view)
        chosen += [from_directory(d) for d in benchmark_dirs]
        result = run_focal(list(runs), chosen, target=target, mix=mix, clip=clip, ess_floor=ess_floor,
                           tolerance=tolerance, resolution=(w, h), balance=balance, out=out)
    except (BenchmarkError, FocalError) as exc:
        raise click.UsageError(str(exc)) from None
    except FileNotFoundError as exc:
        raise click.UsageError(f"not a curate run directory ({exc})") from None
    except ValueError:
        raise click.UsageError(f"--resolution {resolution!r}: expected WIDTHxHEIGHT") from None
    out_console = Console()
    table = Table(title="coverage, worst first", title_justify="left")
    for column in ("benchmark", "fx/W", "hFOV°", f"within ±{tolerance:.0%}", "weighted", "density/median"):
        table.add_column(column, justify="right")
    for r in result["coverage"]:
        table.add_row(r["benchmark"], f"{r['fx_norm']:.3f}", f"{r['hfov_deg']:.1f}", f"{r['share_within']:.1%}",
                      f"{r['share_within_weighted']:.1%}", f"{r['density_vs_median']:.2f}")
    out_console.print(table)
    plan = result["render_plan"]
    out_console.print(
        f"{result['samples']} samples; ESS {result['ess_frac']:.1%}; TV to target "
        f"{result['tv_to_target']['before']:.3f} → {result['tv_to_target']['after']:.3f}; "
        f"{result['invalid_focal']['count']} rows with missing/non-positive focal; render plan: "
        f"{sum(b['count'] for b in plan)} samples in {len(plan)} bands")
    out_console.print(f"report: {out or os.path.join(runs[0], 'report')}/focal.html; weights: RUN/weights.parquet")


@main.command(cls=ListingCommand)
@click.argument("runs", nargs=-1, required=True)
@click.option("--weights", default=None, help="Target shares per group, comma-separated, in group order "
              "(runs as given; sources and focal bins sorted). Default: natural (focal: weights.parquet).")
@click.option("--by", default="run", show_default=True, help="Group by run | source | focal (bin).")
@click.option("--count", type=int, default=None, help="How many samples to stream [default: 20; with --check, "
              "the whole epoch].")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--epoch", type=int, default=0, show_default=True)
@click.option("--rank", type=int, default=0, show_default=True)
@click.option("--world", type=int, default=1, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="One JSON object per sample, then a summary object.")
@click.option("--check", is_flag=True, help="Decode and verify (crc32) every sample streamed; print only the "
              "damaged ones, by key and shard; exit 1 if there are any.")
@click.option("--set", "sets", multiple=True, metavar="stream.KEY=VALUE", help="A stream option: stream."
              "block_bytes, max_open, prefetch, cache_dir, cache_bytes, verify (repeatable).")
def stream(runs, weights, by, count, seed, epoch, rank, world, as_json, check, sets) -> None:
    """Print the samples training would see, in order, and the realised vs target proportions; a sample whose
    bytes are missing (deleted or truncated shard) is named as damaged instead, and the exit code is 1."""
    import json as json_module
    import warnings
    from collections import Counter

    from sharding.stream import CatalogueError, Stream, StreamError, StreamOptions

    if count is None and not check:
        count = 20
    try:
        shares = [float(w) for w in weights.split(",")] if weights else None
        st = Stream(list(runs), by=by, weights=shares, seed=seed, rank=rank, world=world, batch_size=1,
                    decode=check, epoch_size=max(count * world, 1) if count is not None else None,
                    options=StreamOptions.from_sets(sets))
    except CatalogueError as exc:
        raise click.ClickException(str(exc)) from None
    except (StreamError, ValueError) as exc:
        raise click.UsageError(str(exc)) from None
    st.set_epoch(epoch)
    group_of = {"run": "run", "source": "source", "focal": "focal_bin"}[by]
    seen: Counter = Counter()
    streamed = reported = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # each damaged sample is printed below
        for _, samples in st.batches():
            streamed += 1
            for item in samples:
                seen[str(item[group_of])] += 1
                if check:
                    continue
                if as_json:
                    click.echo(json_module.dumps(item))
                else:
                    click.echo(f"{item['position']:>8} {item['key']}  [{item[group_of]}]")
            for error in st.errors[reported:]:
                if as_json:
                    click.echo(json_module.dumps({"damaged": error["key"], "shard": error["shard"],
                                                  "error": error["error"]}))
                else:
                    click.echo(f"DAMAGED {error['key']} in {error['shard']}: {error['error']}")
            reported = len(st.errors)
    st.close()
    total = sum(seen.values())
    summary = {name: {"target": float(share), "realised": seen.get(name, 0) / max(total, 1), "count": seen.get(name, 0)}
               for name, share in zip(st.group_names, st.shares, strict=True)}
    damaged = len(st.errors)
    if as_json:
        click.echo(json_module.dumps({"summary": summary, "samples": total, "streamed": streamed, "damaged": damaged,
                                      "checked": check, "by": by, "seed": seed, "epoch": epoch}))
    else:
        verb = "checked (decoded, crc32)" if check else "listed"
        click.echo(f"\n{streamed} samples {verb}: {total} intact, {damaged} damaged; by {by}:")
        for name, entry in summary.items():
            click.echo(f"  {name}: target {entry['target']:.3f}, realised {entry['realised']:.3f} ({entry['count']})")
    if damaged:
        sys.exit(1)


@main.command(cls=ListingCommand)
@click.argument("run_dir")
@click.option("--format", "fmt", default="folder", show_default=True, help="Output format (folder).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Folder to write into.")
def export(run_dir, fmt, out) -> None:
    """Write RUN_DIR's kept samples in the folder format (read back with --source folder)."""
    from curate.export import ExportError
    from curate.export import export as export_run

    try:
        count = export_run(run_dir, out, fmt)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    except FileNotFoundError as exc:
        raise click.UsageError(f"{run_dir} is not a complete curate run directory ({exc})") from None
    except (ExportError, OSError) as exc:
        click.echo(str(exc), err=True)
        sys.exit(1)
    click.echo(f"{count} samples written under {out}")


@main.command(cls=ListingCommand)
@click.option("--plan", "plan", default=None, type=click.Path(dir_okay=False),
              help="render_plan.json from `curate focal` (RUN/report/render_plan.json).")
@click.option("--scenes", default="room,street,table", show_default=True,
              help="Procedural scenes (room, street, table, wall) and/or .blend files, comma-separated.")
@click.option("--out", "out", default=None, type=click.Path(file_okay=False),
              help="Folder to write (read back with `curate run --source folder --root OUT/diverse`).")
@click.option("--samples", type=int, default=64, show_default=True, help="Cycles samples per pixel.")
@click.option("--size", default="1024x768", show_default=True, help="Image W×H, 4:3.")
@click.option("--variant", default="diverse", show_default=True,
              help="diverse (focals spread over each band) | single (one focal, same poses) | both.")
@click.option("--single-focal", type=float, default=None, help="fx / width of the single variant (default: the "
              "median of the diverse focals).")
@click.option("--limit", type=int, default=None, help="At most N views per variant (the plan's counts scaled down).")
@click.option("--seed", type=int, default=0, show_default=True, help="Focal jitter and Cycles seed.")
@click.option("--threads", type=int, default=min(4, os.cpu_count() or 1), show_default=True,
              help="Cycles CPU threads (fixed, for reproducible timing).")
@click.option("--device", default="auto", show_default=True, help="auto (GPU when Cycles finds one) | cpu | gpu.")
@click.option("--denoise/--no-denoise", default=True, show_default=True, help="OpenImageDenoise on the RGB.")
@click.option("--setup", is_flag=True, help="Make the Blender venv ($CURATE_BLENDER_VENV, default "
              "~/.cache/curate/blender-venv) if it is missing, then render if --plan is given.")
@click.option("--python", "python", default="python3.11", show_default=True, help="Interpreter for --setup.")
@click.option("--force", is_flag=True, help="Render into an --out that holds an earlier render.")
def render(plan, scenes, out, samples, size, variant, single_focal, limit, seed, threads, device, denoise, setup,
           python, force) -> None:
    """Render the focal bands of a render plan with Blender (Cycles) into the folder format."""
    from curate.render import RenderError, setup_env
    from curate.render import render as render_views

    try:
        if setup:
            click.echo(f"Blender {setup_env(python=python, log=click.echo)} ready")
            if plan is None:
                return
        if plan is None or out is None:
            raise RenderError("--plan and --out are required (or --setup alone to make the Blender venv)")
        try:
            w, h = (int(v) for v in size.lower().replace("×", "x").split("x"))
        except ValueError:
            raise RenderError(f"--size {size!r}: expected WIDTHxHEIGHT, e.g. 1024x768") from None
        report = render_views(plan, scenes, out, samples=samples, width=w, height=h, variant=variant,
                              single_focal=single_focal, limit=limit, seed=seed, threads=threads, device=device,
                              denoise=denoise, force=force, log=click.echo)
    except RenderError as exc:
        raise click.UsageError(str(exc)) from None
    per_view = report["seconds_per_view"]
    click.echo(f"{report['rendered']} views rendered, {report['skipped']} skipped "
               f"({', '.join(f'{k} {v}' for k, v in report['skipped_reasons'].items()) or 'none'}); "
               f"{per_view or 0:.2f} s per view; report: {out}/render_report.json")
    for name in ("diverse", "single") if variant == "both" else (variant,):
        click.echo(f"ingest: curate run --source folder --root {out}/{name} --out RUN --set folder.name=render")


@main.command(cls=ListingCommand)
@click.argument("run_dir")
@click.option("--limit", type=int, default=256, show_default=True,
              help="Samples read per source, from shards spread over the run (0 = every sample).")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object on the last line.")
@click.option("--set", "sets", multiple=True, metavar="NAME=VALUE",
              help="A limit or setting of curate.check.CheckConfig, e.g. --set reprojection_px=2 (repeatable).")
@click.option("--out", "out", default=None, help="Report folder (default RUN/report).")
def check(run_dir, limit, as_json, sets, out) -> None:
    """Judge RUN_DIR's stored conventions from its shards: reprojection between frames, pose/focal/depth readings,
    LiDAR edges, gravity, focal plausibility, planarity. Exit 0 when every check passes, 1 when one fails."""
    import json as json_module

    from curate.check import CheckConfig, CheckError, check_run
    from curate.check_report import write_report

    try:
        result, details = check_run(run_dir, limit=limit, cfg=CheckConfig.from_sets(sets))
    except CheckError as exc:
        raise click.UsageError(str(exc)) from None
    except FileNotFoundError as exc:
        raise click.UsageError(f"{run_dir} is not a curate run directory ({exc})") from None
    paths = write_report(run_dir, result, details, out)
    table = Table(title=f"curate check {run_dir}", title_justify="left")
    for column in ("source", "check", "", "value", "limit", "message"):
        table.add_column(column, justify="right" if column in ("value", "limit") else "left")
    for source, entry in result["sources"].items():
        for f in entry["findings"]:
            value = "–" if f["value"] is None else f"{f['value']:.4g}"
            table.add_row(source, f["check"], "[green]pass[/]" if f["ok"] else "[bold red]FAIL[/]", value,
                          f"{f['limit']:.4g}", f["message"])
    (console if as_json else Console(width=200)).print(table)
    console.print(f"report: {paths[-1]}")
    if as_json:
        click.echo(json_module.dumps(result))
    sys.exit(0 if result["ok"] else 1)


@main.command(cls=ListingCommand)
@click.argument("run_dir")
@click.option("--quick", is_flag=True, help="Sizes and hashes only (no decoding).")
def verify(run_dir, quick) -> None:
    """Re-read every shard of RUN_DIR (a path or URL): hashes, counts against the manifests, every field decoded."""
    from curate.verify import verify as verify_run

    try:
        problems, summary = verify_run(run_dir, quick=quick)
    except FileNotFoundError as exc:
        raise click.UsageError(f"{run_dir} is not a complete curate run directory ({exc})") from None
    except OSError as exc:
        raise click.UsageError(f"{run_dir}: cannot read ({exc})") from None
    for problem in problems:
        click.echo(problem)
    what = "sizes and hashes" if quick else "hashes, counts and every decoded field"
    click.echo(f"{summary['checked']} of {summary['shards']} shards checked ({what}): "
               f"{'OK' if not problems else f'{len(problems)} problem(s)'}")
    if problems:
        sys.exit(1)


@main.command(cls=ListingCommand)
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--per-end", type=int, default=8, show_default=True, help="Samples shown at each end of a score.")
def report(run_dir, per_end) -> None:
    """Write RUN/report/: drops per reason per source, and contact sheets of each filter's extremes."""
    from curate.report import write_filter_report
    from curate.store import NotARunError, Store, read_own_config
    from manifests.read import ManifestError
    from sharding.format import ShardFormatError

    try:
        read_own_config(Store(run_dir))
        for path in write_filter_report(run_dir, per_end):
            click.echo(path)
    except FileNotFoundError as exc:
        raise click.UsageError(f"{run_dir} is not a curate run directory ({exc.filename or exc})") from None
    except (NotARunError, ManifestError, ShardFormatError) as exc:
        raise click.UsageError(f"{run_dir}: {exc}") from None
    except PermissionError as exc:
        raise click.UsageError(f"cannot write to {run_dir}/report: {exc.strerror or exc}") from None


@main.command(cls=ListingCommand)
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--key", required=True, help="Sample key, e.g. synthetic/room_0000/cam0/000000.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Folder to write into.")
@click.option("--world", is_flag=True, help="Write the point cloud in world coordinates (when the pose is known).")
def inspect(run_dir, key, out, world) -> None:
    """Write one sample's RGB, colourised depth, PLY point cloud and meta so a person can look at it."""
    from curate.inspect import InspectError, export

    try:
        written = export(run_dir, key, out, world=world)
    except InspectError as exc:
        raise click.UsageError(str(exc)) from None
    for path in written:
        click.echo(path)


if __name__ == "__main__":
    main()
