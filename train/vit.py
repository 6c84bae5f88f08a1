"""The ViT encoders, DINOv2 (patch 14, learned position embedding) and DINOv3 (patch 16, RoPE), written with
the official parameter names and shapes so that the official checkpoint files load by name from a local file
(no timm, no torchvision, no network; timm needs torchvision, which does not install beside the CPU torch this
project tests with).

**DINOv2** (facebookresearch/dinov2 ``dinov2/models/vision_transformer.py``, ``dinov2/hub/backbones.py``):
``patch_embed.proj``, ``cls_token``, ``pos_embed`` (1 + 37² entries: trained at 518 px), ``register_tokens`` for
the ``_reg`` models (4), ``blocks.N.{norm1, attn.qkv, attn.proj, ls1.gamma, norm2, mlp.fc1, mlp.fc2, ls2.gamma}``,
``norm``; LayerNorm ε = 1e-6, LayerScale. The position embedding is interpolated to each token grid exactly as
``interpolate_pos_encoding`` does it: bicubic with ``scale_factor = ((rows + 0.1)/M, (cols + 0.1)/M)``
(``interpolate_offset`` 0.1, no antialias) for the plain models, and ``size = (rows, cols)`` with antialias
(offset 0) for the register models; the registers are inserted after the CLS token once positions are added.

**DINOv3** (facebookresearch/dinov3 ``dinov3/models/vision_transformer.py``, ``dinov3/layers/*``, hub
``dinov3_vit{s,b,l}16``): ``patch_embed.proj``, ``cls_token``, ``storage_tokens`` (4), ``mask_token``-free
(see `IGNORED`), ``rope_embed.periods`` (a persistent buffer), ``blocks.N.{norm1, attn.qkv (+ bias_mask),
attn.proj, ls1.gamma, norm2, mlp.fc1, mlp.fc2, ls2.gamma}``, ``norm``; LayerNorm ε = 1e-5 ("layernormbf16"),
LayerScale initialised to 1e-5, the key bias masked out (``mask_k_bias``). Axial RoPE without learned weights:
periods = 100^(2i/(D_h/2)) for i < D_h/4, patch-centre coordinates normalised per axis to [−1, 1]
("separate"), angles 2π·coord/period as [rows' D_h/4 | cols' D_h/4] tiled twice, applied to the queries and keys
of the patch tokens only (x·cos + rotate_half(x)·sin, in float32 as the hub's ``pos_embed_rope_dtype="fp32"``).
The pre-training augmentations of the RoPE coordinates (shift / jitter / rescale) are not applied: this encoder
behaves as the official one in eval mode.

Both return the LayerNorm-ed patch tokens of chosen blocks as maps and the CLS token (``get_intermediate_layers``
with ``norm=True``, as MoGe reads them).
"""

from __future__ import annotations

import math
import sys

import torch
import torch.nn.functional as F
from torch import nn

# name: (embed dim, depth, heads). tiny is ours (no official weights), for CPU tests; the others are the
# official ViT-S/B/L of both families.
SIZES = {"tiny": (192, 12, 3), "small": (384, 12, 6), "base": (768, 12, 12), "large": (1024, 24, 16)}
FAMILIES = {
    # patch, LayerNorm ε, LayerScale init, storage tokens, RoPE, key-bias mask
    "dinov2": {"patch": 14, "eps": 1e-6, "layer_scale": 1.0, "storage": 0, "rope": False, "mask_k_bias": False},
    "dinov3": {"patch": 16, "eps": 1e-5, "layer_scale": 1e-5, "storage": 4, "rope": True, "mask_k_bias": True},
}
CHECKPOINT_PREFIXES = ("module.", "backbone.", "encoder.", "model.")
# Checkpoint tensors this encoder does not use, by design: the masked-token embedding of DINO's iBOT
# pre-training, and the SAT-493M ViT-L's local-crop CLS norm ("never used during eval", dinov3
# vision_transformer.py). Anything else a checkpoint has and we do not is an error.
IGNORED = ("mask_token", "local_cls_norm.weight", "local_cls_norm.bias")


