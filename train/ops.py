"""Torch geometry for the trainer, in the conventions of `curate.sample` and `curate.geometry`.

- Pixel (row i, column j) has its centre at u = j, v = i; camera axes x right, y down, z forward.
- Points are B×H×W×3 camera-frame coordinates; depth is planar z; a GT pixel is valid where its depth is finite.
- Angles are radians unless a name says ``deg``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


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
    gradient everywhere — at parallel vectors (atan2 of a smoothed cross-product norm, minus its value at zero),
    and for vectors of any magnitude: each is first divided by its largest component, since with, say, triangle
    normals of a point map collapsing to z ~ 1e-11 (normals ~ 1e-23) the squares in atan2's gradient underflow and
    give inf · 0 = NaN — and a step with a non-finite gradient is skipped, so training would stop for good."""
    eps = 1e-12
    a = a / a.abs().amax(-1, keepdim=True).clamp_min(1e-30)
    b = b / b.abs().amax(-1, keepdim=True).clamp_min(1e-30)
    cross = torch.linalg.cross(a, b, dim=-1)
    sine = torch.sqrt((cross * cross).sum(-1) + eps * eps) - eps
    return torch.atan2(sine, (a * b).sum(-1))


def smooth_l1(x: torch.Tensor, beta: float) -> torch.Tensor:
    """Huber penalty in the smooth-L1 form: 0.5·x²/β below β, |x| − 0.5·β above (both ≥ 0, zero at 0)."""
    ax = x.abs()
    return torch.where(ax < beta, 0.5 * ax * ax / beta, ax - 0.5 * beta)


def _window_starts(size: int, n: int) -> tuple[torch.Tensor, int]:
    """utils3d's window along one axis for n target cells: starts round(c − f/2) at the cell centres
    c = linspace(0.5/n, 1 − 0.5/n, n)·size (float32, as utils3d computes them), width ⌈f⌉, f = max(1, size/n)."""
    f = max(1.0, size / n)
    centres = torch.linspace(0.5 / n, 1 - 0.5 / n, n, dtype=torch.float32) * size
    return torch.round(centres - f / 2).long(), math.ceil(f)


