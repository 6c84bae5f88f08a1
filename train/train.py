"""The training loop, top to bottom: config → (DDP) → stream → model → optimiser → steps → checkpoints.

    python -m train --config train/configs/stage1.toml --out DIR [--set key=value …]
    torchrun --nproc_per_node 8 -m train --config … --out DIR          # multi-GPU (DDP)

Writes ``DIR/ckpt-STEP.pt`` (step 0 too, then every ``ckpt_every``) and ``DIR/last.pt``, plus ``DIR/log.jsonl``.
Running the same command again resumes from ``DIR/last.pt`` exactly: model, optimiser, step and the stream's
next batch are restored, and every random draw is a function of (seed, step, rank), so a resumed run takes the
same steps an uninterrupted one would. Checkpoints hold tensors and plain data only
(``torch.load(weights_only=True)``). Stage 2 starts from a Stage-1 checkpoint's weights (``init_from``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.distributed as dist

from sharding.stream import StreamError
from train import config as config_module
from train.data import make_loader, make_stream, to_device
from train.losses import metric_losses, relative_losses, total_loss
from train.model import GeometryModel
from train.vit import PretrainedError

# Weights a Stage-1 checkpoint may lack or have in another form: the Stage-2 heads (``model.scale`` field/global).
STAGE2_PREFIXES = ("heads.scale.", "heads.delta.", "scale_mlp.")
# Keys that may differ when a run is resumed (how long and how it reports, not what it computes).
RESUMABLE_CHANGES = {"max_steps", "max_minutes", "log_every", "ckpt_every", "data.workers"}


# ---------------------------------------------------------------------------------------------- setup


def setup_distributed(cfg: dict) -> tuple[int, int, torch.device]:
    """(rank, world, device); under torchrun (WORLD_SIZE > 1) joins the process group (NCCL on CUDA, else gloo)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    use_cuda = cfg["device"] == "cuda" or (cfg["device"] == "auto" and torch.cuda.is_available())
    if use_cuda:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    else:
        device = torch.device("cpu")
    if world > 1:
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return rank, world, device


def build_model(cfg: dict) -> GeometryModel:
    """The model of ``cfg["model"]``; with ``model.pretrained`` its encoder loaded strictly from that file (a full
    report on stderr; `train.vit.PretrainedError` unless every encoder tensor loads)."""
    m = cfg["model"]
    model = GeometryModel(m["size"], m["delta_max"], m["decoder"], encoder=m["encoder"], registers=m["registers"],
                          hidden_ratio=m["hidden_ratio"], scale=m["scale"], recover_shift=m["recover_shift"])
    if m["pretrained"]:
        model.encoder.load_pretrained(m["pretrained"])
    return model


def inference_weights(state: dict) -> dict:
    """The weights a checkpoint is evaluated (and a Stage-2 run initialised) with: its EMA when it has one."""
    return state.get("ema") or state["model"]


def build_optimizer(model: GeometryModel, cfg: dict) -> torch.optim.AdamW:
    """AdamW with three groups: the encoder at ``lr_encoder``, the Stage-2 scale and ray heads at ``lr_fields``
    (default ``lr_decoder``), everything else at ``lr_decoder``. In Stage 1 the scale and ray heads are frozen
    (no loss reaches them)."""
    fields = model.stage2_parameters()
    if cfg["stage"] == 1:
        for p in fields:
            p.requires_grad_(False)
    optim = cfg["optim"]
    field_ids = {id(p) for p in fields}
    rates = {"encoder": optim["lr_encoder"], "decoder": optim["lr_decoder"],
             "fields": optim["lr_fields"] or optim["lr_decoder"]}
    members = {"encoder": list(model.encoder_parameters()),
               "decoder": [p for p in model.decoder_parameters() if id(p) not in field_ids], "fields": fields}
    groups = [{"params": [p for p in members[name] if p.requires_grad], "lr": rate, "base_lr": rate, "name": name}
              for name, rate in rates.items()]
    return torch.optim.AdamW([g for g in groups if g["params"]], weight_decay=optim["weight_decay"])


