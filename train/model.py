"""The two-stage model: ViT encoder → fused multi-scale features → light conv up-sampling decoder → heads.

- **Token budget and aspect** (MoGe): for N tokens and aspect a = W/H the encoder sees the image resized to
  (14·round(√(N/a)), 14·round(√(N·a))); the decoder gets the normalised view-plane uv map at every level, and
  the heads' outputs are resized back to the input's H×W.
- **Fusion**: the outputs of 4 evenly spaced blocks, each through its own 1×1 conv, summed element-wise.
- **Heads** on the shared decoder features: affine-invariant points (MoGe's ``exp`` remap: z = exp(ℓ), x = u′·z,
  y = v′·z), the validity mask (sigmoid), and for Stage 2 the pixel-wise scale field (ŝ = exp(·)) and the
  2-channel ray correction Δ. ``metric_points = ŝ · apply_delta_to_ray(points, Δ)``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from train.ops import uv_map
from train.vit import VisionTransformer, evenly_spaced_layers

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# name: (projection width, decoder widths); MoGe-1's decoder is (512, [256, 128, 64]).
DECODERS = {"tiny": (128, [96, 64, 32]), "small": (256, [192, 96, 48]), "base": (512, [256, 128, 64]),
            "large": (512, [256, 128, 64])}
HEADS = {"points": 3, "mask": 1, "scale": 1, "delta": 2}
STAGE2_HEADS = ("scale", "delta")


def token_grid(num_tokens: int, height: int, width: int) -> tuple[int, int]:
    """(rows, cols) of the token grid: round(√(N/a)), round(√(N·a)) for aspect a = W/H."""
    aspect = width / height
    return max(1, round(math.sqrt(num_tokens / aspect))), max(1, round(math.sqrt(num_tokens * aspect)))


def apply_delta_to_ray(points: torch.Tensor, delta: torch.Tensor, delta_max: float) -> torch.Tensor:
    """The supplement's ray-direction correction: range d = ‖p‖ kept, direction r moved in its tangent plane by
    δ_max·tanh(Δ) along b₁ = norm(a × r), b₂ = norm(r × b₁), with a = (0, 1, 0) unless |r·(0, 1, 0)| > 0.95,
    then a = (0, 0, 1). The direction turns by exactly atan(‖δ‖) ≤ atan(√2·δ_max). points …×3, delta …×2."""
    d = points.norm(dim=-1, keepdim=True)
    r = points / d.clamp_min(1e-12)
    y_axis = torch.tensor([0.0, 1.0, 0.0], dtype=r.dtype, device=r.device).expand_as(r)
    z_axis = torch.tensor([0.0, 0.0, 1.0], dtype=r.dtype, device=r.device).expand_as(r)
    axis = torch.where((r[..., 1:2].abs() > 0.95), z_axis, y_axis)
    b1 = F.normalize(torch.linalg.cross(axis, r, dim=-1), dim=-1)
    b2 = F.normalize(torch.linalg.cross(r, b1, dim=-1), dim=-1)
    offset = delta_max * torch.tanh(delta)
    moved = r + offset[..., :1] * b1 + offset[..., 1:] * b2
    return d * F.normalize(moved, dim=-1)


class ResidualBlock(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        groups = max(1, width // 16)
        self.body = nn.Sequential(nn.GroupNorm(groups, width), nn.ReLU(), nn.Conv2d(width, width, 3, padding=1,
                                  padding_mode="replicate"), nn.GroupNorm(groups, width), nn.ReLU(),
                                  nn.Conv2d(width, width, 3, padding=1, padding_mode="replicate"))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class UpStage(nn.Module):
    """[uv concat → 2× transposed conv → 3×3 conv → 2 residual blocks] (MoGe-1's decoder stage)."""

    def __init__(self, in_width: int, width: int) -> None:
        super().__init__()
        self.up = nn.ConvTranspose2d(in_width + 2, width, 2, stride=2)
        self.conv = nn.Conv2d(width, width, 3, padding=1, padding_mode="replicate")
        self.blocks = nn.Sequential(ResidualBlock(width), ResidualBlock(width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        uv = uv_map(*x.shape[-2:], device=x.device, dtype=x.dtype).expand(x.shape[0], -1, -1, -1)
        return self.blocks(self.conv(self.up(torch.cat([x, uv], dim=1))))


class Head(nn.Module):
    def __init__(self, width: int, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(width + 2, 32, 3, padding=1, padding_mode="replicate")
        self.out = nn.Conv2d(32, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(F.relu(self.conv(x)))


class GeometryModel(nn.Module):
    def __init__(self, size: str = "small", delta_max: float = 0.1, decoder: str = "") -> None:
        super().__init__()
        self.encoder = VisionTransformer(size)
        self.layers = evenly_spaced_layers(self.encoder.depth)
        proj, widths = DECODERS[decoder or size]
        self.project = nn.ModuleList(nn.Conv2d(self.encoder.embed_dim, proj, 1) for _ in self.layers)
        self.stages = nn.ModuleList(UpStage(a, b) for a, b in zip([proj, *widths[:-1]], widths, strict=True))
        self.heads = nn.ModuleDict({name: Head(widths[-1], ch) for name, ch in HEADS.items()})
        self.delta_max = delta_max
        for name in STAGE2_HEADS:  # Stage 2 starts as the identity: ŝ = 1, Δ = 0
            nn.init.zeros_(self.heads[name].out.weight)
            nn.init.zeros_(self.heads[name].out.bias)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def encoder_parameters(self):
        return self.encoder.parameters()

    def decoder_parameters(self):
        encoder = {id(p) for p in self.encoder.parameters()}
        return [p for p in self.parameters() if id(p) not in encoder]

    def stage2_parameters(self):
        return [p for name in STAGE2_HEADS for p in self.heads[name].parameters()]

    def forward(self, rgb: torch.Tensor, num_tokens: int) -> dict:
        """rgb B×3×H×W uint8 (or float in [0, 1]) → points B×H×W×3, mask B×H×W (probability), scale B×H×W,
        delta B×H×W×2 (raw), points_corrected and metric_points B×H×W×3."""
        b, _, h, w = rgb.shape
        image = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
        rows, cols = token_grid(num_tokens, h, w)
        patch = self.encoder.patch
        image = F.interpolate(image, size=(rows * patch, cols * patch), mode="bilinear", align_corners=False,
                              antialias=True)
        maps, _ = self.encoder.forward_features((image - self.mean) / self.std, self.layers)
        x = sum(proj(m) for proj, m in zip(self.project, maps, strict=True))
        for stage in self.stages:
            x = stage(x)
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
        x = torch.cat([x, uv_map(h, w, device=x.device, dtype=x.dtype).expand(b, -1, -1, -1)], dim=1)
        raw = {name: head(x).float().permute(0, 2, 3, 1) for name, head in self.heads.items()}
        z = torch.exp(raw["points"][..., 2:].clamp(max=30))
        points = torch.cat([raw["points"][..., :2] * z, z], dim=-1)
        corrected = apply_delta_to_ray(points, raw["delta"], self.delta_max)
        scale = torch.exp(raw["scale"][..., 0].clamp(-30, 30))
        return {"points": points, "mask": torch.sigmoid(raw["mask"][..., 0]), "scale": scale, "delta": raw["delta"],
                "points_corrected": corrected, "metric_points": scale[..., None] * corrected}
