"""Camera coverage: the corpus's focal histogram against the benchmarks, sampling weights, and a render plan.

The quantity is ``fx / width`` (resolution-independent; horizontal FOV = 2·atan(1 / (2·fx/W))) on 40 log bins
over [0.25, 4] (HFOV ≈ 127° … 14°); values outside are counted in the edge bins and reported. The pixel view
rescales every image to cover the working resolution W×H (scale = max(W/w, H/h), then a centre crop), so
``fx_px = fx · scale``, as a loader would feed it. Reads manifests only (kept rows), never shards.

Weights move the corpus toward a target ``q = mix · q_bench + (1 − mix) · uniform(corpus span)``, where
``q_bench`` is the benchmarks' mixture smoothed by one bin: ``w = q(b) / p(b)``, normalised to mean 1, clipped to
[``clip_low``, ``clip``], normalised again (filters-and-focal.md §5). A target whose weights leave the effective
sample size ``ESS/N = (Σw)² / (N·Σw²)`` under the floor is refused.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from curate.benchmarks import Benchmark
from curate.geometry import FOCAL_BIN_EDGES, focal_bin_index
from manifests.read import read_manifests

EDGES = FOCAL_BIN_EDGES
TARGETS = ("mix", "benchmarks", "uniform")
BALANCES = ("none", "source")


class FocalError(ValueError):
    pass


@dataclass
class Corpus:
    keys: np.ndarray
    sources: np.ndarray
    runs: np.ndarray  # index of the run each row came from
    shards: np.ndarray
    fx: np.ndarray
    width: np.ndarray
    height: np.ndarray
    invalid: list[dict] = field(default_factory=list)

    @property
    def fx_norm(self) -> np.ndarray:
        return self.fx / self.width


def load_corpus(runs: list[str]) -> Corpus:
    """Kept rows of the runs' manifests; rows with a missing or non-positive focal or size are set aside."""
    columns = ["key", "source", "status", "fx", "width", "height", "shard"]
    parts, invalid = [], []
    for run_index, run in enumerate(runs):
        table = read_manifests(run, columns=columns)
        table = table.filter(pc.equal(table["status"], "kept"))
        fx = pc.fill_null(table["fx"], -1.0)
        ok = pc.and_(pc.and_(pc.greater(fx, 0.0), pc.greater(pc.fill_null(table["width"], 0), 0)),
                     pc.greater(pc.fill_null(table["height"], 0), 0))
        ok = pc.and_(ok, pc.is_finite(fx))
        bad = table.filter(pc.invert(ok))
        invalid += [{"run": run, "key": k, "fx": f, "width": w} for k, f, w in
                    zip(bad["key"].to_pylist(), bad["fx"].to_pylist(), bad["width"].to_pylist(), strict=True)]
        good = table.filter(ok)
        parts.append((run_index, good))
    if not parts or sum(t.num_rows for _, t in parts) == 0:
        raise FocalError(f"no kept samples with a valid focal in {', '.join(runs)}")

    def cat(name, dtype=None):
        arrays = [t[name].to_numpy(zero_copy_only=False) for _, t in parts]
        return np.concatenate(arrays).astype(dtype) if dtype else np.concatenate(arrays)

    return Corpus(cat("key"), cat("source"), np.concatenate([np.full(t.num_rows, i) for i, t in parts]),
                  cat("shard"), cat("fx", np.float64), cat("width", np.float64), cat("height", np.float64), invalid)


# ------------------------------------------------------------------------------------------- distributions


def bin_of(fx_norm: np.ndarray) -> np.ndarray:
    """Bin index (0 … 39) of each fx / width; values outside [0.25, 4] go to the edge bins."""
    return focal_bin_index(fx_norm)


