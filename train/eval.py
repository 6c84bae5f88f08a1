"""Evaluate a checkpoint on the shards of any curate run(s) (one JSON object), or checkpoints on the zero-shot
benchmarks in MoGe's evaluation layout (the paper's Table 3, and a JSON file).

    python -m train.eval --checkpoint DIR/last.pt --runs RUN[,RUN…] [--limit N] [--tokens N]
    python -m train.eval --checkpoint A.pt[,B.pt…] --benchmarks DIR [--names a,b] [--out table.json]

Benchmarks: see `train.benchmarks` (layout, each benchmark's protocol, the table).

Metrics (MoGe's `compute_metrics`, on every valid GT pixel at the image's own resolution; alignments solved on
a 64×64 masked-nearest sample with weights 1/d):

- ``relative``: the predicted point map's depth, scale–shift aligned to the GT depth (anchor L1), then
  AbsRel = mean |d̂ − d| / d and δ1 = mean[max(d/d̂, d̂/d) < 1.25].
- ``metric`` (Stage-2 checkpoints, metric samples): the metric points' depth as it is, no alignment.
- ``ray`` (metric samples: elsewhere the map's shift and so its directions are free): the angle between each
  point's direction and the GT ray K⁻¹[u, v, 1], ``mae_deg`` (mean, degrees) and ``pct_3deg`` (share under 3°),
  of the metric points (Stage 2) or of the relative points as they are (Stage 1);
  ``ray_recovered`` (Stage 1): the same after MoGe's z-shift recovery (`train.ops.recover_focal_shift`);
  ``fov`` (metric samples): the horizontal field of view of the predicted map (MoGe's focal recovery on the
  metric points, or the relative ones in Stage 1) against the GT's, ``mae_deg`` and the signed ``deviation_deg``
  (MoGe's ``fov_x`` metric).

Each is the mean over samples (``null`` where no sample qualifies); ``--limit N`` takes N samples evenly
spaced over the runs' catalogue, each once.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np
import torch

from sharding.stream import Stream, StreamError
from sharding.torch_stream import collate
from train.align import align_depth_affine
from train.benchmarks import BenchmarkError, evaluate_benchmarks, format_table
from train.data import to_device
from train.ops import angle_between, gather_pixels, masked_nearest_pick, rays_from_intrinsics, recover_focal_shift
from train.train import build_model, inference_weights, load_checkpoint


def depth_metrics(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> tuple[float, float]:
    """(AbsRel, δ1) over valid pixels of one H×W map; a non-positive prediction counts as a δ1 failure."""
    p, g = pred[valid].double(), gt[valid].double()
    abs_rel = ((p - g).abs() / (g + 1e-6)).mean()
    ratio = torch.where(p > 0, torch.maximum(g / p.clamp_min(1e-12), p / g), torch.inf)
    return float(abs_rel), float((ratio < 1.25).double().mean())


def align_relative_depth(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, resolution: int = 64,
                         anchors: int = 0):
    """pred H×W aligned by (s, t) = anchor-L1 fit on the lr sample with weights 1/d (no truncation; every
    anchor unless ``anchors`` > 0, see `train.align`)."""
    index, lr_valid = masked_nearest_pick(valid[None], resolution)
    d_hat = gather_pixels(pred[None], index)[0]
    d = gather_pixels(torch.where(valid, gt, 0.0)[None], index)[0]
    w = lr_valid[0] / d.clamp_min(1e-6)
    scale, shift = align_depth_affine(d_hat.double(), d.double(), w.double(), anchors)
    return scale * pred.double() + shift


def ray_metrics(points: torch.Tensor, intrinsics: torch.Tensor, valid: torch.Tensor) -> tuple[float, float]:
    rays = rays_from_intrinsics(intrinsics[None].double(), *valid.shape)[0]
    angle = torch.rad2deg(angle_between(points.double(), rays))[valid]
    return float(angle.mean()), float((angle < 3.0).double().mean())


def load_model(checkpoint: str, device: str = "auto"):
    """(model in eval mode with the checkpoint's inference weights — its EMA when it has one —, its config,
    its stage)."""
    state = load_checkpoint(checkpoint)
    cfg = state["config"]
    model = build_model({**cfg, "model": {**cfg["model"], "pretrained": ""}})
    model.load_state_dict(inference_weights(state))
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                       ("cpu" if device == "auto" else device))
    return model.to(dev).eval(), cfg, state["stage"]


def score_sample(out: dict, batch: dict, stage2: bool, anchors: int = 0) -> dict:
    """The metrics of one evaluated sample (batch of 1): {"relative": (AbsRel, δ1)}, and for a metric sample
    "metric" (Stage 2), "ray" and, for Stage 1, "ray_recovered" (MaeDeg, Pct3°), and "fov" (|error|, error in
    degrees). A non-metric sample has none of these: its relative map's shift, and so its directions, are free."""
    valid, gt = batch["valid"][0], batch["depth"][0].float()
    scores = {"relative": depth_metrics(align_relative_depth(out["points"][0, ..., 2], gt, valid, anchors=anchors),
                                        gt, valid)}
    if not bool(batch["metric"][0]):
        return scores
    k = batch["intrinsics"][0]
    points = out["metric_points"] if stage2 else out["points"]
    focal, shift = recover_focal_shift(points, out["mask"] > 0.5)
    if stage2:
        scores["metric"] = depth_metrics(out["metric_points"][0, ..., 2], gt, valid)
    else:
        scores["ray_recovered"] = ray_metrics(points[0] + torch.stack([0 * shift, 0 * shift, shift], -1), k, valid)
    scores["ray"] = ray_metrics(points[0], k, valid)
    h, w = valid.shape
    fov = 2 * math.degrees(math.atan(w / (float(focal[0]) * math.hypot(w, h))))  # f is over the half diagonal
    error = fov - 2 * math.degrees(math.atan(w / (2 * float(k[0, 0]))))
    scores["fov"] = (abs(error), error)
    return scores