class PretrainedError(ValueError):
    """A checkpoint that does not fill this encoder completely (or holds tensors it has no place for)."""


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, mask_k_bias: bool) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)
        if mask_k_bias:  # dinov3 LinearKMaskedBias: the key third of the qkv bias is multiplied by 0
            mask = torch.ones(dim * 3)
            mask[dim:2 * dim] = 0
            self.qkv.register_buffer("bias_mask", mask)

    def forward(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        b, n, d = x.shape
        bias = self.qkv.bias
        if hasattr(self.qkv, "bias_mask"):
            bias = bias * self.qkv.bias_mask.to(bias.dtype)
        qkv = F.linear(x, self.qkv.weight, bias)
        q, k, v = qkv.reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(b, n, d))


def apply_rope(x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """dinov3 ``SelfAttention.apply_rope`` on B×heads×N×D_h: the last len(sin) tokens (the patches) are rotated in
    the RoPE dtype (float32), the leading ones (CLS, storage) kept; the result in x's dtype."""
    sin, cos = rope
    prefix = x.shape[-2] - sin.shape[-2]
    head, patches = x[..., :prefix, :], x[..., prefix:, :].to(sin.dtype)
    half_a, half_b = patches.chunk(2, dim=-1)
    rotated = patches * cos + torch.cat([-half_b, half_a], dim=-1) * sin
    return torch.cat([head, rotated.to(x.dtype)], dim=-2)


class RopePositionEmbedding(nn.Module):
    """dinov3 ``RopePositionEmbedding`` with ``base`` = 100 and ``normalize_coords="separate"``."""

    def __init__(self, dim: int, heads: int, base: float = 100.0) -> None:
        super().__init__()
        head_dim = dim // heads
        if dim % (4 * heads):
            raise ValueError(f"RoPE needs embed dim {dim} divisible by 4 × heads {heads}")
        periods = base ** (2 * torch.arange(head_dim // 4, dtype=torch.float32, device="cpu") / (head_dim // 2))
        self.register_buffer("periods", periods)

    def forward(self, rows: int, cols: int) -> tuple[torch.Tensor, torch.Tensor]:
        dd = {"device": self.periods.device, "dtype": torch.float32}
        coords_h = torch.arange(0.5, rows, **dd) / rows
        coords_w = torch.arange(0.5, cols, **dd) / cols
        coords = torch.stack(torch.meshgrid(coords_h, coords_w, indexing="ij"), dim=-1).flatten(0, 1) * 2.0 - 1.0
        angles = 2 * math.pi * coords[:, :, None] / self.periods.float()[None, None, :]
        angles = angles.flatten(1, 2).tile(2)
        return torch.sin(angles), torch.cos(angles)


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, family: dict) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=family["eps"])
        self.attn = Attention(dim, heads, family["mask_k_bias"])
        self.ls1 = LayerScale(dim, family["layer_scale"])
        self.norm2 = nn.LayerNorm(dim, eps=family["eps"])
        self.mlp = Mlp(dim, 4 * dim)
        self.ls2 = LayerScale(dim, family["layer_scale"])

    def forward(self, x: torch.Tensor, rope=None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.mlp(self.norm2(x)))


class VisionTransformer(nn.Module):
    """``family`` dinov2 | dinov3, ``size`` tiny | small | base | large; ``registers`` (DINOv2 only: 0, or 4 for
    the ``_reg`` checkpoints). `forward_features` returns the LayerNorm-ed outputs of chosen blocks."""

    def __init__(self, size: str = "small", family: str = "dinov2", registers: int = 0, pos_grid: int = 37) -> None:
        super().__init__()
        if size not in SIZES:
            raise ValueError(f"model.size {size!r}: choose one of {', '.join(SIZES)}")
        if family not in FAMILIES:
            raise ValueError(f"model.encoder {family!r}: choose one of {', '.join(FAMILIES)}")
        spec = FAMILIES[family]
        if family == "dinov3" and registers:
            raise ValueError("model.registers is for DINOv2: DINOv3 always has its 4 storage tokens")
        dim, depth, heads = SIZES[size]
        self.family, self.embed_dim, self.patch = family, dim, spec["patch"]
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, dim, self.patch, self.patch)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.prefix_tokens = 1 + registers + spec["storage"]
        if spec["rope"]:
            self.storage_tokens = nn.Parameter(torch.zeros(1, spec["storage"], dim))
            self.rope_embed = RopePositionEmbedding(dim, heads)
        else:
            self.pos_embed = nn.Parameter(torch.zeros(1, 1 + pos_grid * pos_grid, dim))
            if registers:
                self.register_tokens = nn.Parameter(torch.zeros(1, registers, dim))
            # dinov2 hub: the _reg models interpolate with antialias and no offset, the others offset 0.1
            self.interpolate_offset, self.interpolate_antialias = (0.0, True) if registers else (0.1, False)
        self.blocks = nn.ModuleList(Block(dim, heads, spec) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=spec["eps"])
        self._init_weights()

    def _init_weights(self) -> None:
        if self.cls_token.is_meta:  # built on the meta device to read names and shapes: nothing to fill
            return
        if hasattr(self, "pos_embed"):
            nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6 if self.family == "dinov2" else 0.02)
        for name in ("register_tokens", "storage_tokens"):
            if hasattr(self, name):
                nn.init.normal_(getattr(self, name), std=1e-6 if self.family == "dinov2" else 0.02)
        self.apply(_init_linear)

    @property
    def depth(self) -> int:
        return len(self.blocks)

    def interpolate_pos(self, rows: int, cols: int, dtype: torch.dtype | None = None) -> torch.Tensor:
        """DINOv2's ``interpolate_pos_encoding`` for a rows × cols token grid (CLS entry first), in ``dtype``
        (default: the embedding's)."""
        dtype = dtype or self.pos_embed.dtype
        grid_size = self.pos_embed.shape[1] - 1
        side = math.isqrt(grid_size)
        if rows * cols == grid_size and rows == cols:
            return self.pos_embed.to(dtype)
        pos = self.pos_embed.float()
        grid = pos[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)
        offset = self.interpolate_offset
        if offset:
            sizing = {"scale_factor": ((rows + offset) / side, (cols + offset) / side)}
        else:
            sizing = {"size": (rows, cols)}
        grid = F.interpolate(grid, mode="bicubic", antialias=self.interpolate_antialias, **sizing)
        if grid.shape[-2:] != (rows, cols):
            raise RuntimeError(f"position grid interpolated to {tuple(grid.shape[-2:])}, wanted {(rows, cols)}")
        return torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, rows * cols, -1)], dim=1).to(dtype)

    def tokens(self, image: torch.Tensor) -> tuple[torch.Tensor, tuple | None]:
        """B×3×H×W → (B×(prefix + rows·cols)×D tokens, the RoPE sin/cos or None)."""
        b, _, h, w = image.shape
        rows, cols = h // self.patch, w // self.patch
        x = self.patch_embed.proj(image).flatten(2).transpose(1, 2)
        cls = self.cls_token.expand(b, -1, -1).to(x.dtype)
        if hasattr(self, "rope_embed"):
            storage = self.storage_tokens.expand(b, -1, -1).to(x.dtype)
            return torch.cat([cls, storage, x], dim=1), self.rope_embed(rows, cols)
        x = torch.cat([cls, x], dim=1) + self.interpolate_pos(rows, cols, x.dtype)
        if hasattr(self, "register_tokens"):
            x = torch.cat([x[:, :1], self.register_tokens.expand(b, -1, -1).to(x.dtype), x[:, 1:]], dim=1)
        return x, None

    def forward_features(self, image: torch.Tensor, layers: list[int]) -> tuple[list[torch.Tensor], torch.Tensor]:
        """image B×3×(p·rows)×(p·cols), normalised → ([B×D×rows×cols per chosen block], CLS B×D of the last)."""
        b, _, h, w = image.shape
        rows, cols = h // self.patch, w // self.patch
        x, rope = self.tokens(image)
        maps, cls = [], None
        for i, block in enumerate(self.blocks):
            x = block(x, rope)
            if i in layers:
                y = self.norm(x)
                maps.append(y[:, self.prefix_tokens:].transpose(1, 2).reshape(b, -1, rows, cols))
                cls = y[:, 0]
        return maps, cls

    def load_pretrained(self, path: str, report=None) -> dict:
        """Load an official DINOv2 / DINOv3 state dict by name (prefixes like ``module.`` stripped; the
        position grid takes the checkpoint's size). Every tensor of this encoder must come from the file with
        its shape, and every tensor of the file must have a place here (but `IGNORED`); otherwise
        `PretrainedError`, after the full report is printed to ``report`` (default stderr). Returns {"loaded",
        "missing", "unexpected", "mismatched", "ignored"} name lists."""
        state = _state_dict(torch.load(path, map_location="cpu", weights_only=True))
        if "pos_embed" in state and hasattr(self, "pos_embed") and state["pos_embed"].shape != self.pos_embed.shape:
            self.pos_embed = nn.Parameter(torch.zeros_like(state["pos_embed"], dtype=self.pos_embed.dtype))
        own = self.state_dict()
        result = {"loaded": sorted(k for k in state if k in own and own[k].shape == state[k].shape),
                  "missing": sorted(k for k in own if k not in state),
                  "mismatched": sorted(f"{k}: file {tuple(state[k].shape)}, encoder {tuple(own[k].shape)}"
                                       for k in state if k in own and own[k].shape != state[k].shape),
                  "ignored": sorted(k for k in state if k not in own and k in IGNORED),
                  "unexpected": sorted(k for k in state if k not in own and k not in IGNORED)}
        print(_load_report(path, self, result), file=report or sys.stderr)
        if result["missing"] or result["mismatched"] or result["unexpected"]:
            raise PretrainedError(f"{path} does not fit this {self.family} encoder: {len(result['missing'])} missing, "
                                  f"{len(result['mismatched'])} of another shape, {len(result['unexpected'])} "
                                  f"unexpected tensors (report above); check model.encoder, model.size and "
                                  f"model.registers")
        self.load_state_dict({k: state[k] for k in result["loaded"]}, strict=True)
        return result


