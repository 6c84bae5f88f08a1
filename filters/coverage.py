"""Coverage: how much of the image has known, finite depth (after the depth-range filter has run).

Dense sources need a fraction of the image; sparse LiDAR sources (label type ``lidar``) need a number of points,
as UniDepth does for KITTI (filters-and-focal.md, Recommendations 4). Sky (+inf) is known but not counted.

Scores: ``valid_frac``, ``valid_points``, ``sparse`` (1 for lidar). Reason: ``coverage_low``.
"""

from __future__ import annotations

from curate.sample import depth_census

NAME = "coverage"
THRESHOLDS = {"min_valid_frac": 0.05, "min_points_sparse": 50}


def score(sample, thresholds: dict) -> dict[str, float]:
    depth = sample.depth
    points = depth_census(depth).finite
    return {
        "valid_frac": points / depth.size if depth.size else 0.0,
        "valid_points": float(points),
        "sparse": 1.0 if sample.label_type == "lidar" else 0.0,
    }


def decide(scores: dict[str, float], thresholds: dict) -> str | None:
    if scores["sparse"]:
        low = scores["valid_points"] < thresholds["min_points_sparse"]
    else:
        low = scores["valid_frac"] < thresholds["min_valid_frac"]
    return "coverage_low" if low else None
