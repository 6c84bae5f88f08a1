"""Stage 2 calibrates: from one Stage-1 checkpoint, the paper's Stage 2 lowers held-out metric AbsRel and ray error,
its ablations go the paper's way, and focal diversity beats a narrow focal band on cameras outside the band.

    python bench/stage2_calibration.py                 # ≤ 20 minutes on 2 cores; prints the tables and PASS/FAIL
    python bench/stage2_calibration.py --out DIR       # keep the runs and checkpoints there (default: a temp dir)

Everything is the README's CPU recipe (ViT-Ti/16, 64×48 crops, its learning rates), on synthetic corpora made by
``curate run --source synthetic`` at 128×96, 4 frames per scene:

- ``train``: 40 scenes, hFOV 15°–120° (seed 0); ``heldout``: 10 scenes of seed 99;
- ``narrow``: the same 40 scenes and camera paths with hFOV 55°–65° only (the synthetic source draws the FOV
  first, so the scenes and poses are the same: the paper's matched Single-/Diverse-Focal sets);
  ``outside``: 5 + 5 held-out scenes at hFOV 15°–40° and 80°–120°, outside that band.

Runs: Stage 1 (300 steps), then from its checkpoint five Stage-2 runs of 600 steps, two at a time (one thread
each): ``full`` (the paper's: pixel scale field, ray correction δ_max = 0.1, on ``train``), ``no_ray`` (δ_max = 0),
``global`` (one scale per image, MoGe-2's head), ``no_shift`` (the relative map calibrated without recovering its
z-shift first, as the trainer did before) and ``narrow`` (``full`` on ``narrow``). Every figure is
``python -m train.eval`` (MoGe's metrics, EMA weights) on held-out data. Printed beside them: the floors that
a Stage 2 on this Stage-1 map cannot pass (the best FOV-blind camera, the best single scale), and whether the
Stage-1 map depends on its image at all (relative AbsRel on each sample's own image and on another's).

Targets: ``full`` lowers metric AbsRel by ≥ 25 % from its step 0, and ray MaeDeg by ≥ 25 % from its step 0 and
from the Stage-1 points' directions; ray correction on < off (ray MaeDeg); scale field < global scale (metric
AbsRel); diverse < narrow on ``outside`` (metric AbsRel, by ≥ 10 %).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

# The README's CPU recipe (train/README section "On a CPU").
CPU_RECIPE = ["model.size=tiny", "data.width=64", "data.height=48", "data.batch_size=4", "data.workers=0",
              "model.tokens=[12,12]", "model.eval_tokens=12", "loss.global_align_resolution=16",
              "loss.local_align_resolutions=[8,6,4]", "loss.local_patches=[4,16,32]", "loss.local_min_points=16",
              "loss.align_anchors=16", "optim.encoder_freeze_steps=0", "optim.encoder_ramp_steps=0", "optim.ema=0.99"]
STAGE1_RATES = ["optim.lr_encoder=3e-4", "optim.lr_decoder=1e-3"]
STAGE2_RATES = ["optim.lr_encoder=1e-4", "optim.lr_decoder=3e-4", "optim.lr_fields=3e-3"]
STAGE1_STEPS, STAGE2_STEPS = 300, 600
NARROW_BAND = (55.0, 65.0)
VARIANTS = {"full": [], "no_ray": ["model.delta_max=0.0"], "global": ["model.scale=global"],
            "no_shift": ["model.recover_shift=false"], "narrow": []}
ANCHORS = 64  # anchors tried by the evaluation's relative alignment (`python -m train.eval --anchors`)
ONE_THREAD = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": REPO}


def sh(*args: str, threads_env: dict | None = None) -> str:
    run = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True,
                         env=threads_env or {**os.environ, "PYTHONPATH": REPO})
    if run.returncode:
        sys.exit(f"failed: {' '.join(args)}\n{run.stderr[-4000:]}")
    return run.stdout


def make_run(out: str, scenes: int, seed: int, hfov: tuple[float, float]) -> str:
    if not os.path.exists(os.path.join(out, "index.json")):
        sh("-m", "curate.cli", "run", "--source", "synthetic", "--out", out, "--workers", "2",
           "--set", "synthetic.resolutions=128x96", "--set", f"synthetic.scenes={scenes}",
           "--set", "synthetic.frames_per_scene=4", "--set", f"synthetic.seed={seed}",
           "--set", f"synthetic.hfov_range=[{hfov[0]},{hfov[1]}]")
    return out


def train(stage: int, out: str, sets: list[str], env: dict | None = None) -> float:
    began = time.perf_counter()
    config = os.path.join(REPO, "train", "configs", f"stage{stage}.toml")
    if not os.path.exists(os.path.join(out, "last.pt")) or \
            json.loads(_last_line(os.path.join(out, "log.jsonl")) or "{}").get("step") != _steps(sets):
        sh("-m", "train", "--config", config, "--out", out, *[x for s in sets for x in ("--set", s)],
           threads_env=env)
    return time.perf_counter() - began


def _steps(sets: list[str]) -> int:
    return int(next(s.split("=")[1] for s in sets if s.startswith("max_steps=")))


def _last_line(path: str) -> str:
    if not os.path.exists(path):
        return ""
    lines = open(path).read().strip().splitlines()
    return lines[-1] if lines else ""


def evaluate(checkpoint: str, runs: list[str]) -> dict:
    return json.loads(sh("-m", "train.eval", "--checkpoint", checkpoint, "--runs", ",".join(runs),
                         "--anchors", str(ANCHORS), threads_env=ONE_THREAD))


def fov_blind_floor(runs: list[str]) -> tuple[float, float]:
    """(ray MaeDeg, hFOV) of the best camera that ignores the image: the pinhole with one horizontal FOV for every
    sample and a centred principal point, against each held-out sample's GT rays. A model that cannot see the
    field of view cannot do better."""
    import numpy as np

    from sharding.stream import Stream

    stream = Stream(runs)
    cameras = [(s["intrinsics"], s["depth"].shape) for s in map(stream.read_row, range(len(stream.catalogue))) if s]

    def error(fov: float) -> float:
        errors = []
        for k, (h, w) in cameras:
            v, u = np.mgrid[0:h, 0:w].astype(np.float64)
            f = (w / 2) / np.tan(np.radians(fov) / 2)
            a = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
            b = np.stack([(u - (w - 1) / 2) / f, (v - (h - 1) / 2) / f, np.ones_like(u)], -1)
            cos = (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
            errors.append(np.degrees(np.arccos(np.clip(cos, -1, 1))).mean())
        return float(np.mean(errors))

    return min((error(fov), fov) for fov in np.arange(20.0, 112.5, 2.5))


def scale_floors(checkpoint: str, runs: list[str]) -> tuple[float, float]:
    """Metric AbsRel of the Stage-1 map (its z after the z-shift recovery) scaled (a) by the one scale that suits
    all held-out samples best — what a model blind to each scene's size can reach — and (b) by each sample's own
    best scale (the 1/d-weighted median, AbsRel's optimum), what a perfect scale head would reach on this map."""
    import numpy as np
    import torch

    from sharding.stream import Stream
    from sharding.torch_stream import collate
    from train.data import to_device
    from train.eval import load_model
    from train.ops import recover_focal_shift

    model, cfg, _ = load_model(checkpoint, "cpu")
    stream = Stream(runs)
    pairs = []
    with torch.no_grad():
        for row in range(len(stream.catalogue)):
            batch = to_device(collate([stream.read_row(row)], 0), torch.device("cpu"))
            out = model(batch["rgb"], cfg["model"]["eval_tokens"], metric=False)
            _, shift = recover_focal_shift(out["points"], out["mask"] > 0.5)
            valid = batch["valid"][0]
            z = (out["points"][0, ..., 2] + shift[0])[valid].double().numpy()
            pairs.append((z, batch["depth"][0][valid].double().numpy()))

    def abs_rel(scales):
        return float(np.mean([np.mean(np.abs(s * z - d) / d) for s, (z, d) in zip(scales, pairs, strict=True)]))

    def best(ratios, weights):  # argmin_s Σ w·|s − r| (AbsRel for s·z vs d: r = d/z, w = z/d)
        order = np.argsort(ratios)
        cum = np.cumsum(weights[order])
        return ratios[order][np.searchsorted(cum, cum[-1] / 2)]

    own = [best(d / z, z / d) for z, d in pairs]
    ratios, weights = np.concatenate([d / z for z, d in pairs]), np.concatenate([z / d / len(z) for z, d in pairs])
    one = best(ratios, weights)
    return abs_rel([one] * len(pairs)), abs_rel(own)


def swapped_image_abs_rel(checkpoint: str, runs: list[str]) -> float:
    """Held-out relative AbsRel of a Stage-1 checkpoint against each sample's GT, predicted from the image of the
    sample half the set away (another scene, often another kind), aligned as ``python -m train.eval`` aligns.
    Equal to the Stage-1 evaluation's own-image figure means the map ignores the image: then no Stage 2 can tell
    one scene's size or field of view from another's, and its floors are the single-scale and FOV-blind rows."""
    import torch

    from sharding.stream import Stream
    from sharding.torch_stream import collate
    from train.data import to_device
    from train.eval import align_relative_depth, depth_metrics, load_model

    model, cfg, _ = load_model(checkpoint, "cpu")
    stream = Stream(runs)
    batches = [to_device(collate([s], 0), torch.device("cpu"))
               for s in map(stream.read_row, range(len(stream.catalogue))) if s]
    n, scores = len(batches), []
    with torch.no_grad():
        for i, batch in enumerate(batches):
            other = batches[(i + n // 2) % n]["rgb"]
            z = model(other, cfg["model"]["eval_tokens"], metric=False)["points"][0, ..., 2]
            valid, gt = batch["valid"][0], batch["depth"][0].float()
            scores.append(depth_metrics(align_relative_depth(z, gt, valid, anchors=ANCHORS), gt, valid)[0])
    return sum(scores) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="", help="keep runs and checkpoints here (default: a temporary folder)")
    args = parser.parse_args()
    root = args.out or tempfile.mkdtemp(prefix="stage2-calibration-")
    began = time.perf_counter()
    data = {"train": make_run(os.path.join(root, "train"), 40, 0, (15.0, 120.0)),
            "heldout": make_run(os.path.join(root, "heldout"), 10, 99, (15.0, 120.0)),
            "narrow": make_run(os.path.join(root, "narrow"), 40, 0, NARROW_BAND),
            "outside": [make_run(os.path.join(root, "outside-wide"), 5, 97, (15.0, 40.0)),
                        make_run(os.path.join(root, "outside-tele"), 5, 98, (80.0, 120.0))]}
    data_s = time.perf_counter() - began

    s1 = os.path.join(root, "stage1")
    s1_s = train(1, s1, [*CPU_RECIPE, *STAGE1_RATES, f"data.runs={data['train']}", f"max_steps={STAGE1_STEPS}",
                         f"ckpt_every={STAGE1_STEPS}", "log_every=100"])
    init = os.path.join(s1, "last.pt")

    def stage2(name: str) -> float:
        corpus = data["narrow"] if name == "narrow" else data["train"]
        return train(2, os.path.join(root, f"stage2-{name}"),
                     [*CPU_RECIPE, *STAGE2_RATES, *VARIANTS[name], f"data.runs={corpus}", f"init_from={init}",
                      f"max_steps={STAGE2_STEPS}", f"ckpt_every={STAGE2_STEPS}", "log_every=100"], ONE_THREAD)

    with ThreadPoolExecutor(2) as pool:  # two runs at a time, one thread each: 2 cores
        s2_s = dict(zip(VARIANTS, pool.map(stage2, VARIANTS), strict=True))
        jobs = {"stage1": (init, [data["heldout"]])}
        for name in VARIANTS:
            held = data["outside"] if name == "narrow" else [data["heldout"]]
            jobs[f"{name}@0"] = (os.path.join(root, f"stage2-{name}", "ckpt-0.pt"), held)
            jobs[name] = (os.path.join(root, f"stage2-{name}", "last.pt"), held)
        jobs["full@outside"] = (os.path.join(root, "stage2-full", "last.pt"), data["outside"])
        scores = dict(zip(jobs, pool.map(lambda job: evaluate(*job), jobs.values()), strict=True))
    scores["fov_blind_floor"] = fov_blind_floor([data["heldout"]])
    scores["scale_floors"] = scale_floors(init, [data["heldout"]])
    scores["swapped_image_abs_rel"] = swapped_image_abs_rel(init, [data["heldout"]])
    total_s = time.perf_counter() - began
    report(scores, {"data": data_s, "stage1": s1_s, **{f"stage2 {k}": v for k, v in s2_s.items()},
                    "total": total_s})


def report(scores: dict, seconds: dict) -> None:
    def metric(name):
        return scores[name]["metric"]["abs_rel"]

    def ray(name):
        return scores[name]["ray"]["mae_deg"]

    print("held-out (10 scenes, hFOV 15°–120°)          metric AbsRel   metric δ1   ray MaeDeg   ray Pct3°   hFOV err")
    s1 = scores["stage1"]
    print(f"  Stage 1, relative points as they are        {'':>13} {'':>11} {s1['ray']['mae_deg']:10.2f}° "
          f"{100 * s1['ray']['pct_3deg']:9.1f}% {s1['fov']['mae_deg']:9.1f}°")
    print(f"  Stage 1, after the z-shift recovery         {'':>13} {'':>11} {s1['ray_recovered']['mae_deg']:10.2f}° "
          f"{100 * s1['ray_recovered']['pct_3deg']:9.1f}%")
    floor, fov = scores["fov_blind_floor"]
    print(f"  any FOV-blind camera (best: hFOV {fov:.1f}°)     {'':>13} {'':>11} {floor:10.2f}°")
    print(f"  Stage 1, relative AbsRel on its own image   {s1['relative']['abs_rel']:13.3f}   on another sample's "
          f"image: {scores['swapped_image_abs_rel']:.3f} (equal: the map ignores the image)")
    blind, own = scores["scale_floors"]
    print(f"  Stage-1 map × the best single scale         {blind:13.3f}   (blind to each scene's size)")
    print(f"  Stage-1 map × each image's best scale       {own:13.3f}   (a perfect scale head)")
    rows = [("full@0", "Stage 2 step 0 (ŝ = 1, Δ = 0)"), ("full", "Stage 2 (field + ray), 600 steps"),
            ("no_ray", "  ablation: ray correction off"), ("global", "  ablation: one global scale"),
            ("no_shift@0", "Stage 2 without shift recovery, step 0"), ("no_shift", "  … 600 steps")]
    for key, label in rows:
        s = scores[key]
        print(f"  {label:<42} {s['metric']['abs_rel']:13.3f} {100 * s['metric']['delta1']:10.1f}% "
              f"{s['ray']['mae_deg']:10.2f}° {100 * s['ray']['pct_3deg']:9.1f}% {s['fov']['mae_deg']:9.1f}°")
    print(f"\nfocal band (held-out cameras at hFOV 15°–40° and 80°–120°, outside {NARROW_BAND[0]:.0f}°–"
          f"{NARROW_BAND[1]:.0f}°)   metric AbsRel   metric δ1")
    for key, label in (("narrow@0", "step 0"), ("narrow", f"Stage 2 on the narrow band ({NARROW_BAND[0]:.0f}°–"
                                                         f"{NARROW_BAND[1]:.0f}°)"),
                       ("full@outside", "Stage 2 on the same scenes, hFOV 15°–120°")):
        s = scores[key]
        print(f"  {label:<52} {s['metric']['abs_rel']:13.3f} {100 * s['metric']['delta1']:10.1f}%")

    checks = [
        ("metric AbsRel −25 % vs Stage-2 step 0", metric("full") <= 0.75 * metric("full@0"),
         f"{metric('full'):.3f} vs {metric('full@0'):.3f} ({metric('full') / metric('full@0') - 1:+.0%})"),
        ("ray MaeDeg −25 % vs Stage-2 step 0", ray("full") <= 0.75 * ray("full@0"),
         f"{ray('full'):.2f}° vs {ray('full@0'):.2f}° ({ray('full') / ray('full@0') - 1:+.0%})"),
        ("ray MaeDeg −25 % vs the Stage-1 points", ray("full") <= 0.75 * ray("stage1"),
         f"{ray('full'):.2f}° vs {ray('stage1'):.2f}° ({ray('full') / ray('stage1') - 1:+.0%})"),
        ("ablation: ray correction lowers the ray error", ray("full") < ray("no_ray"),
         f"{ray('full'):.2f}° on vs {ray('no_ray'):.2f}° off"),
        ("ablation: scale field beats one global scale", metric("full") < metric("global"),
         f"{metric('full'):.3f} field vs {metric('global'):.3f} global"),
        ("focal diversity beats the narrow band outside it (−10 %)", metric("full@outside") <= 0.9 * metric("narrow"),
         f"{metric('full@outside'):.3f} diverse vs {metric('narrow'):.3f} narrow"),
    ]
    print()
    for name, ok, figures in checks:
        print(f"{'PASS' if ok else 'FAIL'}  {name}: {figures}")
    timing = ", ".join(f"{k} {v:.0f} s" for k, v in seconds.items())
    within = seconds["total"] <= 20 * 60
    print(f"{'PASS' if within else 'FAIL'}  wall time ≤ 20 min on 2 cores: {timing}")
    print(json.dumps({"scores": scores, "seconds": seconds}))


if __name__ == "__main__":
    main()
