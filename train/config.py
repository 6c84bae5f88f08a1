"""Trainer configuration: built-in defaults < a TOML file < each ``--set key=value`` (dotted keys).

An unknown key, a value of the wrong type or a bad choice fails at once, naming the key and what is allowed.
``--set`` values are read as TOML (``max_steps=200``, ``model.tokens=[400,600]``, ``data.runs="a"``); a bare
word is a string, and for a list-valued key ``a,b`` is the list ``["a", "b"]``.
"""

from __future__ import annotations

import copy
import tomllib

from train.model import token_grid

LABEL_TERMS = ("global", "patch4", "patch16", "patch64", "normal", "edge", "mask")

DEFAULTS: dict = {
    "stage": 1,
    "seed": 0,
    "max_steps": 55000,
    "max_minutes": 0.0,           # stop (and checkpoint) after this much training time; 0 = no limit
    "log_every": 50,
    "ckpt_every": 5000,
    "init_from": "",              # Stage 2: the Stage-1 checkpoint whose model weights start this run
    "device": "auto",             # auto | cpu | cuda
    "precision": "auto",          # auto (bf16 autocast on CUDA, fp32 on CPU) | bf16 | fp32
    "data": {
        "runs": [],               # curate run directories or URLs
        "weights": [],            # mixing weights per group of `by` (empty: natural shares)
        "by": "run",              # run | source | focal (focal uses each run's weights.parquet)
        "batch_size": 8,
        "workers": 4,
        # The training image the model sees; at least as large as the token grid it is resized to (checked):
        # 960×720 holds 2500 tokens at 4:3 for 16-px (DINOv3) and 14-px (DINOv2) patches, within MoGe's area
        # range of 0.25–1 Mpx.
        "width": 960,
        "height": 720,
        "fov_scale": [0.6, 1.0],
        # The crop keeps the principal point at its centre (MoGe's crops keep it centred: the uv map the
        # decoder reads, the z-shift recovery and the ray field all take it there); true = anywhere.
        "random_crop_position": False,
        "aspect_jitter": [1.0, 1.0],  # ≠ 1 stretches one axis: fx ≠ fy, which MoGe never trains on
                                      # (its crops keep square pixels) and no image shows
        "colour": 0.2,
        "blur_prob": 0.1,
        "jpeg_prob": 0.1,
    },
    "model": {
        "encoder": "dinov3",      # dinov3 (the paper's: patch 16, RoPE, storage tokens) | dinov2 (MoGe's: patch 14)
        "size": "large",          # tiny | small | base | large (ViT-Ti/S/B/L; tiny has no official weights)
        "registers": 0,           # DINOv2 register tokens: 0, or 4 for the dinov2_vit*14_reg checkpoints
        "decoder": "",            # decoder widths by size name; empty = as the encoder
        "hidden_ratio": 2,        # residual blocks' hidden width / stage width (MoGe-1: 2)
        "pretrained": "",         # the official DINOv2 / DINOv3 state dict (.pth), loaded strictly by name
        "tokens": [1200, 2500],   # token budget drawn per step in this range (shared by all ranks)
        "low_token_steps": 50000,  # steps trained at the lowest token count first (MoGe's
                                   # low_resolution_training_steps); 0 = draw from the range from the start
        "eval_tokens": 2500,
        "delta_max": 0.1,         # bound on each tangent offset of the ray correction
        "scale": "field",         # field (pixel-wise ŝ, the paper) | global (one ŝ per image, the ablation)
        "recover_shift": True,    # Stage 2 calibrates the relative map after MoGe's z-shift recovery
    },
    "optim": {
        "lr_encoder": 1e-5,
        "lr_decoder": 1e-4,
        "lr_fields": 0.0,         # the Stage-2 scale and ray heads; 0 = lr_decoder
        "halve_every": 20000,     # both learning rates halve every this many steps
        "encoder_freeze_steps": 1000,  # the encoder's rate is 0 for this many steps (MoGe) …
        "encoder_ramp_steps": 1000,    # … then ramps linearly to full over this many
        "ema": 0.999,             # decay of the weights' exponential moving average (MoGe); 0 = off. Saved in
                                  # checkpoints; eval and a Stage-2 init_from use it
        "weight_decay": 0.01,
        "grad_clip": 1.0,
    },
    "loss": {
        "global_align_resolution": 48,
        "local_align_resolutions": [24, 12, 6],
        "local_patches": [16, 256, 4096],
        "local_min_points": 32,
        "local_density_offsets": 64,  # MoGe-2's anchor sampling ∝ 1/local density (K offsets); 0 = uniform
        "trunc": 1.0,
        "mask_positive": "finite",  # mask target 1 on finite depth, 0 on sky, no loss on unknown (MoGe's
                                    # "only_known"); not_sky: 1 wherever not sky (MoGe's default, unknown as 1)
        "align_anchors": 64,      # anchors tried per alignment (two rounds, see train.align); 0 = all (exact)
        "gamma_metric": 1.0,
        "gamma_scalefield": 0.2,
        "gamma_ray": 0.1,
        "gamma_delta": 0.05,
        # λ per label type (supplement, Stage-I table); missing terms are 0.
        "synthetic": {"global": 1.0, "patch4": 1.0, "patch16": 1.0, "patch64": 1.0, "normal": 0.1, "edge": 1.0,
                      "mask": 0.1},
        "sfm": {"global": 1.0, "patch4": 1.0, "patch16": 1.0, "patch64": 0.0, "normal": 0.1, "edge": 1.0,
                "mask": 0.1},
        "lidar": {"global": 1.0, "patch4": 1.0, "patch16": 0.0, "patch64": 0.0, "normal": 0.0, "edge": 0.0,
                  "mask": 0.0},
    },
}

