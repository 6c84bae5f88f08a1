"""`curate focal`: the camera-coverage stage end to end, and its report (focal.png, focal.html, focal.json).

Writes, under the report folder (default ``RUN/report`` of the first run): ``focal.json`` (every figure),
``focal.png`` (both histograms, before and after weighting, with the benchmarks marked), ``focal.html`` and
``render_plan.json`` (the data engine's input); and for each run ``RUN/weights.parquet`` plus the weight sums in
its ``index.json``.
"""

from __future__ import annotations

import html
import math
import os
from collections import Counter

import numpy as np

from curate import focal as F
from curate.benchmarks import Benchmark
from curate.store import write_json

INVALID_LISTED = 50


def run_focal(runs: list[str], benchmarks: list[Benchmark], *, target: str = "mix", mix: float = 0.7,
              clip: float = 10.0, ess_floor: float = 0.3, tolerance: float = 0.1,
              resolution: tuple[int, int] = (640, 480), balance: str = "none", out: str | None = None) -> dict:
    """Compute histograms, coverage, weights and the render plan; write everything. Returns focal.json's dict."""
    if target not in F.TARGETS:
        raise F.FocalError(f"--target {target!r}: choose one of {', '.join(F.TARGETS)}")
    if balance not in F.BALANCES:
        raise F.FocalError(f"--balance {balance!r}: choose one of {', '.join(F.BALANCES)}")
    if not 0.0 <= mix <= 1.0 or clip <= 1.0 or not 0.0 < ess_floor <= 1.0:
        raise F.FocalError("--mix must be in [0, 1], --clip > 1, --ess-floor in (0, 1]")
    corpus = F.load_corpus(runs)
    fx_norm = corpus.fx_norm
    bins = F.bin_of(fx_norm)
    p = F.histogram(bins)
    q = F.target_distribution(p, F.benchmark_distribution(benchmarks), target, mix)
    weights = _weights(corpus, bins, q, clip, balance)
    ess = F.ess_fraction(weights)
    if ess < ess_floor:
        raise F.FocalError(
            f"the target would leave an effective sample size of {ess:.1%} of the corpus, under the floor "
            f"{ess_floor:.0%}: lower --mix (now {mix}), lower --clip (now {clip}), or --ess-floor; or add data in "
            "the missing focal band (see the render plan of a milder target)")
    p_weighted = F.histogram(bins, weights)
    result = {
        "runs": runs, "samples": int(len(bins)), "quantity": "fx/width", "bin_edges": F.EDGES.tolist(),
        "target": {"kind": target, "mix": mix, "clip": clip, "balance": balance, "distribution": q.tolist()},
        "histogram": p.tolist(), "histogram_weighted": p_weighted.tolist(),
        "outside_range": int(np.count_nonzero((fx_norm < F.EDGES[0]) | (fx_norm > F.EDGES[-1]))),
        "ess_frac": ess, "weight_max": float(weights.max()),
        "tv_to_target": {"before": F.total_variation(p, q), "after": F.total_variation(p_weighted, q)},
        "coverage": _coverage(fx_norm, weights, p, p_weighted, benchmarks, tolerance),
        "pixel_view": _pixel_view(corpus, weights, benchmarks, resolution),
        "invalid_focal": {"count": len(corpus.invalid), "rows": corpus.invalid[:INVALID_LISTED]},
        "render_plan": F.render_plan(bins, q),
    }
    F.write_weights(runs, corpus, weights, bins, ess)
    _write_report(result, benchmarks, runs[0], out)
    return result


REPORT_FILES = ("focal.json", "render_plan.json", "focal.png", "focal.html")


