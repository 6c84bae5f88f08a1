"""A plain ViT encoder whose parameter names are timm's and DINOv2's (``patch_embed.proj``, ``cls_token``,
``pos_embed``, ``blocks.N.{norm1, attn.qkv, attn.proj, ls1.gamma, norm2, mlp.fc1, mlp.fc2, ls2.gamma}``,
``norm``), so their checkpoints load by name from a local file; no timm, no torchvision, no network.

Written here because timm needs torchvision, and PyPI's torchvision does not import beside the CPU torch this
project installs. The position embedding is kept at its trained grid and bicubically interpolated to each
input's token grid, as DINOv2 does, so any aspect and token budget works.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

# name: (embed dim, depth, heads); patch 14 and a 37×37 position grid (518 px) as DINOv2's.
SIZES = {"tiny": (192, 12, 3), "small": (384, 12, 6), "base": (768, 12, 12), "large": (1024, 24, 16)}
CHECKPOINT_PREFIXES = ("module.", "backbone.", "encoder.", "model.")


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(b, n, d))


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
    def __init__(self, dim: int, heads: int, layer_scale: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.ls1 = LayerScale(dim, layer_scale)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, 4 * dim)
        self.ls2 = LayerScale(dim, layer_scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class VisionTransformer(nn.Module):
    """ViT with a CLS token; `forward_features` returns the LayerNorm-ed outputs of chosen blocks."""

    def __init__(self, size: str = "small", patch: int = 14, pos_grid: int = 37, layer_scale: float = 1.0) -> None:
        super().__init__()
        if size not in SIZES:
            raise ValueError(f"model.size {size!r}: choose one of {', '.join(SIZES)}")
        dim, depth, heads = SIZES[size]
        self.embed_dim, self.patch = dim, patch
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, dim, patch, patch)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + pos_grid * pos_grid, dim))
        self.blocks = nn.ModuleList(Block(dim, heads, layer_scale) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        self.apply(_init_linear)

    @property
    def depth(self) -> int:
        return len(self.blocks)

    def interpolate_pos(self, rows: int, cols: int) -> torch.Tensor:
        cls, grid = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        side = int(math.isqrt(grid.shape[1]))
        if (rows, cols) == (side, side):
            return self.pos_embed
        grid = grid.reshape(1, side, side, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid.float(), size=(rows, cols), mode="bicubic", align_corners=False)
        return torch.cat([cls, grid.to(cls.dtype).permute(0, 2, 3, 1).reshape(1, rows * cols, -1)], dim=1)

    def forward_features(self, image: torch.Tensor, layers: list[int]) -> tuple[list[torch.Tensor], torch.Tensor]:
        """image B×3×(14·rows)×(14·cols), normalised → ([B×D×rows×cols per chosen block], CLS B×D of the last)."""
        b, _, h, w = image.shape
        rows, cols = h // self.patch, w // self.patch
        x = self.patch_embed.proj(image).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1) + self.interpolate_pos(rows, cols)
        maps, cls = [], None
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i in layers:
                y = self.norm(x)
                maps.append(y[:, 1:].transpose(1, 2).reshape(b, -1, rows, cols))
                cls = y[:, 0]
        return maps, cls

    def load_pretrained(self, path: str) -> dict:
        """Load a timm / DINOv2 state dict by parameter name (prefixes like ``module.`` stripped), resizing our
        position grid to the checkpoint's. Returns {"loaded", "missing", "unexpected"} name lists."""
        state = torch.load(path, map_location="cpu", weights_only=True)
        for key in ("model", "state_dict", "teacher"):
            if isinstance(state, dict) and key in state and isinstance(state[key], dict):
                state = state[key]
        cleaned = {}
        for name, value in state.items():
            for prefix in CHECKPOINT_PREFIXES:
                if name.startswith(prefix):
                    name = name[len(prefix):]
            cleaned[name] = value
        if "pos_embed" in cleaned and cleaned["pos_embed"].shape != self.pos_embed.shape:
            self.pos_embed = nn.Parameter(torch.zeros_like(cleaned["pos_embed"]))
        own = self.state_dict()
        usable = {k: v for k, v in cleaned.items() if k in own and own[k].shape == v.shape}
        self.load_state_dict(usable, strict=False)
        return {"loaded": sorted(usable), "missing": sorted(set(own) - set(usable)),
                "unexpected": sorted(set(cleaned) - set(usable))}


def evenly_spaced_layers(depth: int, count: int = 4) -> list[int]:
    """``count`` block indices ending at the last block: depth 24 → [5, 11, 17, 23] (MoGe-2's ViT-L)."""
    return [depth * (i + 1) // count - 1 for i in range(count)]


def _init_linear(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        nn.init.zeros_(module.bias)
