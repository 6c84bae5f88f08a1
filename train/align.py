"""Robust alignment as MoGe solves it (``moge/utils/alignment.py``): an exact 1-D truncated-L1 solver, and the
"anchor" trick for the shifts: the shift is fixed by making one point (the anchor) fit exactly, the scale is
then a 1-D problem, and the best anchor over all points is kept.

For the z-shift alone (one free shift) this is exact: an optimal L1 fit zeroes at least one residual per free
parameter, so some point fits exactly in z. For the xyz shift it is not: one anchor is made to fit on all three
axes at once, whereas the per-axis optimum may zero a different point's residual on each axis — MoGe's
``align_points_scale_xyz_shift`` makes the same restriction, and we keep it; measured against the per-axis
optimum it lands 0.06–2.2 % above it in objective.

Shapes: leading batch dimensions broadcast; points are …×n×3, weights …×n (0 = not used).
"""

from __future__ import annotations

import torch

EPS = 1e-7
# Elements (anchors × points × 3) handled at once by the anchor solvers; bounds their memory.
CHUNK_ELEMENTS = 1 << 22


def _prefix(keys: torch.Tensor, wx: torch.Tensor, wy: torch.Tensor, at: torch.Tensor):
    """For each value in ``at``: how many keys are < it, and the sums of wx and wy over those keys."""
    order = keys.argsort(dim=-1)
    sorted_keys = keys.gather(-1, order)
    zero = torch.zeros_like(wx[..., :1])
    cx = torch.cat([zero, wx.gather(-1, order).cumsum(-1)], dim=-1)
    cy = torch.cat([zero, wy.gather(-1, order).cumsum(-1)], dim=-1)
    count = torch.searchsorted(sorted_keys.contiguous(), at.contiguous())
    return count, cx.gather(-1, count), cy.gather(-1, count)


def solve_1d(x: torch.Tensor, y: torch.Tensor, w: torch.Tensor, trunc: float | None = None):
    """argmin over a of F(a) = Σ_k ρ(w_k·|a·x_k − y_k|) along the last axis, ρ(e) = e, or min(e, trunc).

    Returns (a, F(a), k) with a = y_k / x_k for the returned index k (the minimum of this piecewise-linear F is
    always at a vertex y_k / x_k). Untruncated, a is the weighted median of y/x with weights w·|x| (the lower
    one on ties). Truncated, F is evaluated exactly at every vertex with prefix sums over three sorts, O(n log n).
    No gradient flows through a; recompute it from the index for that."""
    with torch.no_grad():
        sign = torch.where(x < 0, -1.0, 1.0).to(x.dtype)
        x, y = x * sign, y * sign
        wx, wy = w * x, w * y
        # An element with w·x = 0 is constant in a: its vertex and corners go to +inf, where it counts as flat.
        live = wx > 0
        safe = torch.where(live, wx, 1.0)
        vertex = torch.where(live, wy / safe, torch.inf)
        if trunc is None:
            order = vertex.argsort(dim=-1)
            cum = wx.gather(-1, order).cumsum(-1)
            first = (2 * cum - cum[..., -1:] >= 0).to(torch.int8).argmax(dim=-1, keepdim=True)
            index = order.gather(-1, first)
        else:
            lo = torch.where(live, (wy - trunc) / safe, torch.inf)
            hi = torch.where(live, (wy + trunc) / safe, torch.inf)
            n_a, sx_a, sy_a = _prefix(vertex, wx, wy, vertex)
            n_b, sx_b, sy_b = _prefix(lo, wx, wy, vertex)
            n_c, sx_c, sy_c = _prefix(hi, wx, wy, vertex)
            n = x.shape[-1]
            a = vertex
            # k with hi < a or a ≤ lo: flat at trunc; lo < a ≤ vertex: w·y − a·w·x; vertex < a < hi: a·w·x − w·y.
            value = (trunc * (n_c + n - n_b) + a * (sx_a - sx_c) - (sy_a - sy_c)
                     + (sy_b - sy_a) - a * (sx_b - sx_a))
            index = torch.where(live, value, torch.inf).argmin(dim=-1, keepdim=True)
        a = vertex.gather(-1, index)
        a = torch.where(torch.isfinite(a), a, 0.0)
        residual = w * (a * x - y).abs()
        if trunc is not None:
            residual = residual.clamp(max=trunc)
        return a[..., 0], residual.sum(-1), index[..., 0]


