"""The zero-shot benchmark table: benchmarks in MoGe's evaluation layout, each with its protocol, scored as MoGe's
``compute_metrics`` scores depth, laid out as the paper's Table 3.

**Layout** (microsoft/MoGe ``docs/eval.md``, ``moge/test/dataloader.py``, ``moge/utils/io.py``): ``DIR/<benchmark>/``
holds ``.index.txt`` (one instance folder per line) and per instance ``image.jpg``, ``depth.png`` (16-bit, log-
encoded: 0 unknown, 65535 +∞, v ∈ 1…65534 ↦ near^(1−t)·far^t with t = (v − 1)/65533 and ``near``/``far`` PNG text
fields) and ``meta.json`` with ``intrinsics``, the 3×3 intrinsics normalised by the image size (fx/W, cx/W,
fy/H, cy/H). The folder names are the keys of `PROTOCOLS`.

**Protocol** (``configs/eval/all_benchmarks.json`` and ``EvalDataLoaderPipeline._process_instance``): each image is
warped to its benchmark's fixed W×H with square pixels and a centred principal point — the camera is turned so
that the image centre's ray becomes the optical axis, the view is cut to the largest centred rectangle of the
target aspect inside the turned image, the image is Lanczos-resized to the target pixel size and remapped
bilinearly, the depth resampled as ray distance by masked nearest resize and nearest remap; depth beyond
1000 × its 1st percentile is dropped; a benchmark with a ``depth_unit`` is metric. From the paper (supplement,
"Evaluation Protocol Details"): NYUv2 depth beyond 5 m is discarded (``max_depth``); Sintel is scored for relative
depth only (no metric scale).

**Metrics** (``moge/test/metrics.py``), on every valid pixel of the warped GT: AbsRel = mean |d̂ − d|/(d + 1e-6),
δ1 = mean[max(d/d̂, d̂/d) < 1.25]; ``metric``: the metric depth as predicted; ``relative``: the affine-invariant
depth scale- and shift-aligned (anchor L1, weights 1/d) on a 64×64 masked-nearest sample. Both as percentages in
the table, fractions in the JSON. Per benchmark the mean over samples; the average over benchmarks; the rank is
each method's rank per (benchmark, metric) column among the methods evaluated, averaged (the paper's "Rank").
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable

import cv2
import numpy as np
import torch
from PIL import Image

from curate.codecs import CodecError, decode_depth_moge
from train.align import align_depth_affine
from train.ops import gather_pixels, masked_nearest_pick

# Table 3's columns in its order; width × height, metric (depth_unit present) and extra cuts per benchmark.
PROTOCOLS = {
    "NYUv2": {"width": 640, "height": 480, "metric": True, "max_depth": 5.0},
    "KITTI": {"width": 750, "height": 375, "metric": True},
    "ETH3D": {"width": 2048, "height": 1365, "metric": True},
    "iBims-1": {"width": 640, "height": 480, "metric": True},
    "Sintel": {"width": 872, "height": 436, "metric": False},
    "DDAD": {"width": 1400, "height": 700, "metric": True},
    "DIODE": {"width": 1024, "height": 768, "metric": True},
    "HAMMER": {"width": 1664, "height": 832, "metric": True},
}
SPLIT = ".index.txt"
DROP_MAX_DEPTH = 1000.0  # EvalDataLoaderPipeline drop_max_depth: × the 1st percentile


class BenchmarkError(ValueError):
    pass


# ------------------------------------------------------------------------------------------------ reading


def read_depth_png(path: str) -> np.ndarray:
    """MoGe's ``read_depth``: float32 H×W, NaN where the code is 0, +inf where it is 65535 (`curate.codecs`)."""
    with open(path, "rb") as f:
        data = f.read()
    try:
        return decode_depth_moge(data)
    except CodecError as exc:
        raise BenchmarkError(f"{path}: {exc}") from None


def read_instance(folder: str) -> dict:
    """One instance of MoGe's layout: rgb uint8 H×W×3, depth float32 (NaN unknown, +inf sky), intrinsics 3×3
    normalised."""
    bgr = cv2.imread(os.path.join(folder, "image.jpg"), cv2.IMREAD_COLOR)
    if bgr is None:
        raise BenchmarkError(f"{folder}/image.jpg: not a readable image")
    with open(os.path.join(folder, "meta.json")) as f:
        intrinsics = np.array(json.load(f)["intrinsics"], dtype=np.float64)
    if intrinsics.shape != (3, 3):
        raise BenchmarkError(f"{folder}/meta.json: intrinsics must be 3×3, got {intrinsics.shape}")
    depth = read_depth_png(os.path.join(folder, "depth.png"))
    if depth.shape != bgr.shape[:2]:
        raise BenchmarkError(f"{folder}: depth {depth.shape} and image {bgr.shape[:2]} differ in size")
    return {"rgb": cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), "depth": depth, "intrinsics": intrinsics}