def _state_dict(state: dict) -> dict:
    for key in ("model", "state_dict", "teacher"):
        if isinstance(state, dict) and key in state and isinstance(state[key], dict):
            state = state[key]
    cleaned = {}
    for name, value in state.items():
        for prefix in CHECKPOINT_PREFIXES:
            if name.startswith(prefix):
                name = name[len(prefix):]
        cleaned[name] = value
    return cleaned


def _load_report(path: str, encoder: VisionTransformer, result: dict) -> str:
    """Per part of the encoder (patch embedding, positions, tokens, each block, final norm): loaded or not; then
    every missing, mismatched, unexpected and ignored name."""
    own = encoder.state_dict()
    loaded = set(result["loaded"])
    parts = {"patch embedding": ["patch_embed."], "position": ["pos_embed", "rope_embed."],
             "tokens": ["cls_token", "register_tokens", "storage_tokens"], "final norm": ["norm."]}
    parts.update({f"block {i}": [f"blocks.{i}."] for i in range(encoder.depth)})
    lines = [f"pretrained {path}: {len(loaded)}/{len(own)} encoder tensors loaded"]
    for part, prefixes in parts.items():
        names = [k for k in own if any(k.startswith(p) for p in prefixes)]
        if names:
            done = sum(k in loaded for k in names)
            lines.append(f"  {part:<16} {'ok' if done == len(names) else 'INCOMPLETE'} ({done}/{len(names)})")
    for kind in ("missing", "mismatched", "unexpected", "ignored"):
        for name in result[kind]:
            lines.append(f"  {kind}: {name}")
    return "\n".join(lines)


def evenly_spaced_layers(depth: int, count: int = 4) -> list[int]:
    """``count`` block indices ending at the last block: depth 24 → [5, 11, 17, 23] (MoGe-2's ViT-L)."""
    return [depth * (i + 1) // count - 1 for i in range(count)]


def _init_linear(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        nn.init.zeros_(module.bias)