def learning_rate_factor(step: int, halve_every: int) -> float:
    """The paper's schedule: both learning rates halve every ``halve_every`` steps."""
    return 0.5 ** (step // halve_every) if halve_every > 0 else 1.0


def encoder_ramp(step: int, freeze: int, ramp: int) -> float:
    """MoGe's encoder warm-up (``configs/train/v1.json`` ``lr_lambda`` max(0, min(1, (step − 1000)/1000))): 0 for
    the first ``freeze`` steps (the new decoder learns on fixed features), then linear to 1 over ``ramp`` steps."""
    if step < freeze:
        return 0.0
    return 1.0 if ramp <= 0 else min(1.0, (step - freeze) / ramp)


def group_rates(cfg: dict, step: int) -> dict:
    """The learning-rate multiplier of each parameter group at this step."""
    optim = cfg["optim"]
    factor = learning_rate_factor(step, optim["halve_every"])
    return {"encoder": factor * encoder_ramp(step, optim["encoder_freeze_steps"], optim["encoder_ramp_steps"]),
            "decoder": factor, "fields": factor}


def tokens_for_step(cfg: dict, step: int) -> int:
    """The token budget of a step: the lowest of ``model.tokens`` for the first ``model.low_token_steps`` steps
    (MoGe's ``low_resolution_training_steps``), then drawn uniformly from the range by (seed, step), so that every
    rank draws the same."""
    low, high = cfg["model"]["tokens"]
    if step < cfg["model"]["low_token_steps"]:
        return low
    return int(np.random.default_rng([cfg["seed"], step, 11]).integers(low, high + 1))


class WeightAverage:
    """MoGe's EMA of the weights (``torch.optim.swa_utils.AveragedModel`` with 0.999·avg + 0.001·param): the
    first update copies the parameters, each later one moves the average by (1 − decay) towards them. Buffers
    are the model's own. `state_dict` is a full model state dict with the averaged parameters."""

    def __init__(self, model, decay: float) -> None:
        self.decay = decay
        self.names = [n for n, _ in model.named_parameters()]
        self.params = [p.detach().clone() for p in model.parameters()]
        self.updates = 0

    @torch.no_grad()
    def update(self, model) -> None:
        current = [p.detach() for p in model.parameters()]
        if self.updates == 0:
            torch._foreach_copy_(self.params, current)
        else:
            torch._foreach_lerp_(self.params, current, 1 - self.decay)
        self.updates += 1

    def state_dict(self, model) -> dict:
        state = model.state_dict()
        state.update({name: p.clone() for name, p in zip(self.names, self.params, strict=True)})
        return state

    def load(self, state: dict, updates: int) -> None:
        self.params = [state[name].to(p.device).clone() for name, p in zip(self.names, self.params, strict=True)]
        self.updates = updates


def autocast(cfg: dict, device: torch.device):
    precision = cfg["precision"]
    if precision == "bf16" or (precision == "auto" and device.type == "cuda"):
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


# ------------------------------------------------------------------------------------------ checkpoints


def save_checkpoint(path: str, model, optimizer, step: int, stream_state: dict, cfg: dict,
                    ema: WeightAverage | None = None) -> None:
    state = {"model": _unwrap(model).state_dict(), "optimizer": optimizer.state_dict(), "step": step,
             "stream": stream_state, "config": cfg, "stage": cfg["stage"]}
    if ema is not None:
        state["ema"] = ema.state_dict(_unwrap(model))
        state["ema_updates"] = ema.updates
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _unwrap(model):
    return model.module if hasattr(model, "module") else model


def _resume_differences(saved: dict, cfg: dict) -> list[str]:
    a, b = config_module.flatten(saved), config_module.flatten(cfg)
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in RESUMABLE_CHANGES)


# ------------------------------------------------------------------------------------------------ steps


