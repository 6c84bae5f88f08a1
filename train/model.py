"""The two-stage model: ViT encoder → fused multi-scale features → light conv up-sampling decoder → heads.

- **Token budget and aspect** (MoGe): for N tokens and aspect a = W/H the encoder sees the image resized to
  (p·round(√(N/a)), p·round(√(N·a))) with p its patch (14 for DINOv2, 16 for DINOv3); the decoder gets the
  normalised view-plane uv map at every level, and the heads' outputs are resized back to the input's H×W.
- **Fusion**: the outputs of 4 evenly spaced blocks, each through its own 1×1 conv, summed element-wise.
- **Decoder** (MoGe-1, ``moge/model/v1.py`` with ``configs/train/v1.json``): 3 stages of [uv concat → 2×2
  transposed conv initialised as nearest-neighbour up-sampling (its 4 taps tied, as MoGe's ``_make_upsampler``)
  → 3×3 conv → 2 residual blocks of hidden width ``hidden_ratio`` × the stage width (2 in MoGe-1), GroupNorm].
- **Output path in float32**: the final resize, the uv map concatenated before the heads, the heads and the
  output remap run with autocast off, so bf16 training never rounds the point map that the losses supervise.
- **Heads** on the shared decoder features: affine-invariant points (MoGe's ``exp`` remap: z = exp(ℓ), x = u′·z,
  y = v′·z), the validity mask (sigmoid), and for Stage 2 the scale (``scale = "field"``: the paper's
  pixel-wise ŝ = exp(·) head; ``"global"``: one ŝ per image from the CLS token, MoGe-2's metric-scale MLP, the
  paper's "global scale" ablation) and the 2-channel ray correction Δ.
- **Stage 2** (``metric_points``): ``ŝ · apply_delta_to_ray(P̂ + (0, 0, t), Δ)``, where t is the z-shift that
  makes the relative map P̂ a pinhole camera's (MoGe's ``recover_focal_shift``, not differentiated; ``recover_shift
  = False`` uses P̂ itself). The relative map's shift is free under every relative loss, so its directions are
  off by an arbitrary amount; recovering it first, as MoGe's inference does, gives the ray correction and the
  scale field a camera-frame map to calibrate. Its scale is free too: the metric losses reach P̂'s shape and
  directions but not that scale (`fixed_gauge`, on P̂ before t is added), which ŝ carries alone.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from train.ops import recover_focal_shift, uv_map
from train.vit import VisionTransformer, evenly_spaced_layers

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# name: (projection width, decoder widths); MoGe-1's decoder is (512, [256, 128, 64]).
DECODERS = {"tiny": (128, [96, 64, 32]), "small": (256, [192, 96, 48]), "base": (512, [256, 128, 64]),
            "large": (512, [256, 128, 64])}
HEAD_CHANNELS = {"points": 3, "mask": 1, "scale": 1, "delta": 2}
SCALES = ("field", "global")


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


def fixed_gauge(points: torch.Tensor) -> torch.Tensor:
    """The relative map as it is, but with no gradient along its free global scale: P̂ / c · sg(c), c the mean
    depth of each map. The forward value is P̂ itself; a loss on ŝ·P̂ can still move P̂'s shape and directions,
    but not trade P̂'s scale against ŝ's — a direction no relative loss sees, along which P̂ and ŝ would otherwise
    drift together (measured: P̂ shrinking 6× while ŝ grew in 600 CPU steps, ŝ chasing a moving target).

    It gauges P̂ itself, before the recovered z-shift t is added: t is not differentiated but scales with P̂
    (P̂ → kP̂ gives t → kt), so P̂ + t only scales and no loss should see k. A gauge on P̂ + t leaves the
    gradient P̂ − (P̂ + t)·c_P̂ / c_{P̂+t} along k, non-zero wherever t ≠ 0: with it the global-scale ablation's
    relative map grew 90× (head rate 3e-3) to e^21-fold (3e-4) in 600 CPU steps, until ŝ sat at its clamp."""
    c = points[..., 2].mean((-2, -1)).abs().clamp_min(1e-12)[..., None, None, None]
    return points / c * c.detach()


class ResidualBlock(nn.Module):
    """MoGe-1's ``ResidualConvBlock``: GroupNorm(1) → ReLU → 3×3 conv to the hidden width → GroupNorm(hidden/32)
    → ReLU → 3×3 conv back, replicate padding, plus the identity."""

    def __init__(self, width: int, hidden_ratio: int = 2) -> None:
        super().__init__()
        hidden = hidden_ratio * width
        self.body = nn.Sequential(nn.GroupNorm(1, width), nn.ReLU(),
                                  nn.Conv2d(width, hidden, 3, padding=1, padding_mode="replicate"),
                                  nn.GroupNorm(max(1, hidden // 32), hidden), nn.ReLU(),
                                  nn.Conv2d(hidden, width, 3, padding=1, padding_mode="replicate"))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class UpStage(nn.Module):
    """[uv concat → 2× transposed conv → 3×3 conv → 2 residual blocks] (MoGe-1's decoder stage)."""

    def __init__(self, in_width: int, width: int, hidden_ratio: int = 2) -> None:
        super().__init__()
        self.up = nn.ConvTranspose2d(in_width + 2, width, 2, stride=2)
        with torch.no_grad():  # nearest-neighbour start: all four output taps of an input pixel equal
            self.up.weight[:] = self.up.weight[:, :, :1, :1].clone()
        self.conv = nn.Conv2d(width, width, 3, padding=1, padding_mode="replicate")
        self.blocks = nn.Sequential(ResidualBlock(width, hidden_ratio), ResidualBlock(width, hidden_ratio))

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
    def __init__(self, size: str = "small", delta_max: float = 0.1, decoder: str = "", encoder: str = "dinov3",
                 registers: int = 0, hidden_ratio: int = 2, scale: str = "field", recover_shift: bool = True) -> None:
        super().__init__()
        if scale not in SCALES:
            raise ValueError(f"model.scale {scale!r}: choose one of {', '.join(SCALES)}")
        self.encoder = VisionTransformer(size, encoder, registers)
        self.layers = evenly_spaced_layers(self.encoder.depth)
        proj, widths = DECODERS[decoder or size]
        self.project = nn.ModuleList(nn.Conv2d(self.encoder.embed_dim, proj, 1) for _ in self.layers)
        self.stages = nn.ModuleList(UpStage(a, b, hidden_ratio) for a, b in zip([proj, *widths[:-1]], widths,
                                                                               strict=True))
        names = [n for n in HEAD_CHANNELS if n != "scale" or scale == "field"]
        self.heads = nn.ModuleDict({name: Head(widths[-1], HEAD_CHANNELS[name]) for name in names})
        self.scale_mode, self.delta_max, self.recover_shift = scale, delta_max, recover_shift
        if scale == "global":  # MoGe-2's metric-scale head: MLP D → D → D → 1 on the CLS token
            dim = self.encoder.embed_dim
            self.scale_mlp = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU(),
                                           nn.Linear(dim, 1))
        for last in self._stage2_outputs():  # Stage 2 starts as the identity: ŝ = 1, Δ = 0
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def _stage2_outputs(self) -> list[nn.Module]:
        scale = self.heads["scale"].out if self.scale_mode == "field" else self.scale_mlp[-1]
        return [scale, self.heads["delta"].out]

    def encoder_parameters(self):
        return self.encoder.parameters()

    def decoder_parameters(self):
        encoder = {id(p) for p in self.encoder.parameters()}
        return [p for p in self.parameters() if id(p) not in encoder]

    def stage2_parameters(self):
        modules = [self.heads["delta"], self.heads["scale"] if self.scale_mode == "field" else self.scale_mlp]
        return [p for module in modules for p in module.parameters()]

    def forward(self, rgb: torch.Tensor, num_tokens: int, metric: bool = True) -> dict:
        """rgb B×3×H×W uint8 (or float in [0, 1]) → points B×H×W×3, mask B×H×W (probability), and with
        ``metric`` (Stage 2) also scale B×H×W, delta B×H×W×2 (raw), shift B (the recovered z-shift; 0 without
        ``recover_shift``), points_corrected and metric_points B×H×W×3. Every output is float32, whatever autocast
        the caller runs the model under."""
        b, _, h, w = rgb.shape
        image = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
        rows, cols = token_grid(num_tokens, h, w)
        patch = self.encoder.patch
        image = F.interpolate(image, size=(rows * patch, cols * patch), mode="bilinear", align_corners=False,
                              antialias=True)
        maps, cls = self.encoder.forward_features((image - self.mean) / self.std, self.layers)
        x = sum(proj(m) for proj, m in zip(self.project, maps, strict=True))
        for stage in self.stages:
            x = stage(x)
        with torch.autocast(device_type=x.device.type, enabled=False):
            return self._outputs(x.float(), cls.float(), h, w, metric)

    def _outputs(self, x: torch.Tensor, cls: torch.Tensor, h: int, w: int, metric: bool) -> dict:
        """The float32 output path: resize to H×W, uv concat, heads, remaps, Stage-2 composition."""
        b = x.shape[0]
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
        x = torch.cat([x, uv_map(h, w, device=x.device, dtype=torch.float32).expand(b, -1, -1, -1)], dim=1)
        names = self.heads if metric else ("points", "mask")
        raw = {name: self.heads[name](x).permute(0, 2, 3, 1) for name in names}
        z = torch.exp(raw["points"][..., 2:].clamp(max=30))
        points = torch.cat([raw["points"][..., :2] * z, z], dim=-1)
        mask = torch.sigmoid(raw["mask"][..., 0])
        if not metric:
            return {"points": points, "mask": mask}
        log_scale = raw["scale"][..., 0] if self.scale_mode == "field" else \
            self.scale_mlp(cls)[:, :, None].expand(b, h, w)
        scale = torch.exp(log_scale.clamp(-30, 30))
        shift = torch.zeros(b, device=x.device)
        if self.recover_shift:
            _, shift = recover_focal_shift(points, mask > 0.5)
        camera = fixed_gauge(points) + F.pad(shift[:, None, None, None], (2, 0)).expand_as(points)
        corrected = apply_delta_to_ray(camera, raw["delta"], self.delta_max)
        return {"points": points, "mask": mask, "scale": scale, "delta": raw["delta"], "shift": shift,
                "points_corrected": corrected, "metric_points": scale[..., None] * corrected}
