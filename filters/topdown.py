"""Top-down (and straight-up) views, which lack the near–far ordering monocular geometry learns from.

Two kinds of evidence, and the scores say which one was used (``evidence_gravity`` 1 or 0):

- **gravity** (when the sample has it): elevation of the optical axis above the horizon,
  ``θ = asin(axis · up)`` with up = −gravity in camera axes. ``topdown_view`` if θ < −``max_elevation_deg``,
  ``upward_view`` if θ > +``max_elevation_deg`` (default 60°: oblique views at 30–60° are kept).
- **geometry** (no gravity): a RANSAC plane through ≤ 3000 evenly spread points of the point map (inliers
  within 2 % of the median depth), the angle between its normal and the optical axis, the depth spread
  ``p95/p5`` and the ordering ``top/bot`` (median depth of the top third of rows over the bottom third).
  ``topdown_no_ordering`` if a dominant plane faces the camera and the depth is flat (p95/p5 < ``min_spread``)
  or does not grow towards the top of the image (top/bot < ``min_top_bot``; looking down on furniture can even
  invert it). This cannot tell a nadir view from a wall close-up; both lack ordering, and both are dropped.

Thresholds follow filters-and-focal.md §3 and its Recommendations 3 (whose "0.87 < top/bot < 1.15" band is
widened here to "top/bot < 1.15", measured on the check set's views down onto furniture).
"""

from __future__ import annotations

import math

import numpy as np

from curate.geometry import depth_to_points

NAME = "topdown"
THRESHOLDS = {
    "max_elevation_deg": 60.0,
    "min_plane_inliers": 0.6,
    "max_normal_angle_deg": 25.0,
    "min_spread": 1.6,
    "min_top_bot": 1.15,
}
_NAN_GEOMETRY = {"plane_inliers": math.nan, "normal_angle_deg": math.nan, "spread": math.nan, "top_bot": math.nan}


def score(sample, thresholds: dict) -> dict[str, float]:
    if sample.gravity is not None:
        elevation = math.degrees(math.asin(float(np.clip(-sample.gravity[2], -1.0, 1.0))))
        return {"evidence_gravity": 1.0, "elevation_deg": elevation, **_NAN_GEOMETRY}
    return {"evidence_gravity": 0.0, "elevation_deg": math.nan, **geometry_scores(sample.depth, sample.intrinsics)}


def geometry_scores(depth: np.ndarray, intrinsics: np.ndarray, n_points: int = 3000) -> dict[str, float]:
    """Plane inliers, normal angle to the optical axis, p95/p5 spread and top/bottom ordering of a depth map."""
    valid = np.isfinite(depth) & (depth > 0)
    if np.count_nonzero(valid) < 50:
        return dict(_NAN_GEOMETRY)
    points = depth_to_points(depth, intrinsics)[valid]
    points = points[:: max(1, len(points) // n_points)]
    z = points[:, 2]
    p5, p50, p95 = np.percentile(z, [5, 50, 95])
    inliers, normal = ransac_plane(points, tolerance=0.02 * p50)
    angle = math.degrees(math.acos(min(1.0, abs(float(normal[2])))))
    h = depth.shape[0]
    rows = np.nonzero(valid)[0][:: max(1, np.count_nonzero(valid) // n_points)]
    top, bottom = z[rows < h / 3], z[rows >= 2 * h / 3]
    top_bot = float(np.median(top) / np.median(bottom)) if top.size and bottom.size else math.nan
    return {"plane_inliers": inliers, "normal_angle_deg": angle, "spread": float(p95 / max(p5, 1e-12)),
            "top_bot": top_bot}


def ransac_plane(points: np.ndarray, tolerance: float, iterations: int = 64) -> tuple[float, np.ndarray]:
    """Best plane through N×3 points by inlier count (fixed seed: deterministic). Returns (fraction, unit normal)."""
    rng = np.random.default_rng(0)
    triples = rng.integers(0, len(points), size=(iterations, 3))
    a, b, c = points[triples[:, 0]], points[triples[:, 1]], points[triples[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    if not ok.any():
        return 0.0, np.array([0.0, 0.0, 1.0])
    normals, a = normals[ok] / norms[ok, None], a[ok]
    distances = np.abs(points @ normals.T - np.einsum("ij,ij->i", normals, a))
    counts = (distances < tolerance).sum(axis=0)
    best = int(np.argmax(counts))
    return float(counts[best] / len(points)), normals[best]


def decide(scores: dict[str, float], thresholds: dict) -> str | None:
    if scores["evidence_gravity"]:
        if scores["elevation_deg"] < -thresholds["max_elevation_deg"]:
            return "topdown_view"
        if scores["elevation_deg"] > thresholds["max_elevation_deg"]:
            return "upward_view"
        return None
    if math.isnan(scores["plane_inliers"]):
        return None
    facing = (scores["plane_inliers"] > thresholds["min_plane_inliers"]
              and scores["normal_angle_deg"] < thresholds["max_normal_angle_deg"])
    unordered = scores["spread"] < thresholds["min_spread"] or not scores["top_bot"] >= thresholds["min_top_bot"]
    return "topdown_no_ordering" if facing and unordered else None