def compute_loss(model, batch: dict, cfg: dict, step: int, rank: int, num_tokens: int):
    """The model under autocast (bf16 on CUDA), the losses in float32 outside it."""
    device = batch["rgb"].device
    with autocast(cfg, device):
        out = model(batch["rgb"], num_tokens, metric=cfg["stage"] == 2)
    generator = torch.Generator(device=device)
    generator.manual_seed(int(np.random.default_rng([cfg["seed"], step, rank, 13]).integers(2**62)))
    weights = {t: cfg["loss"][t] for t in ("synthetic", "sfm", "lidar")}
    terms = relative_losses(out, batch, weights, cfg["loss"], generator)
    gammas = None
    if cfg["stage"] == 2:
        terms.update(metric_losses(out, batch))
        gammas = {t: cfg["loss"][f"gamma_{t}"] for t in ("metric", "scalefield", "ray", "delta")}
    loss, logged = total_loss(terms, gammas)
    # Keep every trained head in the graph, so that DDP sees all gradients even for a batch whose label types
    # switch a term off (a LiDAR-only batch has no mask loss; one without metric samples no Stage-2 terms).
    loss = loss + 0.0 * out["mask"].sum()
    if cfg["stage"] == 2:
        loss = loss + 0.0 * (out["scale"].sum() + out["delta"].sum())
    return loss, logged


