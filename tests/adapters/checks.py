"""Independent geometry checks the adapter tests share."""

import numpy as np

from curate.geometry import depth_to_points, project_points, transform_points


def reprojects(a, b):
    """Median colour difference (0–255) between a's pixels and the pixels of b where a's 3D points project
    with the two poses (points nearer than 100 m, b's image lossless). Textured surfaces make this sensitive
    to a pixel's error in either pose or K; depth alone would not be on surfaces facing the camera."""
    v0, u0 = np.nonzero(np.isfinite(a.depth) & (a.depth < 100))
    world = transform_points(a.cam_to_world, depth_to_points(a.depth, a.intrinsics)[v0, u0])
    u, v, z = project_points(transform_points(np.linalg.inv(b.cam_to_world), world), b.intrinsics)
    h, w = b.depth.shape
    cols, rows = np.floor(u + 0.5).astype(int), np.floor(v + 0.5).astype(int)
    inside = (z > 0) & (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    diff = np.abs(a.rgb[v0[inside], u0[inside]].astype(int) - b.rgb[rows[inside], cols[inside]].astype(int))
    return float(np.median(diff.mean(axis=1))), int(inside.sum())