def _write_report(result: dict, benchmarks: list[Benchmark], run: str, out: str | None) -> None:
    """The report files into ``out``, or into RUN/report (written locally, then published for a URL run)."""
    import tempfile

    from curate.store import Store

    store = Store(run)
    local_dir = out or (store.path("report") if store.local else tempfile.mkdtemp(prefix="curate-report-"))
    os.makedirs(local_dir, exist_ok=True)
    write_json(os.path.join(local_dir, "focal.json"), result)
    write_json(os.path.join(local_dir, "render_plan.json"), {
        "quantity": "fx/width", "target": result["target"], "corpus_samples": result["samples"],
        "bands": result["render_plan"], "total": sum(b["count"] for b in result["render_plan"])})
    _plot(result, benchmarks, os.path.join(local_dir, "focal.png"))
    with open(os.path.join(local_dir, "focal.html"), "w") as f:
        f.write(_html(result))
    if out is None and not store.local:
        for name in REPORT_FILES:
            store.publish(os.path.join(local_dir, name), f"report/{name}")


def _weights(corpus: F.Corpus, bins: np.ndarray, q: np.ndarray, clip: float, balance: str) -> np.ndarray:
    if balance == "none":
        return F.weights_for(bins, q, clip)
    weights = np.empty(len(bins))
    for source in np.unique(corpus.sources):  # match the target inside each source, keep the sources' shares
        mine = corpus.sources == source
        weights[mine] = F.weights_for(bins[mine], q, clip)
    return weights / weights.mean()


def _coverage(fx_norm, weights, p, p_weighted, benchmarks, tolerance) -> list[dict]:
    rows = []
    ones = np.ones_like(weights)
    for bench in benchmarks:
        rows.append({
            "benchmark": bench.name, "fx_norm": bench.fx_norm,
            "hfov_deg": math.degrees(2 * math.atan(0.5 / bench.fx_norm)),
            "tolerance": tolerance, "share_within": F.coverage_share(fx_norm, ones, bench, tolerance),
            "share_within_weighted": F.coverage_share(fx_norm, weights, bench, tolerance),
            "density_vs_median": F.density_ratio(p, bench),
            "density_vs_median_weighted": F.density_ratio(p_weighted, bench),
        })
    return sorted(rows, key=lambda r: (r["share_within"], r["benchmark"]))


def _pixel_view(corpus: F.Corpus, weights, benchmarks, resolution) -> dict:
    px = F.pixel_focal(corpus.fx, corpus.width, corpus.height, resolution)
    edges = np.geomspace(max(px.min() * 0.9, 1.0), px.max() * 1.1, 41)
    counts, _ = np.histogram(px, bins=edges)
    weighted, _ = np.histogram(px, bins=edges, weights=weights)
    top = Counter(np.round(px).astype(int).tolist()).most_common(50)
    bench_px = {b.name: [F.pixel_focal(np.array([f * b.width]), np.array([b.width]), np.array([b.height]),
                                       resolution)[0] for f, _ in b.cameras] for b in benchmarks if b.width}
    return {"resolution": list(resolution), "bin_edges_px": edges.tolist(), "histogram": counts.tolist(),
            "histogram_weighted": weighted.tolist(), "top50_focal_px": [[f, n] for f, n in top],
            "benchmarks_px": bench_px}


