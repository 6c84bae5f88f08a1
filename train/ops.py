"""Torch geometry for the trainer, in the conventions of `curate.sample` and `curate.geometry`.

- Pixel (row i, column j) has its centre at u = j, v = i; camera axes x right, y down, z forward.
- Points are B×H×W×3 camera-frame coordinates; depth is planar z; a GT pixel is valid where its depth is finite.
- Angles are radians unless a name says ``deg``.
"""

from __future__ import annotations

import math

import torch


def rays_from_intrinsics(intrinsics: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """B×H×W×3 rays K⁻¹[u, v, 1] (z = 1) through every pixel centre, for B×3×3 pixel intrinsics."""
    dtype, device = intrinsics.dtype, intrinsics.device
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    fx, fy = intrinsics[:, 0, 0, None, None], intrinsics[:, 1, 1, None, None]
    cx, cy = intrinsics[:, 0, 2, None, None], intrinsics[:, 1, 2, None, None]
    x, y = (u - cx) / fx, (v - cy) / fy
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def depth_to_points(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """B×H×W planar depth → B×H×W×3 points; invalid (non-finite) depth gives non-finite points."""
    return rays_from_intrinsics(intrinsics.to(depth.dtype), *depth.shape[-2:]) * depth[..., None]


def focal_normalised(intrinsics: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """MoGe's focal 1/√(1/fx_n² + 1/fy_n²) with fx_n = fx/W, fy_n = fy/H (= f_px/√(W²+H²) for square pixels)."""
    fx_n, fy_n = intrinsics[:, 0, 0] / width, intrinsics[:, 1, 1] / height
    return 1.0 / torch.sqrt(1.0 / fx_n**2 + 1.0 / fy_n**2)


def uv_map(height: int, width: int, *, device=None, dtype=torch.float32) -> torch.Tensor:
    """2×H×W view-plane coordinates at pixel centres: u spans ±W/diag, v spans ±H/diag (MoGe's aspect cue)."""
    diag = math.hypot(width, height)
    u = (torch.arange(width, device=device, dtype=dtype) + 0.5 - width / 2) / (diag / 2)
    v = (torch.arange(height, device=device, dtype=dtype) + 0.5 - height / 2) / (diag / 2)
    return torch.stack(torch.meshgrid(u, v, indexing="xy"), dim=0)


def angle_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angle between vectors along the last axis, in [0, π]: exactly 0 for parallel vectors, with a finite
    gradient there (atan2 of a smoothed cross-product norm, minus its value at zero)."""
    eps = 1e-12
    cross = torch.linalg.cross(a, b, dim=-1)
    sine = torch.sqrt((cross * cross).sum(-1) + eps * eps) - eps
    return torch.atan2(sine, (a * b).sum(-1))


def smooth_l1(x: torch.Tensor, beta: float) -> torch.Tensor:
    """Huber penalty in the smooth-L1 form: 0.5·x²/β below β, |x| − 0.5·β above (both ≥ 0, zero at 0)."""
    ax = x.abs()
    return torch.where(ax < beta, 0.5 * ax * ax / beta, ax - 0.5 * beta)


def masked_nearest_pick(mask: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """MoGe's masked nearest resize to n×n, as indices: for each of the n×n cells of every …×h×w mask, the flat
    index (into h·w) of the valid pixel nearest the cell's centre, and whether the cell has one.

    Returns (index, valid), each …×n², index 0 where no valid pixel exists. The target is square whatever the
    aspect, as in MoGe."""
    *lead, h, w = mask.shape
    m = mask.reshape(-1, h * w)
    count = m.shape[0]
    device = mask.device
    rows = torch.arange(h, device=device)
    cols = torch.arange(w, device=device)
    cell_r, cell_c = (rows * n) // h, (cols * n) // w
    centre_r = (cell_r.float() + 0.5) * h / n - 0.5
    centre_c = (cell_c.float() + 0.5) * w / n - 0.5
    dist = ((rows.float() - centre_r)[:, None] ** 2 + (cols.float() - centre_c)[None, :] ** 2).reshape(-1)
    cell = (cell_r[:, None] * n + cell_c[None, :]).reshape(-1)
    flat_cell = (torch.arange(count, device=device)[:, None] * (n * n) + cell[None, :]).reshape(-1)
    score = torch.where(m, dist[None, :], torch.inf).reshape(-1)
    best = torch.full((count * n * n,), torch.inf, device=device).scatter_reduce(0, flat_cell, score, "amin")
    pixel = torch.arange(h * w, device=device).expand(count, -1).reshape(-1)
    candidate = torch.where((score == best[flat_cell]) & m.reshape(-1), pixel, h * w)
    first = torch.full((count * n * n,), h * w, device=device).scatter_reduce(0, flat_cell, candidate, "amin")
    valid = first < h * w
    index = torch.where(valid, first, 0)
    return index.reshape(*lead, n * n), valid.reshape(*lead, n * n)


def gather_pixels(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values B×H×W×C (or B×H×W), index B×K flat pixel indices → B×K×C (or B×K)."""
    b = values.shape[0]
    flat = values.reshape(b, -1, *values.shape[3:])
    if flat.dim() == 2:
        return flat.gather(1, index)
    return flat.gather(1, index[..., None].expand(-1, -1, flat.shape[-1]))