def masked_nearest_pick(mask: torch.Tensor, n: int | tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """MoGe's masked nearest resize to n×n (or n = (rows, cols)) (utils3d ``masked_nearest_resize`` at the commit
    MoGe pins, EasternJournalist/utils3d@3fab839 ``utils3d/torch/maps.py``), as indices: every target cell looks
    at the fixed window of ⌈h/n⌉×⌈w/n⌉ pixels starting at round(centre − (h/n)/2) (pixels outside the image are
    invalid) and takes the valid pixel whose centre is nearest the cell's centre, the first in row-major window
    order on ties. Windows of neighbouring cells may overlap, so a sparse mask keeps more samples than a
    partition into cells would.

    Returns (index, valid), each …×(rows·cols): the flat index into h·w (0 where the window has no valid pixel)
    and whether it has one. The losses and metrics resize to a square whatever the aspect, as MoGe does."""
    *lead, h, w = mask.shape
    n_rows, n_cols = (n, n) if isinstance(n, int) else n
    device = mask.device
    m = mask.reshape(-1, h, w)
    r0, fh = _window_starts(h, n_rows)
    c0, fw = _window_starts(w, n_cols)
    rows = (r0[:, None] + torch.arange(fh)[None, :]).to(device)  # n×fh
    cols = (c0[:, None] + torch.arange(fw)[None, :]).to(device)  # n×fw
    inside = ((rows >= 0) & (rows < h))[:, None, :, None] & ((cols >= 0) & (cols < w))[None, :, None, :]
    r, c = rows.clamp(0, h - 1), cols.clamp(0, w - 1)
    window = m[:, r[:, None, :, None], c[None, :, None, :]] & inside  # B×rows×cols×fh×fw
    centre_r = (torch.linspace(0.5 / n_rows, 1 - 0.5 / n_rows, n_rows, dtype=torch.float32) * h).to(device)
    centre_c = (torch.linspace(0.5 / n_cols, 1 - 0.5 / n_cols, n_cols, dtype=torch.float32) * w).to(device)
    dist = ((rows.float() + 0.5 - centre_r[:, None]) ** 2)[:, None, :, None] + \
        ((cols.float() + 0.5 - centre_c[:, None]) ** 2)[None, :, None, :]
    score = torch.where(window, dist, torch.inf).reshape(m.shape[0], n_rows, n_cols, fh * fw)
    best = score.argmin(dim=-1)  # the first minimum in window order
    flat = (r[:, None, :, None] * w + c[None, :, None, :]).expand(n_rows, n_cols, fh, fw)
    flat = flat.reshape(n_rows, n_cols, fh * fw)
    index = flat.expand(m.shape[0], -1, -1, -1).gather(-1, best[..., None])[..., 0]
    valid = window.reshape(m.shape[0], n_rows, n_cols, -1).any(-1)
    index = torch.where(valid, index, 0)
    return index.reshape(*lead, n_rows * n_cols), valid.reshape(*lead, n_rows * n_cols)


def gather_pixels(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values B×H×W×C (or B×H×W), index B×K flat pixel indices → B×K×C (or B×K)."""
    b = values.shape[0]
    flat = values.reshape(b, -1, *values.shape[3:])
    if flat.dim() == 2:
        return flat.gather(1, index)
    return flat.gather(1, index[..., None].expand(-1, -1, flat.shape[-1]))


def recover_focal_shift(points: torch.Tensor, mask: torch.Tensor, resolution: int = 64, iterations: int = 30,
                        ftol: float = 1e-3):
    """MoGe's ``recover_focal_shift`` (``moge/utils/geometry_torch.py``, solver ``solve_optimal_focal_shift`` in
    ``moge/utils/geometry_numpy.py``): the z-shift t and focal f that make an affine-invariant point map a
    pinhole camera's, min_{f,t} Σ‖f·(x, y)/(z + t) − uv‖² over the masked pixels of a ``resolution``² nearest
    down-sample, with f in closed form for each t (f = Σ q·uv / Σ‖q‖², q = (x, y)/(z + t)), uv the view-plane
    map of `uv_map` (principal point at the centre, f relative to the half diagonal), and t found from t = 0 by
    Levenberg–Marquardt as MoGe's ``scipy.optimize.least_squares(method="lm", x0=0, ftol=1e-3)``; here batched
    in torch (float64, no gradient), kept where z + t > 0 on every sample used and t ≤ 100·max z (past it the
    map is orthographic to 1 % and the cost only creeps down as t grows: there is no shift to find).

    points B×H×W×3, mask B×H×W → (focal B, shift B). A map with fewer than 2 masked samples gets (1, 0), as MoGe.
    """
    with torch.no_grad():
        b, h, w, _ = points.shape
        p = F.interpolate(points.detach().permute(0, 3, 1, 2).double(), (resolution, resolution), mode="nearest")
        uv = F.interpolate(uv_map(h, w, device=points.device, dtype=torch.float64)[None], (resolution, resolution),
                           mode="nearest")
        m = F.interpolate(mask.detach()[:, None].double(), (resolution, resolution), mode="nearest")[:, 0] > 0
        m = m.reshape(b, -1) & torch.isfinite(p).all(1).reshape(b, -1)
        xy = torch.where(m[:, None], p[:, :2].reshape(b, 2, -1), 0.0)
        z = torch.where(m, p[:, 2].reshape(b, -1), 1.0)
        uv = uv[0].reshape(2, -1)[None] * m[:, None]
        weight = m.double()

        def residual(t):
            depth = z + t[:, None]
            q = xy / depth[:, None] * weight[:, None]
            focal = (q * uv).sum((1, 2)) / (q * q).sum((1, 2)).clamp_min(1e-300)
            dq = -q / depth[:, None]
            a, bb = (q * uv).sum((1, 2)), (q * q).sum((1, 2)).clamp_min(1e-300)
            dfocal = ((dq * uv).sum((1, 2)) * bb - a * 2 * (q * dq).sum((1, 2))) / (bb * bb)
            error = focal[:, None, None] * q - uv
            jacobian = dfocal[:, None, None] * q + focal[:, None, None] * dq
            return focal, (error * error).sum((1, 2)), (jacobian * error).sum((1, 2)), (jacobian ** 2).sum((1, 2))

        lowest = torch.where(m, -z, -torch.inf).amax(1)  # z + t > 0 needs t > −min z
        highest = 100 * torch.where(m, z, 0.0).amax(1)  # beyond, the map is orthographic to 1 %: no shift to find
        t = torch.zeros(b, dtype=torch.float64, device=points.device)
        damping = torch.full_like(t, 1e-3)
        active = torch.ones(b, dtype=torch.bool, device=points.device)
        focal, cost, grad, hess = residual(t)
        for _ in range(iterations):
            step = -grad / (hess * (1 + damping)).clamp_min(1e-300)
            trial = torch.minimum(torch.maximum(t + step, lowest + 0.5 * (t - lowest)), highest)
            f_trial, c_trial, g_trial, h_trial = residual(trial)
            better = active & (c_trial < cost)
            # scipy's ftol = 1e-3, as MoGe calls it: stop once a step gains less than that share of the cost
            active = active & ~(better & (cost - c_trial < ftol * cost)) & (damping < 1e12)
            t = torch.where(better, trial, t)
            focal = torch.where(better, f_trial, focal)
            cost, grad, hess = (torch.where(better, c_trial, cost), torch.where(better, g_trial, grad),
                                torch.where(better, h_trial, hess))
            damping = torch.where(better, damping * 0.3, damping * 10)
        enough = m.sum(1) >= 2
        return (torch.where(enough, focal, 1.0).to(points.dtype), torch.where(enough, t, 0.0).to(points.dtype))
