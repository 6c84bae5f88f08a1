"""The paper's losses (supplement, "Detailed Loss Design"), with MoGe's algorithms (``moge/train/losses.py``).

Every term returns one value per sample (shape B), so that each sample's ``label_type`` picks its weights
(`combine`). Inputs: predicted points ``pred`` B×H×W×3, GT points ``gt`` B×H×W×3 (non-finite where unknown or
sky), ``valid`` B×H×W (GT finite), ``sky`` B×H×W. Angles are radians.

Stage 1 (``relative``): global scale/z-shift aligned L1 with 1/z weights, multi-scale local spherical patches,
triangle-normal angles, edge directions, and the mask. Stage 2 adds, for metric samples only, ``metric``
(1/z-weighted L1 of the metric points), ``scalefield`` (Huber in log space against the closed-form per-pixel
target), ``ray`` (Huber on the ray angle) and ``delta`` (the correction's magnitude).
"""

from __future__ import annotations

import math

import torch

from train.align import align_points_scale_xyz_shift, align_points_scale_z_shift
from train.ops import angle_between, focal_normalised, gather_pixels, masked_nearest_pick, smooth_l1

TERMS = ("global", "patch4", "patch16", "patch64", "normal", "edge", "mask")
METRIC_TERMS = ("metric", "scalefield", "ray", "delta")
LEVELS = {"patch4": 4, "patch16": 16, "patch64": 64}
DEG = math.pi / 180