def _plot(result: dict, benchmarks: list[Benchmark], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.array(result["bin_edges"])
    centres = np.sqrt(edges[:-1] * edges[1:])
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(11, 8.5), constrained_layout=True)
    top.bar(edges[:-1], result["histogram"], width=np.diff(edges), align="edge", color="#9db4d0",
            edgecolor="white", label="corpus (kept samples)")
    top.step(centres, result["histogram_weighted"], where="mid", color="#1f4e89", lw=2, label="corpus, weighted")
    top.plot(centres, result["target"]["distribution"], "--", color="#d9822b", lw=1.5, label="target")
    colours = plt.cm.tab10(np.linspace(0, 1, max(len(benchmarks), 1)))
    ymax = max(max(result["histogram"]), max(result["histogram_weighted"])) * 1.15
    for colour, bench in zip(colours, benchmarks, strict=False):
        for value, _ in bench.cameras:
            top.axvline(value, color=colour, lw=1.2, alpha=0.8)
        top.text(bench.fx_norm, ymax * 0.98, bench.name, rotation=90, va="top", ha="right", fontsize=8, color=colour)
    top.set_xscale("log")
    top.set_ylim(0, ymax)
    top.set_xlabel("fx / image width  (resolution-independent; top axis: horizontal FOV)")
    top.set_ylabel("share of samples")
    fov_ticks = [120, 90, 75, 60, 45, 30, 20, 15]
    top.set_xlim(edges[0], edges[-1])
    secondary = top.twiny()
    secondary.set_xscale("log")
    secondary.set_xlim(top.get_xlim())
    secondary.set_xticks([0.5 / math.tan(math.radians(a) / 2) for a in fov_ticks], [f"{a}°" for a in fov_ticks])
    secondary.minorticks_off()
    secondary.set_xlabel("horizontal FOV")
    top.legend(loc="upper right", fontsize=8)
    view = result["pixel_view"]
    px_edges = np.array(view["bin_edges_px"])
    bottom.bar(px_edges[:-1], view["histogram"], width=np.diff(px_edges), align="edge", color="#b9d3a8",
               edgecolor="white", label="corpus")
    bottom.step(np.sqrt(px_edges[:-1] * px_edges[1:]), view["histogram_weighted"], where="mid", color="#2d6a1f",
                lw=2, label="corpus, weighted")
    for colour, (name, values) in zip(colours, view["benchmarks_px"].items(), strict=False):
        for value in values:
            bottom.axvline(value, color=colour, lw=1.2, alpha=0.8)
        bottom.text(values[0], bottom.get_ylim()[1] * 0.98, name, rotation=90, va="top", ha="right", fontsize=8,
                    color=colour)
    bottom.set_xscale("log")
    w, h = view["resolution"]
    bottom.set_xlabel(f"fx in pixels at the working resolution {w}×{h} (each image resized to cover it)")
    bottom.set_ylabel("samples")
    bottom.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"Camera coverage: {result['samples']} samples; ESS {result['ess_frac']:.0%}; "
                 f"TV to target {result['tv_to_target']['before']:.2f} → {result['tv_to_target']['after']:.2f}")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _html(result: dict) -> str:
    rows = "".join(
        f"<tr><td>{html.escape(r['benchmark'])}</td><td>{r['fx_norm']:.3f}</td><td>{r['hfov_deg']:.1f}</td>"
        f"<td>{r['share_within']:.1%}</td><td>{r['share_within_weighted']:.1%}</td>"
        f"<td>{r['density_vs_median']:.2f}</td><td>{r['density_vs_median_weighted']:.2f}</td></tr>"
        for r in result["coverage"])
    plan = "".join(f"<tr><td>{b['fx_norm']:.3f}</td><td>{b['hfov_deg']:.1f}</td><td>{b['lens_mm_36mm_sensor']:.1f}"
                   f"</td><td>{b['have']}</td><td>{b['count']}</td></tr>" for b in result["render_plan"])
    tol = result["coverage"][0]["tolerance"] if result["coverage"] else 0.1
    invalid = result["invalid_focal"]
    return f"""<!doctype html><meta charset=utf-8><title>curate focal report</title>
<style>body{{font:14px sans-serif;margin:2em}}td,th{{padding:2px 10px;text-align:right}}</style>
<h1>Camera coverage</h1>
<p>{result['samples']} kept samples; effective sample size after weighting {result['ess_frac']:.1%};
largest weight {result['weight_max']:.2f}; total-variation distance to the target
{result['tv_to_target']['before']:.3f} → {result['tv_to_target']['after']:.3f};
{result['outside_range']} samples outside fx/W ∈ [0.25, 4]; {invalid['count']} rows with a missing or
non-positive focal (listed in focal.json).</p>
<img src="focal.png" width="1000">
<h2>Benchmarks, worst covered first</h2>
<table><tr><th>benchmark</th><th>fx/W</th><th>hFOV°</th><th>share within ±{tol:.0%}</th><th>weighted</th>
<th>density / median</th><th>weighted</th></tr>{rows}</table>
<h2>Render plan (render_plan.json)</h2>
<table><tr><th>fx/W</th><th>hFOV°</th><th>lens mm (36 mm sensor)</th><th>have</th><th>add</th></tr>{plan}</table>
"""