CHOICES = {"stage": (1, 2), "device": ("auto", "cpu", "cuda"), "precision": ("auto", "bf16", "fp32"),
           "data.by": ("run", "source", "focal"), "model.size": ("tiny", "small", "base", "large"),
           "model.decoder": ("", "tiny", "small", "base", "large"), "model.encoder": ("dinov3", "dinov2"),
           "model.scale": ("field", "global"), "model.registers": (0, 4),
           "loss.mask_positive": ("finite", "not_sky")}
PATCH = {"dinov2": 14, "dinov3": 16}


class ConfigError(ValueError):
    pass


def flatten(tree: dict, prefix: str = "") -> dict:
    """Nested tables → dotted keys (as `curate.config.flatten`; the trainer may not import curate's config)."""
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def _check_type(key: str, value, default):
    if isinstance(default, bool) or isinstance(value, bool):
        ok = isinstance(value, bool) and isinstance(default, bool)
    elif isinstance(default, float):
        ok = isinstance(value, int | float)
        value = float(value) if ok else value
    elif isinstance(default, int):
        ok = isinstance(value, int)
    elif isinstance(default, list):
        ok = isinstance(value, list)
    else:
        ok = isinstance(value, type(default))
    if not ok:
        raise ConfigError(f"{key}={value!r}: expected {type(default).__name__} (default {default!r})")
    if key in CHOICES and value not in CHOICES[key]:
        raise ConfigError(f"{key}={value!r}: choose one of {', '.join(map(repr, CHOICES[key]))}")
    return value


def _set(tree: dict, key: str, value) -> None:
    known = flatten(DEFAULTS)
    if key not in known:
        raise ConfigError(f"unknown key {key!r}; allowed: {', '.join(sorted(known))}")
    node = tree
    *parents, leaf = key.split(".")
    for part in parents:
        node = node[part]
    node[leaf] = _check_type(key, value, known[key])


def parse_value(key: str, text: str):
    """A ``--set`` value: TOML if it parses, else a comma list for list keys, else the string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        default = flatten(DEFAULTS).get(key)
        if isinstance(default, list):
            return [part for part in text.split(",") if part]
        return text


def load(path: str | None = None, sets: list[str] = ()) -> dict:
    """The resolved configuration (a plain nested dict)."""
    cfg = copy.deepcopy(DEFAULTS)
    if path:
        with open(path, "rb") as f:
            for key, value in flatten(tomllib.load(f)).items():
                _set(cfg, key, value)
    for item in sets:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        _set(cfg, key.strip(), parse_value(key.strip(), text.strip()))
    check(cfg)
    return cfg


def check(cfg: dict) -> None:
    loss = cfg["loss"]
    if not (len(loss["local_align_resolutions"]) == len(loss["local_patches"]) == 3):
        raise ConfigError("loss.local_align_resolutions and loss.local_patches need 3 entries (levels 4, 16, 64)")
    tokens = cfg["model"]["tokens"]
    if len(tokens) != 2 or not 0 < tokens[0] <= tokens[1]:
        raise ConfigError(f"model.tokens={tokens!r}: expected [low, high] with 0 < low ≤ high")
    if cfg["stage"] == 2 and not cfg["init_from"]:
        raise ConfigError("stage=2 needs init_from (a Stage-1 checkpoint) to start from")
    if cfg["model"]["registers"] and cfg["model"]["encoder"] != "dinov2":
        raise ConfigError("model.registers is for model.encoder='dinov2' (DINOv3 has its storage tokens)")
    if not 0 <= cfg["optim"]["ema"] < 1:
        raise ConfigError(f"optim.ema={cfg['optim']['ema']!r}: expected a decay in [0, 1) (0 = off)")
    _check_image_holds_tokens(cfg)


def _check_image_holds_tokens(cfg: dict) -> None:
    """The training image must be at least the token grid's pixel size for the largest token count, so that the
    encoder never sees an up-sampled image (MoGe's images are 0.25–1 Mpx for 1200–2500 tokens)."""
    width, height = cfg["data"]["width"], cfg["data"]["height"]
    patch = PATCH[cfg["model"]["encoder"]]
    rows, cols = token_grid(cfg["model"]["tokens"][1], height, width)
    if rows * patch > height or cols * patch > width:
        raise ConfigError(f"data.width×data.height = {width}×{height} is smaller than the {rows}×{cols} token grid "
                          f"of model.tokens={cfg['model']['tokens'][1]} ({cols * patch}×{rows * patch} px with "
                          f"{patch}-px patches): enlarge the image or lower model.tokens")