def train(cfg: dict, out_dir: str) -> dict:
    rank, world, device = setup_distributed(cfg)
    torch.manual_seed(cfg["seed"])
    os.makedirs(out_dir, exist_ok=True)
    last = os.path.join(out_dir, "last.pt")
    resumed = load_checkpoint(last) if os.path.exists(last) else None
    if resumed is not None:
        changed = _resume_differences(resumed["config"], cfg)
        if changed:
            raise config_module.ConfigError(f"{last} was trained with another config ({', '.join(changed)}); "
                                            f"use a new --out or the same config")

    model = build_model(cfg)
    if cfg["init_from"] and resumed is None:
        start = load_checkpoint(cfg["init_from"])
        missing, unexpected = model.load_state_dict(inference_weights(start), strict=False)
        if any(not name.startswith(STAGE2_PREFIXES) for name in [*missing, *unexpected]):
            raise config_module.ConfigError(f"init_from={cfg['init_from']} does not fit this model: missing "
                                            f"{missing}, unexpected {unexpected}")
        print(f"model weights from {cfg['init_from']} (stage {start['stage']}, step {start['step']}, "
              f"{'EMA' if start.get('ema') else 'raw'} weights)", file=sys.stderr)
    model.to(device)
    optimizer = build_optimizer(model, cfg)
    dataset = make_stream(cfg, rank, world)
    step = 0
    ema = WeightAverage(model, cfg["optim"]["ema"]) if cfg["optim"]["ema"] > 0 and rank == 0 else None
    if resumed is not None:
        model.load_state_dict(resumed["model"])
        optimizer.load_state_dict(resumed["optimizer"])
        step = resumed["step"]
        dataset.load_state_dict(resumed["stream"])
        if ema is not None:
            ema.load(resumed["ema"], resumed["ema_updates"])
        print(f"resuming {last} at step {step}", file=sys.stderr)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.index is not
                                                          None else None)
    is_main = rank == 0
    if is_main and step == 0:
        save_checkpoint(os.path.join(out_dir, "ckpt-0.pt"), model, optimizer, 0, dataset.state_dict(), cfg, ema)

    log = open(os.path.join(out_dir, "log.jsonl"), "a") if is_main else None
    stats = {"steps": 0, "samples": 0, "wait": 0.0, "time": 0.0, "skipped": 0}
    began = time.perf_counter()
    stream_state = dataset.state_dict()
    first_step = step
    model.train()
    loader = make_loader(dataset, cfg["data"]["workers"], device.type == "cuda")
    while step < cfg["max_steps"]:
        iterator = iter(loader)
        tick = time.perf_counter()
        for batch in iterator:
            fetched = time.perf_counter()
            batch = to_device(batch, device)
            rates = group_rates(cfg, step)
            for group in optimizer.param_groups:
                group["lr"] = group["base_lr"] * rates[group["name"]]
            loss, logged = compute_loss(model, batch, cfg, step, rank, tokens_for_step(cfg, step))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg["optim"]["grad_clip"])
            if torch.isfinite(norm):
                optimizer.step()
            else:  # counted and logged: a run whose every step is skipped has stopped learning
                stats["skipped"] += 1
            if ema is not None:
                ema.update(_unwrap(model))
            step += 1
            stream_state = dataset.state_after(batch["batch_index"])
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            done = time.perf_counter()
            if step > first_step + 1:  # the first step (start-up, allocator warm-up) is not timed
                stats["steps"] += 1
                stats["samples"] += len(batch["key"]) * world
                stats["wait"] += fetched - tick
                stats["time"] += done - tick
            tick = done
            if is_main and (step % cfg["log_every"] == 0 or step == cfg["max_steps"]):
                record = {"step": step, "loss": float(loss.detach()), **logged, "lr_decoder": rates["decoder"] *
                          cfg["optim"]["lr_decoder"], "lr_encoder": rates["encoder"] * cfg["optim"]["lr_encoder"],
                          "grad_norm": float(norm), **_rates(stats)}
                log.write(json.dumps(record) + "\n")
                log.flush()
                print(" ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in record.items()),
                      file=sys.stderr)
            out_of_time = _out_of_time(cfg, began, world, device)
            if is_main and (step % cfg["ckpt_every"] == 0 or step == cfg["max_steps"] or out_of_time):
                path = os.path.join(out_dir, f"ckpt-{step}.pt")
                save_checkpoint(path, model, optimizer, step, stream_state, cfg, ema)
                save_checkpoint(last, model, optimizer, step, stream_state, cfg, ema)
            if step >= cfg["max_steps"] or out_of_time:
                break
        else:  # the epoch ran out: the next one reshuffles
            dataset.set_epoch(dataset.stream.epoch + 1)
            stream_state = dataset.state_dict()
            continue
        break
    if is_main:
        save_checkpoint(last, model, optimizer, step, stream_state, cfg, ema)
        log.close()
    summary = {"step": step, **_rates(stats)}
    if device.type == "cuda":
        summary["peak_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    if world > 1:
        dist.destroy_process_group()
    return summary


def _out_of_time(cfg: dict, began: float, world: int, device: torch.device) -> bool:
    """Past ``max_minutes``: decided by rank 0's clock for every rank, so that all ranks stop at the same step."""
    if cfg["max_minutes"] <= 0:
        return False
    late = torch.tensor([time.perf_counter() - began > 60 * cfg["max_minutes"]], dtype=torch.int32, device=device)
    if world > 1:
        dist.broadcast(late, src=0)
    return bool(late.item())


def _rates(stats: dict) -> dict:
    t = max(stats["time"], 1e-9)
    return {"steps_per_s": stats["steps"] / t, "samples_per_s": stats["samples"] / t,
            "loader_share": stats["wait"] / t, "skipped_steps": stats["skipped"]}


# ---------------------------------------------------------------------------------------------- command


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", help="a TOML file (train/configs/stage1.toml, stage2.toml)")
    parser.add_argument("--out", required=True, help="output directory: checkpoints, log.jsonl")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key (repeatable), e.g. --set data.runs=RUN1,RUN2")
    args = parser.parse_args(argv)
    try:
        cfg = config_module.load(args.config, args.sets)
        if not cfg["data"]["runs"]:
            raise config_module.ConfigError("data.runs is empty: --set data.runs=RUN[,RUN…]")
        summary = train(cfg, args.out)
    except (config_module.ConfigError, StreamError, PretrainedError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else v)
                          for k, v in summary.items()}))
    return 0