# ------------------------------------------------------------------------------------------------ protocol


def _uv_grid(height: int, width: int) -> np.ndarray:
    """utils3d ``uv_map``: H×W×2 pixel-centre coordinates in [0, 1] (u along the width)."""
    u = np.linspace(0.5 / width, 1 - 0.5 / width, width, dtype=np.float32)
    v = np.linspace(0.5 / height, 1 - 0.5 / height, height, dtype=np.float32)
    return np.stack(np.meshgrid(u, v, indexing="xy"), axis=-1)


def _unproject(uv: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """utils3d ``unproject_cv``: depth · K⁻¹[u, v, 1] for normalised uv and K."""
    homogeneous = np.concatenate([uv, np.ones((*uv.shape[:-1], 1), dtype=uv.dtype)], axis=-1)
    return (homogeneous * depth[..., None]) @ np.linalg.inv(intrinsics).T


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """utils3d ``rotation_matrix_from_vectors``: the rotation turning a onto b (Rodrigues, I + K + K²/(1 + c))."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def _line_intersection(p1, d1, p2, d2) -> np.ndarray:
    """utils3d ``ray_intersection`` in 2-D: the point p1 + s·d1 = p2 + t·d2 (regularised least squares)."""
    a = np.zeros((4, 4))
    a[:2, :2] = a[2:, :2] = np.eye(2)
    a[:2, 2], a[2:, 3] = -d1, -d2
    b = np.concatenate([p1, p2])
    x = np.linalg.solve(a.T @ a + 1e-12 * np.eye(4), a.T @ b)
    return x[:2]


def target_camera(intrinsics: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """MoGe's eval view: (R, K_target) — R turns the ray through the image centre onto the optical axis, K_target
    (normalised, square pixels, principal point at the centre) covers the largest centred rectangle of aspect
    width/height inside the turned image."""
    aspect = width / height
    raw_h, raw_v = abs(1.0 / intrinsics[0, 0]), abs(1.0 / intrinsics[1, 1])
    tgt_h = min(raw_h, raw_v * aspect)
    tgt_v = tgt_h / aspect
    direction = np.linalg.inv(intrinsics) @ np.array([0.5, 0.5, 1.0])
    rotation = _rotation_between(direction, np.array([0.0, 0.0, 1.0]))
    corners = np.array([[0, 0, 1], [0, 1, 1], [1, 1, 1], [1, 0, 1]], dtype=np.float64)
    corners = corners @ (np.linalg.inv(intrinsics).T @ rotation.T)
    corners = corners[:, :2] / corners[:, 2:3]
    warp_h, warp_v = raw_h, raw_v
    for i in range(4):
        edge_start, edge = corners[i - 1], corners[i] - corners[i - 1]
        points = np.stack([_line_intersection(np.zeros(2), np.array(diag), edge_start, edge)
                           for diag in ((aspect, 1.0), (aspect, -1.0))])
        warp_h, warp_v = min(warp_h, 2 * np.abs(points[:, 0]).min()), min(warp_v, 2 * np.abs(points[:, 1]).min())
    tgt_h, tgt_v = min(tgt_h, warp_h), min(tgt_v, warp_v)
    k = np.array([[1.0 / tgt_h, 0, 0.5], [0, 1.0 / tgt_v, 0.5], [0, 0, 1]])
    return rotation, k


def warp_to_protocol(sample: dict, protocol: dict) -> dict | None:
    """``EvalDataLoaderPipeline._process_instance`` for one instance: rgb uint8 and GT depth / valid mask at the
    protocol's W×H, K_target normalised. None when no valid pixel remains (MoGe marks it invalid)."""
    rgb, depth, intrinsics = sample["rgb"], sample["depth"], sample["intrinsics"]
    width, height = protocol["width"], protocol["height"]
    raw_height, raw_width = depth.shape
    mask = np.isfinite(depth)
    depth = np.nan_to_num(depth, nan=1, posinf=1, neginf=1)
    rotation, k_target = target_camera(intrinsics, width, height)
    raw_px_w, raw_px_h = abs(1.0 / intrinsics[0, 0]) / raw_width, abs(1.0 / intrinsics[1, 1]) / raw_height
    tgt_px_w, tgt_px_h = (1.0 / k_target[0, 0]) / width, (1.0 / k_target[1, 1]) / height
    rescaled_w, rescaled_h = int(raw_width * raw_px_w / tgt_px_w), int(raw_height * raw_px_h / tgt_px_h)
    image = np.array(Image.fromarray(rgb).resize((rescaled_w, rescaled_h), Image.Resampling.LANCZOS))
    index, valid = masked_nearest_pick(torch.from_numpy(mask)[None], (rescaled_h, rescaled_w))
    depth = torch.from_numpy(depth).reshape(-1)[index[0]].numpy().reshape(rescaled_h, rescaled_w)
    mask = valid[0].numpy().reshape(rescaled_h, rescaled_w)
    distance = np.linalg.norm(_unproject(_uv_grid(rescaled_h, rescaled_w), depth, intrinsics), axis=-1)
    transform = intrinsics @ np.linalg.inv(rotation) @ np.linalg.inv(k_target)
    uv_target = _uv_grid(height, width)
    homogeneous = np.concatenate([uv_target, np.ones((height, width, 1), dtype=np.float32)], -1) @ transform.T
    uv_source = homogeneous[..., :2] / (homogeneous[..., 2:] + 1e-12)
    pixel = (uv_source * np.array([rescaled_w, rescaled_h]) - 0.5).astype(np.float32)
    rgb_out = cv2.remap(image, pixel[..., 0], pixel[..., 1], cv2.INTER_LINEAR)
    distance = cv2.remap(distance.astype(np.float32), pixel[..., 0], pixel[..., 1], cv2.INTER_NEAREST)
    ray = np.linalg.norm(_unproject(uv_target, np.ones((height, width), np.float32), k_target), axis=-1)
    depth = distance / (ray + 1e-12)
    mask = cv2.remap(mask.astype(np.uint8), pixel[..., 0], pixel[..., 1], cv2.INTER_NEAREST) > 0
    if mask.any():
        mask &= depth <= np.nanquantile(np.where(mask, depth, np.nan), 0.01) * DROP_MAX_DEPTH
    if "max_depth" in protocol:
        mask &= depth <= protocol["max_depth"]
    if not mask.any():
        return None
    return {"rgb": rgb_out, "depth": np.where(mask, depth, 0.0).astype(np.float32), "valid": mask,
            "intrinsics": k_target}


def benchmark_samples(root: str, name: str, limit: int | None = None):
    """The instances of ``root/name`` (its ``.index.txt``), each warped to the benchmark's protocol; yields
    (instance path, sample or None when nothing valid remains)."""
    folder = os.path.join(root, name)
    with open(os.path.join(folder, SPLIT), encoding="utf-8") as f:
        entries = [line.strip() for line in f if line.strip()]
    if limit:
        entries = entries[:: max(1, math.ceil(len(entries) / limit))][:limit]
    for entry in entries:
        path = os.path.normpath(os.path.join(folder, entry))
        if not path.startswith(os.path.normpath(folder) + os.sep):
            raise BenchmarkError(f"{folder}/{SPLIT}: entry {entry!r} leaves the benchmark folder")
        yield entry, warp_to_protocol(read_instance(path), PROTOCOLS[name])


# ------------------------------------------------------------------------------------------------- metrics


def depth_scores(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict:
    """MoGe's ``rel_depth`` and ``delta1_depth`` over the valid pixels (fractions)."""
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(p > 0, np.maximum(g / p, p / g), np.inf)
    return {"abs_rel": float(np.mean(np.abs(p - g) / (g + 1e-6))), "delta1": float(np.mean(ratio < 1.25))}


def align_affine(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, anchors: int = 0) -> np.ndarray:
    """MoGe's ``depth_affine_invariant``: (s, t) by the anchor-L1 solver on the 64×64 masked-nearest sample with
    weights 1/d, applied to the whole map (``anchors``: see `train.align`; 0 = every anchor, exact)."""
    index, lr_valid = masked_nearest_pick(torch.from_numpy(valid)[None], 64)
    d_hat = gather_pixels(torch.from_numpy(pred).double()[None], index)[0]
    d = gather_pixels(torch.from_numpy(gt).double()[None], index)[0]
    w = lr_valid[0] / d.clamp_min(1e-6)
    scale, shift = align_depth_affine(d_hat, d, w.double(), anchors)
    return pred.astype(np.float64) * float(scale) + float(shift)


def score_benchmark(predict: Callable[[dict], dict], root: str, name: str, limit: int | None = None,
                    anchors: int = 0) -> dict:
    """``predict(sample) -> {"relative": H×W depth, "metric": H×W depth or absent}`` on every sample of a benchmark
    (the sample holds the warped "rgb" and, for oracles, the GT) → {"samples", "metric", "relative"} means."""
    protocol = PROTOCOLS[name]
    sums: dict = {"metric": [], "relative": []}
    for _, sample in benchmark_samples(root, name, limit):
        if sample is None:
            continue
        pred = predict(sample)
        gt, valid = sample["depth"], sample["valid"]
        sums["relative"].append(depth_scores(align_affine(pred["relative"], gt, valid, anchors), gt, valid))
        if protocol["metric"] and pred.get("metric") is not None:
            sums["metric"].append(depth_scores(pred["metric"], gt, valid))
    result = {"samples": len(sums["relative"])}
    for kind, scores in sums.items():
        result[kind] = {k: float(np.mean([s[k] for s in scores])) for k in ("abs_rel", "delta1")} if scores else None
    return result


def evaluate_benchmarks(predictors: dict[str, Callable[[dict], dict]], root: str, limit: int | None = None,
                        anchors: int = 0) -> dict:
    """Every benchmark of `PROTOCOLS` found under ``root``, for each named predictor → {method: {benchmark:
    scores}, "_benchmarks": the names found}; averages and ranks by `summarise`."""
    found = [name for name in PROTOCOLS if os.path.isfile(os.path.join(root, name, SPLIT))]
    if not found:
        raise BenchmarkError(f"no benchmark under {root}: expected folders {', '.join(PROTOCOLS)} with {SPLIT}")
    results = {method: {name: score_benchmark(predict, root, name, limit, anchors) for name in found}
               for method, predict in predictors.items()}
    return summarise(results)


def summarise(results: dict) -> dict:
    """Add to each method "average" {kind: {abs_rel, delta1}} over the benchmarks scored, and "rank" {kind:
    mean rank over the (benchmark, metric) columns} among the methods."""
    out = {method: {"benchmarks": scores} for method, scores in results.items()}
    for kind in ("metric", "relative"):
        columns = sorted({(b, m) for scores in results.values() for b, s in scores.items() if s.get(kind)
                          for m in ("abs_rel", "delta1")})
        for method, scores in results.items():
            scored = [s[kind] for s in scores.values() if s.get(kind)]
            out[method].setdefault("average", {})[kind] = {m: float(np.mean([s[m] for s in scored]))
                                                           for m in ("abs_rel", "delta1")} if scored else None
        for method in results:
            ranks = []
            for bench, metric in columns:
                values = {m: results[m][bench][kind][metric] for m in results if results[m][bench].get(kind)}
                if method in values:
                    better = sum((v < values[method]) if metric == "abs_rel" else (v > values[method])
                                 for v in values.values())
                    ranks.append(1 + better)
            out[method].setdefault("rank", {})[kind] = float(np.mean(ranks)) if ranks else None
    return out


def format_table(summary: dict) -> str:
    """The paper's Table 3: a metric and a relative block; per benchmark AbsRel↓ δ1↑ (in %), the average and the
    rank; "--" where a benchmark is absent or not scored under that block."""
    names = list(PROTOCOLS)
    method_width = max(12, *(len(m) for m in summary))
    head = f"{'Method':<{method_width}} | " + " | ".join(f"{n:^13}" for n in names) + f" | {'Average':^13} | Rank"
    sub = f"{'':<{method_width}} | " + " | ".join(f"{'AbsRel':>6} {'δ1':>6}" for _ in names) + \
        f" | {'AbsRel':>6} {'δ1':>6} |"
    lines = []
    for kind, title in (("metric", "Metric depth"), ("relative", "Relative depth")):
        lines += [title, head, sub, "-" * len(head)]
        for method, result in summary.items():
            cells = [_cell(result["benchmarks"].get(n, {}).get(kind)) for n in names]
            rank = result["rank"][kind]
            lines.append(f"{method:<{method_width}} | " + " | ".join(cells) +
                         f" | {_cell(result['average'][kind])} | {'--' if rank is None else f'{rank:.2f}'}")
        lines.append("")
    return "\n".join(lines)


def _cell(scores: dict | None) -> str:
    if not scores:
        return f"{'--':>6} {'--':>6}"
    return f"{100 * scores['abs_rel']:6.2f} {100 * scores['delta1']:6.2f}"
