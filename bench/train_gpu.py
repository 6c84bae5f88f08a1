"""Both training stages for a few minutes on synthetic shards, then the eval JSON: the GPU check.

    python bench/train_gpu.py                         # ViT-S/16 (DINOv3), 3 + 2 minutes, bf16 with fp32 heads
    python bench/train_gpu.py --size large --stage1-minutes 5 --stage2-minutes 3 \
        --pretrained dinov3_vitl16_pretrain_lvd1689m-8aa4cbdd.pth     # the paper's encoder, its official weights
    python bench/train_gpu.py --encoder dinov2 --size large           # MoGe's DINOv2 ViT-L/14
    python bench/train_gpu.py --smoke                 # a tiny CPU run of the same script (minutes), to check it

Makes two synthetic runs with the real pipeline (training scenes, held-out scenes of another seed), trains
Stage 1 then Stage 2 from its checkpoint with `python -m train`, and prints for each stage: steps/s, samples/s,
the loader's share of step time (time waiting for the next batch / step time; should stay under 0.10), peak GPU
memory, and `python -m train.eval` on the held-out run at step 0 and at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def sh(*args: str) -> str:
    run = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True)
    if run.returncode:
        sys.exit(f"failed: {' '.join(args)}\n{run.stderr[-4000:]}")
    return run.stdout


def make_run(out: str, resolution: str, scenes: int, seed: int, workers: int) -> None:
    if not os.path.exists(os.path.join(out, "index.json")):
        sh("-m", "curate.cli", "run", "--source", "synthetic", "--out", out, "--workers", str(workers),
           "--set", f"synthetic.resolutions={resolution}", "--set", f"synthetic.scenes={scenes}",
           "--set", "synthetic.frames_per_scene=8", "--set", f"synthetic.seed={seed}")


def train(stage: int, out: str, sets: list[str]) -> dict:
    config = os.path.join(REPO, "train", "configs", f"stage{stage}.toml")
    began = time.time()
    summary = json.loads(sh("-m", "train", "--config", config, "--out", out,
                            *[x for s in sets for x in ("--set", s)]).strip().splitlines()[-1])
    summary["wall_s"] = round(time.time() - began, 1)
    return summary


def evaluate(checkpoint: str, run: str, limit: int, anchors: int) -> dict:
    return json.loads(sh("-m", "train.eval", "--checkpoint", checkpoint, "--runs", run, "--limit", str(limit),
                         "--anchors", str(anchors)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=os.path.join(REPO, "runs", "gpu-check"))
    parser.add_argument("--size", default="small", choices=("tiny", "small", "base", "large"))
    parser.add_argument("--encoder", default="dinov3", choices=("dinov3", "dinov2"))
    parser.add_argument("--registers", type=int, default=0, choices=(0, 4), help="DINOv2 register tokens")
    parser.add_argument("--pretrained", default="", help="the official encoder state dict (loaded strictly)")
    parser.add_argument("--stage1-minutes", type=float, default=3.0)
    parser.add_argument("--stage2-minutes", type=float, default=2.0)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 2))
    parser.add_argument("--smoke", action="store_true", help="tiny model, small images, CPU-sized")
    args = parser.parse_args()

    train_run, heldout = os.path.join(args.out, "data-train"), os.path.join(args.out, "data-heldout")
    if args.smoke:  # the README's CPU recipe
        resolution, scenes, width, height, tokens, size = "128x96", 24, 64, 48, "[12,12]", "tiny"
        extra = ["loss.global_align_resolution=16", "loss.local_align_resolutions=[8,6,4]",
                 "loss.local_patches=[4,16,32]", "loss.local_min_points=16", "loss.align_anchors=16",
                 "model.eval_tokens=12", "optim.encoder_freeze_steps=0", "optim.encoder_ramp_steps=0",
                 "optim.ema=0.99"]
        limit, anchors, batch = 8, 64, 4
    else:  # the configs' GPU settings: 960×720 crops (≥ the 2500-token grid), MoGe's warm-up, EMA and token schedule
        resolution, scenes, width, height, tokens, size = "1024x768", 240, 960, 720, "[1200,2500]", args.size
        extra, limit, anchors, batch = ["model.low_token_steps=0"], 64, 0, args.batch_size
    extra += [f"model.encoder={args.encoder}", f"model.registers={args.registers}"]
    pretrained = [f"model.pretrained={os.path.abspath(args.pretrained)}"] if args.pretrained else []
    began = time.time()
    make_run(train_run, resolution, scenes, 0, args.workers)
    make_run(heldout, resolution, max(8, scenes // 8), 99, args.workers)
    print(f"data: {time.time() - began:.0f} s", file=sys.stderr)

    common = [f"data.runs={train_run}", f"model.size={size}", f"data.width={width}", f"data.height={height}",
              f"data.batch_size={batch}", f"data.workers={args.workers}", f"model.tokens={tokens}",
              "max_steps=1000000", "log_every=20", "ckpt_every=1000000", *extra]
    s1, s2 = os.path.join(args.out, "stage1"), os.path.join(args.out, "stage2")
    report = {"device": "cuda" if not args.smoke else "cpu", "encoder": args.encoder, "size": size,
              "batch_size": batch, "precision": "bf16 autocast, fp32 heads" if not args.smoke else "fp32"}
    report["stage1"] = train(1, s1, [*common, *pretrained, f"max_minutes={args.stage1_minutes}",
                                     "optim.lr_encoder=1e-4", "optim.lr_decoder=5e-4"])
    report["stage2"] = train(2, s2, [*common, f"max_minutes={args.stage2_minutes}",
                                     f"init_from={os.path.join(s1, 'last.pt')}", "optim.lr_encoder=1e-5",
                                     "optim.lr_decoder=1e-4", "optim.lr_fields=1e-3"])
    report["eval"] = {"stage1_step0": evaluate(os.path.join(s1, "ckpt-0.pt"), heldout, limit, anchors),
                      "stage1_last": evaluate(os.path.join(s1, "last.pt"), heldout, limit, anchors),
                      "stage2_step0": evaluate(os.path.join(s2, "ckpt-0.pt"), heldout, limit, anchors),
                      "stage2_last": evaluate(os.path.join(s2, "last.pt"), heldout, limit, anchors)}
    for stage in ("stage1", "stage2"):
        share = report[stage]["loader_share"]
        report[stage]["loader_ok"] = share < 0.10
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
