"""Ground truth for the source-cited adapter tests, independent of the project's camera code and of the adapters.

A test states, from the SOURCE's own camera model (quoted in the test), the world direction of the ray through
every pixel; `trace` says where each ray first meets an analytic scene; the test then stores that geometry in the
source's own encoding (its units, its disparity, its pose file, its axes) and checks that the adapter gives the
same geometry back: the same 3-D point at every pixel, and, for posed sources, the same pixel and depth in a second
camera that moved in all six degrees of freedom.

The scene lives in a right-handed, z-up world, in metres: a ground plane z = 0, a slanted back wall, a side wall
and a free-standing board in front (its edges are depth discontinuities). Rays that meet nothing are sky.
"""

from __future__ import annotations

import numpy as np

# (point on the plane, normal, and for a bounded board its in-plane axes and half extents)
_PLANES = (
    (np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), None),  # ground
    (np.array([0.0, 14.0, 1.6]), np.array([0.25, -1.0, 0.1]),
     (np.array([1.0, 0.25, 0.0]), np.array([0.0, -0.1, 1.0]), 40.0, 1.6)),  # slanted back wall, 3.2 m high
    (np.array([-6.0, 0.0, 1.5]), np.array([1.0, 0.05, 0.0]),
     (np.array([-0.05, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]), 40.0, 1.5)),  # side wall, 3 m high
    (np.array([0.3, 4.0, 1.3]), np.array([0.2, -1.0, 0.15]),
     (np.array([1.0, 0.2, 0.0]), np.array([0.0, 0.15, 1.0]), 1.2, 0.9)),  # a board: edges in view
)