def _zero_invalid(gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    return torch.where(valid[..., None], gt, 0.0)


def _inverse_depth(g: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """B×H×W weights 1/max(z, 1e-5) on valid pixels, 0 elsewhere (``g`` with invalid entries zeroed)."""
    return valid / g[..., 2].clamp_min(1e-5)


def _clamped_inverse_depth(g: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """`_inverse_depth` capped at 10× its mean over each image's valid pixels (MoGe's full-resolution weights)."""
    weight = _inverse_depth(g, valid)
    mean_weight = weight.sum((1, 2)) / valid.sum((1, 2)).clamp_min(1)
    return torch.minimum(weight, 10 * mean_weight[:, None, None])


# ------------------------------------------------------------------------------------------------- global


def global_loss(pred, gt, valid, align_resolution: int = 48, trunc: float = 1.0, anchors: int = 0):
    """Σ (1/z)·|s·p̂ + t − p| over valid pixels, (s, t_z) robustly aligned on a masked-nearest
    ``align_resolution``² sample with weights 1/max(z, 0.01) and per-coordinate truncation at a relative error
    of ``trunc`` (``anchors``: see `train.align`; 0 = exact). Full-resolution weights 1/max(z, 1e-5) are
    clamped to 10× their mean; the mean runs over all H×W×3 entries (MoGe), so sparse GT gives a smaller loss.
    Returns (loss B, scale B detached, shift B×3)."""
    b = pred.shape[0]
    g = _zero_invalid(gt, valid)
    index, lr_valid = masked_nearest_pick(valid, align_resolution)
    p_lr, g_lr = gather_pixels(pred, index), gather_pixels(g, index)
    w = lr_valid / g_lr[..., 2].clamp_min(0.01)
    scale, shift = align_points_scale_z_shift(p_lr.float(), g_lr.float(), w.float(), trunc, anchors)
    weight = _clamped_inverse_depth(g, valid) * (scale > 0)[:, None, None]
    aligned = scale[:, None, None, None] * pred + shift[:, None, None, :]
    loss = ((aligned - g).abs() * weight[..., None]).reshape(b, -1).mean(1)
    return loss, scale.detach(), shift.detach()


# -------------------------------------------------------------------------------------------------- local


def _anchors(g, valid, focal, level: int, count: int, density_offsets: int, generator) -> torch.Tensor:
    """B×count flat pixel indices of patch anchors, drawn with replacement among each image's valid pixels.

    With ``density_offsets`` = K > 0 (MoGe-2), pixel p is drawn with probability ∝ 1 / (its valid neighbours
    within r3d(p) among K random window offsets, shared by the image's pixels), so that large flat regions do not
    take every patch; K = 0 draws uniformly."""
    b, h, w = valid.shape
    probs = valid.float()
    if density_offsets > 0:
        radius_px, r3d = patch_radius(h, w, focal[:, None, None], level, g[..., 2])
        offsets = torch.randint(-radius_px, radius_px + 1, (density_offsets, 2), generator=generator,
                                device=generator.device if generator is not None else valid.device)
        rows = torch.arange(h, device=valid.device)[:, None]
        cols = torch.arange(w, device=valid.device)[None, :]
        neighbours = torch.zeros_like(probs)
        for dy, dx in offsets.to(valid.device).tolist():
            r, c = (rows + dy).clamp(0, h - 1), (cols + dx).clamp(0, w - 1)
            inside = (rows + dy >= 0) & (rows + dy < h) & (cols + dx >= 0) & (cols + dx < w)
            near = (g[:, r, c] - g).norm(dim=-1) <= r3d
            neighbours += inside & valid[:, r, c] & near
        probs = probs / neighbours.clamp_min(1)
    probs = probs.reshape(b, -1)
    probs = torch.where(probs.sum(1, keepdim=True) > 0, probs, torch.ones_like(probs))
    return torch.multinomial(probs, count, replacement=True, generator=generator)


def patch_radius(height: int, width: int, focal: torch.Tensor, level: int, z: torch.Tensor):
    """(r2d, r3d): the window half-size ⌈(0.5/level)·√(W²+H²)⌉ in pixels and the sphere radius
    α·z·√(W²+H²)/(2f) = (0.5/level)·z/focal with α = 1/level and MoGe's normalised ``focal`` = f/√(W²+H²)."""
    return int(math.ceil(0.5 / level * math.hypot(height, width))), (0.5 / level) * z / focal


def local_loss(pred, gt, valid, intrinsics, global_scale, level: int, align_resolution: int, num_patches: int,
               trunc: float = 1.0, min_points: int = 32, generator: torch.Generator | None = None,
               anchors: int = 0, density_offsets: int = 0):
    """Spherical patches at scale α = 1/level: around an anchor p_j, the valid pixels within the
    (2·r2d + 1)² window (r2d = ⌈(0.5/level)·√(W²+H²)⌉) whose GT points lie within r_j = α·z_j·√(W²+H²)/(2f)
    of p_j (anchors: `_anchors`). Each patch is aligned by scale + xyz shift on an ``align_resolution``² sample
    (uniform weights 1/r_j, truncation at an error of r_j); a patch with fewer than ``min_points`` points,
    s ≤ 0, or a scale off the global one by 10× or more is dropped. Loss per patch: mean over its window × 3 of
    |s·p̂ + t − p| / max(z, 0.1·harmonic-mean z); per image: sum over patches / ``num_patches``."""
    b, h, w = valid.shape
    device = pred.device
    g = _zero_invalid(gt, valid)
    focal = focal_normalised(intrinsics, h, w)
    anchor = _anchors(g, valid, focal, level, num_patches, density_offsets, generator)  # B×N
    g_anchor = gather_pixels(g, anchor)  # B×N×3
    radius_px, r3d = patch_radius(h, w, focal[:, None], level, g_anchor[..., 2])
    ay, ax = anchor // w, anchor % w
    offsets = torch.arange(-radius_px, radius_px + 1, device=device)
    side = len(offsets)
    py = ay[..., None, None] + offsets[None, None, :, None]  # B×N×side×1
    px = ax[..., None, None] + offsets[None, None, None, :]  # B×N×1×side
    inside = (py >= 0) & (py < h) & (px >= 0) & (px < w)
    flat = (py.clamp(0, h - 1) * w + px.clamp(0, w - 1)).reshape(b, -1)
    p_win = gather_pixels(pred, flat).reshape(b, num_patches, side * side, 3)
    g_win = gather_pixels(g, flat).reshape(b, num_patches, side * side, 3)
    v_win = gather_pixels(valid, flat).reshape(b, num_patches, side * side) & inside.reshape(b, num_patches, -1)
    in_sphere = (g_win - g_anchor[:, :, None]).norm(dim=-1) <= r3d[..., None]
    patch = v_win & in_sphere & gather_pixels(valid, anchor)[..., None]

    enough = (patch.sum(-1) >= min_points) & (global_scale[:, None] > 0)
    scale = torch.zeros(b, num_patches, dtype=pred.dtype, device=device)
    shift = torch.zeros(b, num_patches, 3, dtype=pred.dtype, device=device)
    if enough.any():  # align only the patches that can count
        index, lr_valid = masked_nearest_pick(patch[enough].reshape(-1, side, side), align_resolution)
        p_lr = p_win[enough].gather(1, index[..., None].expand(-1, -1, 3))
        g_lr = g_win[enough].gather(1, index[..., None].expand(-1, -1, 3))
        align_w = lr_valid / (r3d[enough][:, None] + 1e-7)
        # Truncation at an error of r: the weights already divide by r, so the threshold is 1.
        s, t = align_points_scale_xyz_shift(p_lr.float(), g_lr.float(), align_w.float(), trunc, anchors)
        scale = scale.masked_scatter(enough, s.to(scale.dtype))
        shift = shift.masked_scatter(enough[..., None], t.to(shift.dtype))
    ratio = scale / global_scale[:, None].clamp_min(1e-12)
    usable = enough & (scale > 0) & (ratio > 0.1) & (ratio < 10)

    z = torch.where(valid, g[..., 2], torch.nan)
    harmonic = valid.sum((1, 2)) / torch.nansum(1 / z, dim=(1, 2)).clamp_min(1e-12)
    weight = patch / torch.maximum(g_win[..., 2], 0.1 * harmonic[:, None, None])
    aligned = scale[..., None, None] * p_win + shift[:, :, None, :]
    per_patch = ((aligned - g_win).abs() * weight[..., None]).mean((2, 3))
    return (per_patch * usable).sum(1) / num_patches


# ------------------------------------------------------------------------------------------ normal, edge


def _triangle_normals(points: torch.Tensor) -> torch.Tensor:
    """B×(H−1)×(W−1)×4×3: the normals of the four corner triangles of every 2×2 cell."""
    lu, ru = points[:, :-1, :-1], points[:, :-1, 1:]
    ld, rd = points[:, 1:, :-1], points[:, 1:, 1:]
    return torch.stack([torch.linalg.cross(ru - lu, ld - lu, dim=-1), torch.linalg.cross(rd - ru, lu - ru, dim=-1),
                        torch.linalg.cross(lu - ld, rd - ld, dim=-1), torch.linalg.cross(ld - rd, ru - rd, dim=-1)],
                       dim=-2)


def _triangle_valid(valid: torch.Tensor) -> torch.Tensor:
    lu, ru, ld, rd = valid[:, :-1, :-1], valid[:, :-1, 1:], valid[:, 1:, :-1], valid[:, 1:, 1:]
    return torch.stack([lu & ru & ld, ru & rd & lu, ld & lu & rd, rd & ld & ru], dim=-1)


def normal_loss(pred, gt, valid, beta: float = 3 * DEG, max_angle: float = 90 * DEG):
    """Angles between the predicted and GT normals of the 4 corner triangles of every 2×2 cell (each triangle
    needs 3 valid GT vertices), capped at ``max_angle``, smooth-L1 with β = 3°; mean over cells of the 4 summed
    terms / (4·max(H, W)), as MoGe. Invariant to p̂ → s·p̂ + t (s > 0); exactly 0 for a perfect prediction.

    MoGe also clamps the angle from below at 1° (0.1° in the edge loss), so that angles under it have zero
    gradient and a constant floor. We do not: below β the penalty is 0.5·θ²/β, whose gradient θ/β already fades
    (≤ 1/3 at 1°), so the difference is that floor — which would keep a perfect prediction from scoring 0 — and
    a small pull towards exact normals that MoGe leaves out."""
    g = _zero_invalid(gt, valid)
    angle = angle_between(_triangle_normals(pred), _triangle_normals(g)).clamp(max=max_angle)
    terms = smooth_l1(angle, beta) * _triangle_valid(valid)
    return terms.sum(-1).mean((1, 2)) / (4 * max(valid.shape[1:]))


def edge_loss(pred, gt, valid, beta: float = 3 * DEG, max_angle: float = 90 * DEG):
    """Angles between predicted and GT differences of vertical and horizontal neighbours (both valid), capped
    at ``max_angle``, smooth-L1 with β = 3°; (mean_x + mean_y) / (2·max(H, W)), as MoGe-2."""
    g = _zero_invalid(gt, valid)
    total = 0.0
    for axis in (1, 2):
        n = valid.shape[axis]
        dp = pred.narrow(axis, 1, n - 1) - pred.narrow(axis, 0, n - 1)
        dg = g.narrow(axis, 1, n - 1) - g.narrow(axis, 0, n - 1)
        both = valid.narrow(axis, 1, n - 1) & valid.narrow(axis, 0, n - 1)
        total = total + (smooth_l1(angle_between(dp, dg).clamp(max=max_angle), beta) * both).mean((1, 2))
    return total / (2 * max(valid.shape[1:]))


def mask_loss(mask_prob, valid, sky, positive: str = "finite"):
    """MoGe's ``mask_l2_loss`` (``moge/train/losses.py``): mean over all H×W pixels of
    pos·(1 − M̂)² + sky·M̂², the paper's ‖M̂ − (1 − M_inf)‖² restricted to labelled pixels. ``positive="finite"``
    (MoGe's ``finite_depth_mask: "only_known"``): pos = finite depth, and unknown (NaN) pixels carry no loss —
    a LiDAR gap is often real sky, so calling it "not sky" would teach the wrong mask. ``"not_sky"`` (MoGe's
    default): pos = every pixel that is not sky, unknown included."""
    pos = valid if positive == "finite" else ~sky
    m = mask_prob
    return (pos * (1 - m) ** 2 + sky * m**2).mean((1, 2))


# ---------------------------------------------------------------------------------------------- Stage 2


def scale_target(points_corrected, gt):
    """Per pixel, s = p̂′ᵀp / ‖p̂′‖²: the least-squares minimiser of ‖s·p̂′ − p‖² (p̂′ is not differentiated)."""
    p = points_corrected.detach()
    return (p * gt).sum(-1) / (p * p).sum(-1).clamp_min(1e-12)


def _weighted_mean(values, weight):
    """⟨f⟩_M = Σ w·f / Σ w per sample (0 where a sample has no weight)."""
    return (values * weight).sum((1, 2)) / weight.sum((1, 2)).clamp_min(1e-12)


def metric_loss(metric_points, gt, valid):
    """Σ (1/z)·‖p̃ − p‖₁ over valid pixels, reduced as the global loss (weights clamped to 10× their mean; the
    mean runs over all H×W×3 entries)."""
    b = gt.shape[0]
    g = _zero_invalid(gt, valid)
    weight = _clamped_inverse_depth(g, valid)
    return ((metric_points - g).abs() * weight[..., None]).reshape(b, -1).mean(1)


def scalefield_loss(scale, points_corrected, gt, valid, clamp=(0.05, 20.0), beta: float = math.log(1.25)):
    """⟨|log ŝ − log clamp(s, 0.05, 20)|_β⟩ with 1/z weights, s the closed-form target (`scale_target`).

    |x|_β is the Huber penalty in its smooth-L1 form (`train.ops.smooth_l1`: 0.5·x²/β below β, |x| − β/2 above),
    i.e. slope 1 in the linear part, like the L1 terms it is weighed against (L_metric, L_relative). Huber's other
    form, 0.5·x² / β·(|x| − β/2), is β times it: with β = log 1.25 that would make γ_s 4.5× weaker than the
    paper's 0.2 reads. The supplement gives β and γ but not the form; we take the one in which γ is the weight of
    an L1-like term."""
    g = _zero_invalid(gt, valid)
    target = scale_target(points_corrected, g).clamp(*clamp)
    penalty = smooth_l1(torch.log(scale.clamp_min(1e-12)) - torch.log(target), beta)
    return _weighted_mean(penalty, _inverse_depth(g, valid))


def ray_loss(metric_points, gt, valid, clamp=(0.05 * DEG, 30 * DEG), beta: float = 3 * DEG):
    """⟨|∠(p̃, p)|_β⟩ with 1/z weights, the angle (radians) clamped to [0.05°, 30°]. The penalty's floor at 0.05°
    is subtracted (a constant), so a perfect prediction scores exactly 0. |·|_β is smooth-L1 as in
    `scalefield_loss` (slope 1 above β): Huber's 0.5·x² form would scale γ_r by β = 3° = 0.052, i.e. 19× weaker."""
    g = _zero_invalid(gt, valid)
    angle = angle_between(metric_points, torch.where(valid[..., None], g, 1.0)).clamp(*clamp)
    floor = smooth_l1(torch.tensor(clamp[0]), beta)
    return _weighted_mean(smooth_l1(angle, beta) - floor, _inverse_depth(g, valid))


def delta_loss(delta_raw, gt, valid, q: float = 2.0):
    """⟨|tanh Δ₁|^q + |tanh Δ₂|^q⟩ with 1/z weights: keeps the ray correction small unless supervised."""
    g = _zero_invalid(gt, valid)
    magnitude = (torch.tanh(delta_raw).abs() ** q).sum(-1)
    return _weighted_mean(magnitude, _inverse_depth(g, valid))


# ------------------------------------------------------------------------------------------ combination


def weight_table(weights: dict, label_types: list[str], terms, device) -> torch.Tensor:
    """B×len(terms) weights: row b holds ``weights[label_types[b]][term]`` (0 for a term not listed)."""
    unknown = sorted(set(label_types) - set(weights))
    if unknown:
        raise ValueError(f"no loss weights for label_type {unknown}; configured: {sorted(weights)}")
    return torch.tensor([[float(weights[t].get(term, 0.0)) for term in terms] for t in label_types], device=device)


def relative_losses(out: dict, batch: dict, weights: dict, cfg: dict, generator=None) -> dict:
    """Stage-1 terms per sample (B each) for the terms that any sample of the batch weights; with the global
    alignment scale under ``"_scale"``."""
    pred, gt, valid = out["points"].float(), batch["points"], batch["valid"]
    table = weight_table(weights, batch["label_type"], TERMS, pred.device)
    used = {term: bool(table[:, i].any()) for i, term in enumerate(TERMS)}
    terms = {}
    terms["global"], scale, _ = global_loss(pred, gt, valid, cfg["global_align_resolution"], cfg["trunc"],
                                            cfg["align_anchors"])
    for (name, level), resolution, patches in zip(LEVELS.items(), cfg["local_align_resolutions"],
                                                  cfg["local_patches"], strict=True):
        if used[name]:
            terms[name] = local_loss(pred, gt, valid, batch["intrinsics"], scale, level, resolution, patches,
                                     cfg["trunc"], cfg["local_min_points"], generator, cfg["align_anchors"],
                                     cfg["local_density_offsets"])
    if used["normal"]:
        terms["normal"] = normal_loss(pred, gt, valid)
    if used["edge"]:
        terms["edge"] = edge_loss(pred, gt, valid)
    if used["mask"]:
        terms["mask"] = mask_loss(out["mask"].float(), valid, batch["sky"], cfg["mask_positive"])
    terms["_weights"] = {t: table[:, i] for i, t in enumerate(TERMS)}
    terms["_scale"] = scale
    return terms


def metric_losses(out: dict, batch: dict) -> dict:
    """Stage-2 calibration terms per sample, zero for samples that are not metric."""
    gt, valid = batch["points"], batch["valid"] & batch["metric"][:, None, None]
    metric = out["metric_points"].float()
    return {
        "metric": metric_loss(metric, gt, valid),
        "scalefield": scalefield_loss(out["scale"].float(), out["points_corrected"].float(), gt, valid),
        "ray": ray_loss(metric, gt, valid),
        "delta": delta_loss(out["delta"].float(), gt, valid),
    }


def total_loss(terms: dict, gammas: dict | None = None) -> tuple[torch.Tensor, dict]:
    """Σ_k λ_k(label_type)·L_k per sample (+ L_metric + γ_s·L_scalefield + γ_r·L_ray + γ_Δ·L_Δ in Stage 2), then
    the batch mean. Returns (loss, per-term batch means for logging)."""
    weights = terms["_weights"]
    per_sample = 0.0
    logged = {}
    for term in TERMS:
        if term in terms:
            per_sample = per_sample + weights[term] * terms[term]
            logged[term] = float(terms[term].detach().mean())
    if gammas is not None:
        for term in METRIC_TERMS:
            per_sample = per_sample + gammas[term] * terms[term]
            logged[term] = float(terms[term].detach().mean())
    return per_sample.mean(), logged