def _solve_at_anchors(p, g, w, trunc, shift_axes, anchors):
    """Best of the given anchors (R×K point indices) for R rows of n points: (objective, anchor, element)."""
    rows, n = w.shape
    best_value = torch.full((rows,), torch.inf, dtype=p.dtype, device=p.device)
    best_anchor = torch.zeros(rows, dtype=torch.long, device=p.device)
    best_index = torch.zeros_like(best_anchor)
    step = max(1, CHUNK_ELEMENTS // max(1, 3 * n * rows))
    for start in range(0, anchors.shape[1], step):
        chunk = anchors[:, start:start + step]  # R×k
        p_a = p.gather(1, chunk[..., None].expand(-1, -1, 3))
        g_a = g.gather(1, chunk[..., None].expand(-1, -1, 3))
        x = (p[:, None] - p_a[:, :, None] * shift_axes).reshape(rows, chunk.shape[1], 3 * n)
        y = (g[:, None] - g_a[:, :, None] * shift_axes).reshape(rows, chunk.shape[1], 3 * n)
        weights = w[:, None, :, None].expand(-1, chunk.shape[1], -1, 3).reshape(rows, chunk.shape[1], 3 * n)
        _, value, index = solve_1d(x, y, weights, trunc)
        value = torch.where(w.gather(1, chunk) > 0, value, torch.inf)
        chunk_best, at = value.min(dim=1)
        better = chunk_best < best_value
        best_value = torch.where(better, chunk_best, best_value)
        best_anchor = torch.where(better, chunk.gather(1, at[:, None])[:, 0], best_anchor)
        best_index = torch.where(better, index.gather(1, at[:, None])[:, 0], best_index)
    return best_value, best_anchor, best_index


def _spread_anchors(w: torch.Tensor, count: int) -> torch.Tensor:
    """``count`` point indices per row spread over the row's weighted points (a fixed stride permutation)."""
    n = w.shape[-1]
    order = torch.arange(n, device=w.device)
    key = torch.where(w > 0, (order * 7919) % n, n + order)
    return key.topk(count, dim=-1, largest=False).indices


def _anchor_solve(points, target, w, trunc, shift_axes, anchors: int):
    """Scale + shift on ``shift_axes`` (a 0/1 vector over xyz) by trying points as the anchor.

    ``anchors = 0`` (or n ≤ anchors) tries every point: exact, O(n² log n). Otherwise two rounds of ``anchors``
    points: a spread over the weighted points, then those the first round's fit leaves with the smallest
    residual (the exact optimum's anchor has residual 0, so it is among them whenever the first fit is close).
    Returns (anchor, flat element index, objective), each of the leading shape."""
    *lead, n, _ = points.shape
    p, g, ww = points.reshape(-1, n, 3), target.reshape(-1, n, 3), w.reshape(-1, n)
    if anchors <= 0 or n <= anchors:
        every = torch.arange(n, device=p.device).expand(p.shape[0], -1)
        value, anchor, index = _solve_at_anchors(p, g, ww, trunc, shift_axes, every)
    else:
        value, anchor, index = _solve_at_anchors(p, g, ww, trunc, shift_axes, _spread_anchors(ww, anchors))
        scale, p_a, g_a = _scale_from(p, g, anchor, index, shift_axes)
        shift = (g_a - scale[:, None] * p_a) * shift_axes
        residual = (scale[:, None, None] * p + shift[:, None] - g).abs().sum(-1)
        closest = torch.where(ww > 0, residual, torch.inf).topk(anchors, dim=-1, largest=False).indices
        value2, anchor2, index2 = _solve_at_anchors(p, g, ww, trunc, shift_axes, closest)
        better = value2 < value
        value = torch.where(better, value2, value)
        anchor = torch.where(better, anchor2, anchor)
        index = torch.where(better, index2, index)
    return anchor.reshape(lead), index.reshape(lead), value.reshape(lead)


def _scale_from(points, target, anchor, index, shift_axes):
    """The scale y_k / x_k at the solver's element, recomputed from the inputs so that it carries gradient."""
    *lead, n, _ = points.shape
    p = points.reshape(-1, n, 3)
    g = target.reshape(-1, n, 3)
    rows = torch.arange(p.shape[0], device=p.device)
    a, k = anchor.reshape(-1), index.reshape(-1)
    point, axis = k // 3, k % 3
    moves = shift_axes[axis]
    x = p[rows, point, axis] - moves * p[rows, a, axis]
    y = g[rows, point, axis] - moves * g[rows, a, axis]
    return (y / torch.where(x.abs() < EPS, EPS, x)).reshape(lead), p[rows, a].reshape(*lead, 3), \
        g[rows, a].reshape(*lead, 3)


def _align(points, target, w, trunc, shift_axes, anchors, positive: bool = True):
    shift_axes = torch.as_tensor(shift_axes, dtype=points.dtype, device=points.device)
    with torch.no_grad():
        anchor, index, _ = _anchor_solve(points.detach(), target, w, trunc, shift_axes, anchors)
    scale, p_anchor, g_anchor = _scale_from(points, target, anchor, index, shift_axes)
    usable = ((scale > 0) | (not positive)) & (w.sum(-1) > 0)
    scale = torch.where(usable, scale, 0)
    shift = torch.where(usable[..., None], (g_anchor - scale[..., None] * p_anchor) * shift_axes, 0)
    return scale, shift


def align_points_scale_z_shift(points, target, w, trunc: float | None = None, anchors: int = 0):
    """(s, t) minimising Σ_k Σ_xyz ρ(w_k·|s·P_k + t − G_k|) with t = (0, 0, t_z): the global loss's alignment.
    s ≤ 0 (or no weight) gives s = 0 and t = 0, so an unusable alignment carries no gradient."""
    return _align(points, target, w, trunc, (0.0, 0.0, 1.0), anchors)


def align_points_scale_xyz_shift(points, target, w, trunc: float | None = None, anchors: int = 0):
    """(s, t) for Σ_k Σ_xyz ρ(w_k·|s·P_k + t − G_k|) with a free 3-D shift: the local patches' alignment. As
    MoGe's, the shift makes one anchor point fit on all three axes (t = G_a − s·P_a), so this is the optimum over
    such shifts, not the per-axis optimum (0.06–2.2 % above it in objective; see the module docstring)."""
    return _align(points, target, w, trunc, (1.0, 1.0, 1.0), anchors)


def align_depth_affine(depth, target, w, anchors: int = 0):
    """(s, t) minimising Σ_k w_k·|s·d_k + t − D_k|: evaluation's affine-invariant depth alignment (no
    truncation), the z-shift solver on points (0, 0, d). A negative scale is kept: an inverted prediction is
    scored as such. Inputs …×n."""
    zero = torch.zeros_like(depth)
    scale, shift = _align(torch.stack([zero, zero, depth], -1), torch.stack([zero, zero, target], -1), w, None,
                          (0.0, 0.0, 1.0), anchors, positive=False)
    return scale, shift[..., 2]