def trace(origin, directions, *, surfaces: bool = False):
    """World points (…×3) where rays from ``origin`` along ``directions`` (…×3, any length) first meet the scene;
    NaN where a ray meets nothing (sky). With ``surfaces``, also the index of the plane each ray met (−1: sky)."""
    d = np.asarray(directions, np.float64)
    shape = d.shape
    d = d.reshape(-1, 3)
    o = np.asarray(origin, np.float64)
    best = np.full(len(d), np.inf)
    which = np.full(len(d), -1)
    for index, (point, normal, bounds) in enumerate(_PLANES):
        n = normal / np.linalg.norm(normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((point - o) @ n) / (d @ n)
        t = np.where(np.isfinite(t) & (t > 1e-9), t, np.inf)
        if bounds is not None:
            a, b, half_a, half_b = bounds
            hit = o + d * np.where(np.isfinite(t), t, 0.0)[:, None] - point
            along_a, along_b = hit @ (a / np.linalg.norm(a)), hit @ (b / np.linalg.norm(b))
            inside = (np.abs(along_a) <= half_a) & (np.abs(along_b) <= half_b)
            t = np.where(inside, t, np.inf)
        which = np.where(t < best, index, which)
        best = np.minimum(best, t)
    points = (o + d * np.where(np.isfinite(best), best, np.nan)[:, None]).reshape(shape)
    return (points, which.reshape(shape[:-1])) if surfaces else points


def texture(points) -> np.ndarray:
    """uint8 RGB of world points (a 0.3 m checker shaded by height; pale blue sky where NaN)."""
    p = np.asarray(points, np.float64)
    sky = ~np.isfinite(p).all(axis=-1)
    q = np.nan_to_num(p)
    cells = np.floor(q / 0.3).astype(np.int64).sum(axis=-1) % 2
    shade = np.clip(q[..., 2] / 3.0, 0.0, 1.0)
    rgb = np.stack([50 + 160 * cells, 60 + 150 * shade, 190 - 110 * cells], axis=-1)
    rgb[sky] = (150, 190, 240)
    return rgb.astype(np.uint8)


def rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Camera-to-world rotation whose columns are the camera's right, down and forward axes (OpenCV) in the z-up
    world: looking along world +y, turned left by ``yaw`` about world z, tilted up by ``pitch``, then rolled
    clockwise by ``roll`` about the optical axis."""
    yaw, pitch, roll = np.radians([yaw_deg, pitch_deg, roll_deg])
    level = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # right = +x, down = −z, forward = +y
    turn = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(pitch), -np.sin(pitch)], [0.0, np.sin(pitch), np.cos(pitch)]])
    spin = np.array([[np.cos(roll), -np.sin(roll), 0.0], [np.sin(roll), np.cos(roll), 0.0], [0.0, 0.0, 1.0]])
    return turn @ level @ tilt @ spin


def pose(position, yaw_deg, pitch_deg, roll_deg) -> np.ndarray:
    """4×4 camera-to-world (OpenCV camera axes, z-up world)."""
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation(yaw_deg, pitch_deg, roll_deg), position
    return out


# Two cameras that differ in all six degrees of freedom: x, y and height, yaw, pitch and roll.
POSES = (pose([-0.5, -2.0, 1.6], 6.0, -9.0, 4.0), pose([0.6, -1.2, 1.1], -8.0, 6.0, -10.0))


def pixel_grid(height: int, width: int, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) index arrays of every ``step``-th pixel."""
    rows, cols = np.mgrid[0:height:step, 0:width:step]
    return rows, cols


def adapter_points(sample, rows, cols) -> np.ndarray:
    """World points (…×3) of pixels (row, col) from the adapter's depth, K and pose, with pixel centres at
    u = col, v = row (the project's convention, `curate.sample`); camera frame if the sample has no pose."""
    k = sample.intrinsics
    z = sample.depth[rows, cols].astype(np.float64)
    camera = np.stack([(cols - k[0, 2]) / k[0, 0] * z, (rows - k[1, 2]) / k[1, 1] * z, z], axis=-1)
    if sample.cam_to_world is None:
        return camera
    return camera @ sample.cam_to_world[:3, :3].T + sample.cam_to_world[:3, 3]


def adapter_pixels(sample, world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, planar z) of world points (N×3) in the adapter's camera (its pose and K)."""
    w2c = np.linalg.inv(sample.cam_to_world)
    camera = world @ w2c[:3, :3].T + w2c[:3, 3]
    k = sample.intrinsics
    u = k[0, 0] * camera[:, 0] / camera[:, 2] + k[0, 2]
    v = k[1, 1] * camera[:, 1] / camera[:, 2] + k[1, 2]
    return u, v, camera[:, 2]


def camera_rays(c2w, u, v, fx, fy, cx, cy) -> np.ndarray:
    """World directions (…×3) of rays through image positions (u, v) of a pinhole camera in OpenCV axes with
    pose ``c2w``: the camera direction ((u − cx)/fx, (v − cy)/fy, 1), in whatever pixel coordinates the caller's
    source uses for u, v and cx, cy."""
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(np.asarray(u, np.float64))], axis=-1)
    return d @ np.asarray(c2w)[:3, :3].T


def to_camera(c2w, world) -> np.ndarray:
    """World points (…×3) in the camera frame of ``c2w`` (OpenCV axes)."""
    c2w = np.asarray(c2w)
    return (world - c2w[:3, 3]) @ c2w[:3, :3]


def assert_points(sample, truth, atol: float, where=None, centre=(0.0, 0.0, 0.0)) -> None:
    """The adapter's point at every pixel where ``truth`` (H×W×3: world points, or camera points if the sample
    has no pose) is finite, and ``where`` holds, equals it to ``atol`` times the point's distance from the true
    camera ``centre``."""
    h, w = sample.depth.shape
    rows, cols = pixel_grid(h, w)
    keep = np.isfinite(truth).all(axis=-1) if where is None else np.isfinite(truth).all(axis=-1) & where
    assert keep.any()
    got = adapter_points(sample, rows[keep], cols[keep])
    scale = np.linalg.norm(truth[keep] - np.asarray(centre), axis=-1, keepdims=True)
    np.testing.assert_allclose(got / scale, truth[keep] / scale, rtol=0, atol=atol)