def histogram(bins: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Normalised mass per bin."""
    counts = np.bincount(bins, weights=weights, minlength=len(EDGES) - 1).astype(np.float64)
    return counts / max(counts.sum(), 1e-300)


def smooth(p: np.ndarray, sigma_bins: float = 1.0) -> np.ndarray:
    """Gaussian smoothing over bins (edges renormalised, so no mass leaves the range)."""
    offsets = np.arange(-3, 4)
    kernel = np.exp(-0.5 * (offsets / sigma_bins) ** 2)
    padded = np.convolve(p, kernel, mode="same")
    norm = np.convolve(np.ones_like(p), kernel, mode="same")
    out = padded / norm
    return out / out.sum()


def benchmark_distribution(benchmarks: list[Benchmark]) -> np.ndarray:
    """Equal-share mixture of the benchmarks' camera distributions, smoothed by one bin."""
    total = np.zeros(len(EDGES) - 1)
    for bench in benchmarks:
        for fx_norm, share in bench.cameras:
            total[bin_of(np.array([fx_norm]))[0]] += share / len(benchmarks)
    return smooth(total)


def target_distribution(p: np.ndarray, q_bench: np.ndarray, target: str, mix: float) -> np.ndarray:
    """The distribution to move toward: benchmarks, uniform over the corpus's span, or their mixture."""
    occupied = np.nonzero(p > 0)[0]
    uniform = np.zeros_like(p)
    uniform[occupied.min(): occupied.max() + 1] = 1.0
    uniform /= uniform.sum()
    lam = {"benchmarks": 1.0, "uniform": 0.0, "mix": mix}[target]
    return lam * q_bench + (1 - lam) * uniform


def weights_for(bins: np.ndarray, q: np.ndarray, clip: float, clip_low: float = 0.1) -> np.ndarray:
    """Per-sample weights ``q(b)/p(b)``, mean 1, clipped, mean 1 again."""
    p = histogram(bins)
    ratio = np.where(p > 0, q / np.maximum(p, 1e-300), 0.0)
    w = ratio[bins]
    w /= w.mean()
    w = np.clip(w, clip_low, clip)
    return w / w.mean()


def ess_fraction(w: np.ndarray) -> float:
    """Kish effective sample size over N."""
    return float(w.sum() ** 2 / (len(w) * np.square(w).sum()))


def total_variation(a: np.ndarray, b: np.ndarray) -> float:
    return float(0.5 * np.abs(a - b).sum())


def coverage_share(fx_norm: np.ndarray, weights: np.ndarray, bench: Benchmark, tolerance: float) -> float:
    """Share of training mass whose fx / width is within ±tolerance (relative) of the benchmark's cameras."""
    total = weights.sum()
    share = 0.0
    for value, part in bench.cameras:
        near = np.abs(fx_norm / value - 1.0) <= tolerance
        share += part * weights[near].sum() / total
    return float(share)


def density_ratio(p: np.ndarray, bench: Benchmark) -> float:
    """Training density in the benchmark's bins over the median density of the corpus's occupied bins."""
    occupied = p[p > 0]
    median = float(np.median(occupied)) if occupied.size else math.nan
    density = sum(part * p[bin_of(np.array([value]))[0]] for value, part in bench.cameras)
    return float(density / median) if median else math.nan


def render_plan(bins: np.ndarray, q: np.ndarray, ratio_threshold: float = 3.0) -> list[dict]:
    """Samples to add per under-covered bin (target share over current share > ``ratio_threshold``) so that each
    reaches its target share of the grown corpus.

    With S the under-covered bins, C_S their counts and Q_S their target mass, adding A = (Q_S·N − C_S)/(1 − Q_S)
    samples split as a_b = q_b·(N + A) − c_b brings every bin of S to exactly q_b. Growing the corpus dilutes the
    other bins, so S is widened until no other bin becomes under-covered."""
    n = len(bins)
    counts = np.bincount(bins, minlength=len(EDGES) - 1).astype(np.float64)
    under = np.zeros(len(q), bool)
    added = 0.0
    for _ in range(len(q)):
        share = counts / (n + added)
        newly = (q > 0) & ~under & ((share == 0) | (q > ratio_threshold * share))
        if not newly.any():
            break
        under |= newly
        mass = q[under].sum()
        if mass >= 1.0:
            break
        added = max(0.0, (mass * n - counts[under].sum()) / (1.0 - mass))
    plan = []
    for b in np.nonzero(under)[0]:
        needed = int(math.ceil(q[b] * (n + added) - counts[b]))
        if needed <= 0:
            continue
        lo, hi = EDGES[b], EDGES[b + 1]
        centre = math.sqrt(lo * hi)
        plan.append({
            "fx_norm": centre, "fx_norm_range": [float(lo), float(hi)],
            "hfov_deg": math.degrees(2 * math.atan(0.5 / centre)), "lens_mm_36mm_sensor": centre * 36.0,
            "have": int(counts[b]), "count": needed, "target_share": float(q[b]), "current_share": counts[b] / n,
        })
    return sorted(plan, key=lambda e: -e["count"])


def pixel_focal(fx: np.ndarray, width: np.ndarray, height: np.ndarray, resolution: tuple[int, int]) -> np.ndarray:
    """fx in pixels after resizing each image to cover the working W×H (then centre-cropping)."""
    w, h = resolution
    return fx * np.maximum(w / width, h / height)


def write_weights(runs: list[str], corpus: Corpus, weights: np.ndarray, bins: np.ndarray, ess: float) -> None:
    """``RUN/weights.parquet`` (key, source, weight, focal_bin) per run; per-bin and per-shard sums in its index.
    Runs may be local or fsspec URLs (the parquet is written locally, then published)."""
    from curate.store import Store

    for run_index, run in enumerate(runs):
        store = Store(run)
        mine = corpus.runs == run_index
        table = pa.table({"key": corpus.keys[mine], "source": corpus.sources[mine],
                          "weight": weights[mine], "focal_bin": bins[mine].astype(np.int32)})
        local = os.path.join(store.staging("weights"), "weights.parquet")
        pq.write_table(table, local, compression="zstd")
        store.publish(local, "weights.parquet")
        index = store.read_json("index.json")
        per_bin = np.bincount(bins[mine], weights=weights[mine], minlength=len(EDGES) - 1)
        per_shard: dict[str, float] = {}
        for shard, w in zip(corpus.shards[mine], weights[mine], strict=True):
            per_shard[shard] = per_shard.get(shard, 0.0) + float(w)
        for record in index["shards"]:
            record["weight_sum"] = per_shard.get(record["name"], 0.0)
        index["focal_weights"] = {
            "file": "weights.parquet", "quantity": "fx/width", "bin_edges": EDGES.tolist(),
            "weight_per_bin": per_bin.tolist(), "ess_frac": ess,
        }
        store.write_json("index.json", index)
