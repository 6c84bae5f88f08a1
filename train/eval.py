"""Evaluate a checkpoint on the shards of any curate run(s); prints one JSON object.

    python -m train.eval --checkpoint DIR/last.pt --runs RUN[,RUN…] [--limit N] [--tokens N]

Metrics (MoGe's `compute_metrics`, on every valid GT pixel at the image's own resolution; alignments solved on
a 64×64 masked-nearest sample with weights 1/d):

- ``relative``: the predicted point map's depth, scale–shift aligned to the GT depth (anchor L1), then
  AbsRel = mean |d̂ − d| / d and δ1 = mean[max(d/d̂, d̂/d) < 1.25].
- ``metric`` (Stage-2 checkpoints, metric samples): the metric points' depth as it is, no alignment.
- ``ray`` (Stage-2 checkpoints): the angle between each metric point's direction and the GT ray K⁻¹[u, v, 1]:
  ``mae_deg`` (mean, degrees) and ``pct_3deg`` (share under 3°).

Each is the mean over samples (``null`` where no sample qualifies); ``--limit N`` takes N samples evenly
spaced over the runs' catalogue, each once.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from sharding.stream import Stream, StreamError
from sharding.torch_stream import collate
from train.align import align_depth_affine
from train.data import to_device
from train.ops import angle_between, gather_pixels, masked_nearest_pick, rays_from_intrinsics
from train.train import build_model, load_checkpoint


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


def evaluate(checkpoint: str, runs: list[str], limit: int | None = None, tokens: int | None = None,
             device: str = "auto", anchors: int = 0) -> dict:
    state = load_checkpoint(checkpoint)
    cfg = state["config"]
    model = build_model({**cfg, "model": {**cfg["model"], "pretrained": ""}})
    model.load_state_dict(state["model"])
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                       ("cpu" if device == "auto" else device))
    model.to(dev).eval()
    stage2 = state["stage"] == 2
    stream = Stream(runs)  # read row by row: the training mix (data.by, data.weights) does not apply
    total = len(stream.catalogue)
    rows = np.unique(np.linspace(0, total - 1, min(limit or total, total)).round().astype(np.int64))
    sums = {"relative": [0.0, 0.0, 0], "metric": [0.0, 0.0, 0], "ray": [0.0, 0.0, 0]}
    with torch.no_grad():
        for row in rows:
            sample = stream.read_row(int(row))
            if sample is None:
                continue
            batch = to_device(collate([sample], 0), dev)
            valid = batch["valid"][0]
            if valid.sum() < 1:
                continue
            out = model(batch["rgb"], tokens or cfg["model"]["eval_tokens"])
            gt = batch["depth"][0].float()
            relative = align_relative_depth(out["points"][0, ..., 2], gt, valid, anchors=anchors)
            _add(sums["relative"], depth_metrics(relative, gt, valid))
            if stage2:
                if bool(batch["metric"][0]):
                    _add(sums["metric"], depth_metrics(out["metric_points"][0, ..., 2], gt, valid))
                _add(sums["ray"], ray_metrics(out["metric_points"][0], batch["intrinsics"][0], valid))
    result = {"relative": _mean(sums["relative"], ("abs_rel", "delta1"))}
    if stage2:
        result["metric"] = _mean(sums["metric"], ("abs_rel", "delta1"))
        result["ray"] = _mean(sums["ray"], ("mae_deg", "pct_3deg"))
    result["samples"] = sums["relative"][2]
    return result


def _add(acc: list, values: tuple[float, float]) -> None:
    acc[0] += values[0]
    acc[1] += values[1]
    acc[2] += 1


def _mean(acc: list, names: tuple[str, str]) -> dict:
    n = acc[2]
    return {names[0]: acc[0] / n if n else None, names[1]: acc[1] / n if n else None}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.eval", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--runs", required=True, help="comma-separated curate run directories or URLs")
    parser.add_argument("--limit", type=int, default=None, help="evaluate at most N samples")
    parser.add_argument("--tokens", type=int, default=None, help="token budget (default: the config's eval_tokens)")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--anchors", type=int, default=0, help="anchors tried by the relative alignment: 0 = all "
                        "(exact, as MoGe; O(n²) on 64×64 samples), N = two rounds of N (fast on a CPU)")
    args = parser.parse_args(argv)
    try:
        result = evaluate(args.checkpoint, [r for r in args.runs.split(",") if r], args.limit, args.tokens,
                          args.device, args.anchors)
    except (StreamError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