METRIC_NAMES = {"relative": ("abs_rel", "delta1"), "metric": ("abs_rel", "delta1"), "ray": ("mae_deg", "pct_3deg"),
                "ray_recovered": ("mae_deg", "pct_3deg"), "fov": ("mae_deg", "deviation_deg")}


def evaluate(checkpoint: str, runs: list[str], limit: int | None = None, tokens: int | None = None,
             device: str = "auto", anchors: int = 0) -> dict:
    model, cfg, stage = load_model(checkpoint, device)
    dev = next(model.parameters()).device
    stage2 = stage == 2
    stream = Stream(runs)  # read row by row: the training mix (data.by, data.weights) does not apply
    total = len(stream.catalogue)
    rows = np.unique(np.linspace(0, total - 1, min(limit or total, total)).round().astype(np.int64))
    sums = {name: [0.0, 0.0, 0] for name in METRIC_NAMES}
    with torch.no_grad():
        for row in rows:
            sample = stream.read_row(int(row))
            if sample is None:
                continue
            batch = to_device(collate([sample], 0), dev)
            if batch["valid"][0].sum() < 1:
                continue
            out = model(batch["rgb"], tokens or cfg["model"]["eval_tokens"], metric=stage2)
            for name, values in score_sample(out, batch, stage2, anchors).items():
                _add(sums[name], values)
    reported = ("relative", "metric", "ray", "fov") if stage2 else ("relative", "ray", "ray_recovered", "fov")
    result = {name: _mean(sums[name], METRIC_NAMES[name]) for name in reported}
    result["samples"] = sums["relative"][2]
    return result


def _add(acc: list, values: tuple[float, float]) -> None:
    acc[0] += values[0]
    acc[1] += values[1]
    acc[2] += 1


def _mean(acc: list, names: tuple[str, str]) -> dict:
    n = acc[2]
    return {names[0]: acc[0] / n if n else None, names[1]: acc[1] / n if n else None}


def checkpoint_predictor(checkpoint: str, device: str = "auto", tokens: int | None = None):
    """A `train.benchmarks` predictor: the checkpoint's model on a warped benchmark image → its relative depth (the
    affine-invariant map's z) and, for Stage 2, its metric depth."""
    model, cfg, stage = load_model(checkpoint, device)
    dev = next(model.parameters()).device
    budget = tokens or cfg["model"]["eval_tokens"]

    @torch.no_grad()
    def predict(sample: dict) -> dict:
        rgb = torch.from_numpy(sample["rgb"]).permute(2, 0, 1)[None].to(dev)
        out = model(rgb, budget, metric=stage == 2)
        return {"relative": out["points"][0, ..., 2].cpu().numpy(),
                "metric": out["metric_points"][0, ..., 2].cpu().numpy() if stage == 2 else None}

    return predict


def run_benchmarks(checkpoints: list[str], root: str, names: list[str] | None = None, out: str | None = None,
                   limit: int | None = None, device: str = "auto", tokens: int | None = None,
                   anchors: int = 0) -> dict:
    """Every benchmark under ``root`` for each checkpoint: prints the table, writes the JSON to ``out``."""
    names = names or checkpoints
    if len(names) != len(checkpoints):
        raise BenchmarkError(f"--names gives {len(names)} names for {len(checkpoints)} checkpoints")
    predictors = {name: checkpoint_predictor(path, device, tokens) for name, path in zip(names, checkpoints,
                                                                                        strict=True)}
    summary = evaluate_benchmarks(predictors, root, limit, anchors)
    print(format_table(summary))
    if out:
        with open(out, "w") as f:
            json.dump(summary, f, indent=1)
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.eval", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a checkpoint (with --benchmarks: comma-separated)")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--runs", help="comma-separated curate run directories or URLs")
    source.add_argument("--benchmarks", help="a folder of benchmarks in MoGe's evaluation layout (NYUv2/, KITTI/, …)")
    parser.add_argument("--names", help="with --benchmarks: the table's method names, one per checkpoint")
    parser.add_argument("--out", help="with --benchmarks: write the results as JSON here")
    parser.add_argument("--limit", type=int, default=None, help="evaluate at most N samples (per benchmark)")
    parser.add_argument("--tokens", type=int, default=None, help="token budget (default: the config's eval_tokens)")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--anchors", type=int, default=0, help="anchors tried by the relative alignment: 0 = all "
                        "(exact, as MoGe; O(n²) on 64×64 samples), N = two rounds of N (fast on a CPU)")
    args = parser.parse_args(argv)
    split = lambda text: [part for part in (text or "").split(",") if part]  # noqa: E731
    try:
        if args.benchmarks:
            run_benchmarks(split(args.checkpoint), args.benchmarks, split(args.names) or None, args.out,
                           args.limit, args.device, args.tokens, args.anchors)
            return 0
        result = evaluate(args.checkpoint, split(args.runs), args.limit, args.tokens, args.device, args.anchors)
    except (StreamError, BenchmarkError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