def visible_from(centre, points) -> np.ndarray:
    """Whether each world point (N×3) is the first surface seen from ``centre``."""
    seen = trace(centre, points - centre)
    return np.linalg.norm(seen - points, axis=-1) < 1e-6 * np.maximum(1.0, np.linalg.norm(points, axis=-1))


def quaternion_wxyz(rotation) -> np.ndarray:
    """(w, x, y, z) of a 3×3 rotation (Hamilton; the largest of the four terms solved first), written out here."""
    r = np.asarray(rotation, np.float64)
    trace = np.trace(r)
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i], q[1 + j], q[1 + k] = s / 4, (r[j, i] + r[i, j]) / s, (r[k, i] + r[i, k]) / s
    return np.array(q)


def depth_seen_at(sample, u, v) -> tuple[np.ndarray, np.ndarray]:
    """The adapter's depth map read at image positions (u, v) (bilinear), and where that reading is meaningful:
    inside the image, with four finite neighbours within 2 % of each other (one surface)."""
    h, w = sample.depth.shape
    c0, r0 = np.floor(u).astype(int), np.floor(v).astype(int)
    inside = (c0 >= 0) & (r0 >= 0) & (c0 < w - 1) & (r0 < h - 1)
    c0, r0 = np.clip(c0, 0, w - 2), np.clip(r0, 0, h - 2)
    d = sample.depth.astype(np.float64)
    corners = np.stack([d[r0, c0], d[r0, c0 + 1], d[r0 + 1, c0], d[r0 + 1, c0 + 1]], axis=-1)
    with np.errstate(invalid="ignore"):
        smooth = inside & np.isfinite(corners).all(-1) & (corners.max(-1) <= 1.02 * corners.min(-1))
    a, b = u - c0, v - r0
    with np.errstate(invalid="ignore"):  # sky (+inf) corners read NaN: never "smooth"
        value = (corners[:, 0] * (1 - a) * (1 - b) + corners[:, 1] * a * (1 - b) + corners[:, 2] * (1 - a) * b
                 + corners[:, 3] * a * b)
    return value, smooth


def assert_depth_seen(sample, u, v, expected_z, seen, minimum: int = 200) -> None:
    """The adapter's depth map, read at the positions (u, v) where the true camera sees the points (``seen``),
    gives their true depth: within 1 % at 99 % of them and 0.2 % in the median (a point exactly on an occlusion
    edge may read the other surface)."""
    depth, smooth = depth_seen_at(sample, u, v)
    use = seen & smooth
    assert use.sum() >= minimum
    error = np.abs(depth[use] / expected_z[use] - 1)
    assert np.mean(error < 1e-2) > 0.99 and np.median(error) < 2e-3, (np.mean(error < 1e-2), np.median(error))


def assert_lands_where_the_source_projects(first, second, rows, cols, source_uvz, seen, *, atol: float,
                                           rtol: float, inside_more_than: int = 300, minimum: int = 200) -> None:
    """The cross-frame check of a posed source. Frame 1's depth at pixels (rows, cols), back-projected with the
    adapter's K and pose and projected with frame 2's, lands where the source's own camera model puts the same
    world points (``source_uvz`` = its u, v and planar z in frame 2): within ``atol`` pixels and ``rtol`` in z,
    over more than ``inside_more_than`` points inside the image. Then frame 2's own depth, where it sees them
    (``seen``, restricted here to those inside), is their depth (`assert_depth_seen`)."""
    u, v, z = source_uvz
    h, w = second.depth.shape
    inside = (u > 0) & (u < w - 1) & (v > 0) & (v < h - 1)
    assert inside.sum() > inside_more_than
    got_u, got_v, got_z = adapter_pixels(second, adapter_points(first, rows, cols))
    np.testing.assert_allclose(np.stack([got_u, got_v], -1)[inside], np.stack([u, v], -1)[inside], atol=atol)
    np.testing.assert_allclose(got_z[inside], z[inside], rtol=rtol)
    assert_depth_seen(second, u, v, z, inside & seen, minimum=minimum)
