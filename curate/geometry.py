"""Camera geometry in numpy, in the conventions of `curate.sample`.

- Pixel (row i, column j) has its centre at u = j, v = i (OpenCV).
- Camera axes: x right, y down, z forward. Depth is planar z; ``NaN`` = unknown, ``+inf`` = sky.
- K is a 3×3 pinhole matrix in pixels. "Normalised" K is MoGe's convention (its ``meta.json`` intrinsics): utils3d
  at the commit MoGe pins (EasternJournalist/utils3d@3fab839, ``utils3d/numpy/transforms.py`` lines 363–399,
  ``normalize_intrinsics(..., pixel_convention='integer-center')``) puts image coordinates in [0, 1] from the
  top-left image corner to the bottom-right one, pixel (i, j) at ((j + 0.5)/W, (i + 0.5)/H) (``uv_map``,
  ``utils3d/numpy/maps.py`` line 68), so ``K_n = [[1/W, 0, 0.5/W], [0, 1/H, 0.5/H], [0, 0, 1]] · K``: fx_n = fx/W,
  cx_n = (cx + 0.5)/W. A centred camera (cx = (W − 1)/2) has cx_n = 0.5 exactly, the centre MoGe's own model
  assumes (microsoft/MoGe ``moge/model/v2.py`` line 266).
- Resizing an image by (sx, sy) maps fx → sx·fx and cx → sx·(cx + 0.5) − 0.5 (pixel edges scale, centres
  follow); cropping at (x0, y0) maps cx → cx − x0, cy → cy − y0.
"""

from __future__ import annotations

import math

import numpy as np

# ----------------------------------------------------------------------------------------------------- rays


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (u, v), each H×W float64: u = column, v = row."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return u, v


def ray_directions(intrinsics: np.ndarray, height: int, width: int, *, unit: bool = False) -> np.ndarray:
    """H×W×3 camera-frame ray through each pixel centre: K⁻¹[u, v, 1] (z = 1), or unit length if ``unit``."""
    u, v = pixel_grid(height, width)
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)
    if unit:
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return rays


def depth_to_points(depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """H×W planar depth → H×W×3 camera-frame points (float64). NaN stays NaN; +inf gives ±inf/NaN entries."""
    rays = ray_directions(intrinsics, *depth.shape)
    with np.errstate(invalid="ignore"):
        return rays * depth[..., None].astype(np.float64)


def points_to_depth(points: np.ndarray) -> np.ndarray:
    """Camera-frame points (…×3) → planar depth (their z)."""
    return points[..., 2]


def depth_to_ray_distance(depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Planar z → distance from the camera centre along each pixel's ray (same dtype as ``depth``)."""
    norm = np.linalg.norm(ray_directions(intrinsics, *depth.shape), axis=-1)
    return (depth * norm).astype(depth.dtype)


def ray_distance_to_depth(distance: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Distance from the camera centre along each pixel's ray → planar z (same dtype as ``distance``)."""
    norm = np.linalg.norm(ray_directions(intrinsics, *distance.shape), axis=-1)
    return (distance / norm).astype(distance.dtype)


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4×4 rigid transform to …×3 points."""
    return points @ transform[:3, :3].T + transform[:3, 3]


# ----------------------------------------------------------------------------------------------- intrinsics


def make_intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """A float64 pinhole K."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def focal_to_fov(focal: float, size: float) -> float:
    """Field of view in degrees spanned by ``size`` pixels at focal ``focal`` pixels (pixel edges to edges)."""
    return math.degrees(2.0 * math.atan(size / (2.0 * focal)))


def fov_to_focal(fov_deg: float, size: float) -> float:
    """Focal length in pixels that gives ``fov_deg`` degrees over ``size`` pixels."""
    return size / (2.0 * math.tan(math.radians(fov_deg) / 2.0))


def _pixels_to_uv(width: int, height: int) -> np.ndarray:
    """The 3×3 map from our pixel coordinates (centres at integers) to MoGe's uv (corners at 0 and 1)."""
    return np.array([[1.0 / width, 0.0, 0.5 / width], [0.0, 1.0 / height, 0.5 / height], [0.0, 0.0, 1.0]])


def normalize_intrinsics(intrinsics: np.ndarray, width: int, height: int) -> np.ndarray:
    """K in pixels → MoGe's normalised K (module docstring): fx/W, fy/H, (cx + 0.5)/W, (cy + 0.5)/H."""
    return _pixels_to_uv(width, height) @ intrinsics.astype(np.float64)


def denormalize_intrinsics(normalized: np.ndarray, width: int, height: int) -> np.ndarray:
    """MoGe's normalised K → K in pixels of a width×height image: fx_n·W, cx_n·W − 0.5 (inverse of
    `normalize_intrinsics`)."""
    return np.linalg.inv(_pixels_to_uv(width, height)) @ normalized.astype(np.float64)


def focal_summary(intrinsics: np.ndarray, width: int, height: int) -> dict[str, float]:
    """The focal length in the three forms the project reports: pixels, fx/width, horizontal FOV (degrees)."""
    fx, fy = float(intrinsics[0, 0]), float(intrinsics[1, 1])
    return {
        "fx": fx,
        "fy": fy,
        "cx": float(intrinsics[0, 2]),
        "cy": float(intrinsics[1, 2]),
        "fx_norm": fx / width,
        "hfov_deg": focal_to_fov(fx, width),
        "vfov_deg": focal_to_fov(fy, height),
    }


# The project's focal bins: 40 log bins of fx / width over [0.25, 4] (horizontal FOV ≈ 127° … 14°).
FOCAL_BIN_EDGES = np.geomspace(0.25, 4.0, 41)


def focal_bin_index(fx_norm: np.ndarray) -> np.ndarray:
    """Bin (0 … 39) of each fx / width; values outside [0.25, 4] fall in the edge bins."""
    edges = FOCAL_BIN_EDGES
    return np.clip(np.searchsorted(edges, fx_norm, side="right") - 1, 0, len(edges) - 2)


def resize_intrinsics(intrinsics: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by factors (sx, sy): f → s·f, c → s·(c + 0.5) − 0.5."""
    k = intrinsics.astype(np.float64).copy()
    k[0, 0] *= sx
    k[1, 1] *= sy
    k[0, 2] = sx * (k[0, 2] + 0.5) - 0.5
    k[1, 2] = sy * (k[1, 2] + 0.5) - 0.5
    return k


def crop_intrinsics(intrinsics: np.ndarray, x0: int, y0: int) -> np.ndarray:
    """K of the crop whose top-left pixel is (column x0, row y0) of the original."""
    k = intrinsics.astype(np.float64).copy()
    k[0, 2] -= x0
    k[1, 2] -= y0
    return k


def resize(
    rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize rgb (area when shrinking 2× or more, else bilinear) and depth (nearest: depth is never
    interpolated across edges), updating K."""
    import cv2

    h0, w0 = depth.shape
    # Area averaging only pays when shrinking by 2× or more (and is OpenCV's slow path otherwise).
    strong_shrink = width * 2 <= w0 and height * 2 <= h0
    rgb_out = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA if strong_shrink else cv2.INTER_LINEAR)
    depth_out = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST_EXACT)
    return rgb_out, depth_out, resize_intrinsics(intrinsics, width / w0, height / h0)


def crop(
    rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, x0: int, y0: int, width: int, height: int,
    *, copy: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crop a window of width×height whose top-left pixel is (x0, y0), updating K (views if not ``copy``)."""
    h0, w0 = depth.shape
    if x0 < 0 or y0 < 0 or x0 + width > w0 or y0 + height > h0:
        raise ValueError(f"crop ({x0}, {y0}, {width}×{height}) is outside the {w0}×{h0} image")
    window = (slice(y0, y0 + height), slice(x0, x0 + width))
    if copy:
        return rgb[window].copy(), depth[window].copy(), crop_intrinsics(intrinsics, x0, y0)
    return rgb[window], depth[window], crop_intrinsics(intrinsics, x0, y0)


# ----------------------------------------------------------------------------------------------- projection


def project_points(points: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame N×3 points → (u, v, z): pixel coordinates of their images and their planar depth."""
    z = points[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics[0, 0] * points[:, 0] / z + intrinsics[0, 2]
        v = intrinsics[1, 1] * points[:, 1] / z + intrinsics[1, 2]
    return u, v, z


def splat_depth(
    u: np.ndarray, v: np.ndarray, z: np.ndarray, height: int, width: int, *, min_depth: float = 1e-6
) -> np.ndarray:
    """Sparse H×W depth from points at pixel positions (u, v) with depth z: nearest point wins per pixel.

    A point lands in the pixel whose centre is nearest (round u, v); points behind the camera
    (z < ``min_depth``), non-finite, or outside the image are dropped. Pixels with no point are NaN.
    """
    cols = np.floor(u + 0.5)
    rows = np.floor(v + 0.5)
    keep = np.isfinite(z) & (z >= min_depth) & np.isfinite(cols) & np.isfinite(rows)
    keep &= (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    flat = rows[keep].astype(np.int64) * width + cols[keep].astype(np.int64)
    depth = np.full(height * width, np.nan, dtype=np.float32)
    np.fmin.at(depth, flat, z[keep].astype(np.float32))  # the nearest point per pixel; fmin passes NaN over
    return depth.reshape(height, width)


def project_to_depth(points: np.ndarray, intrinsics: np.ndarray, height: int, width: int) -> np.ndarray:
    """Z-buffered projection of camera-frame N×3 points into a sparse H×W planar depth map (NaN = no point)."""
    u, v, z = project_points(points, intrinsics)
    return splat_depth(u, v, z, height, width)


# ------------------------------------------------------------------------------------------- undistortion


def undistort_image(
    image: np.ndarray,
    intrinsics: np.ndarray,
    distortion: np.ndarray,
    new_intrinsics: np.ndarray | None = None,
    *,
    nearest: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Resample a distorted image (OpenCV's k1 k2 p1 p2 [k3 …] model) to a pinhole camera.

    Returns (image, K_new). ``K_new`` defaults to the input K (same size). Use ``nearest`` for depth, masks
    and labels, which must not be interpolated.
    """
    import cv2

    h, w = image.shape[:2]
    k_new = intrinsics.astype(np.float64) if new_intrinsics is None else new_intrinsics.astype(np.float64)
    map_x, map_y = cv2.initUndistortRectifyMap(
        intrinsics.astype(np.float64), np.asarray(distortion, np.float64), None, k_new, (w, h), cv2.CV_32FC1
    )
    interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    border_value = np.nan if image.dtype.kind == "f" else 0
    out = cv2.remap(image, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=border_value)
    return out, k_new


def undistort_pixels(
    u: np.ndarray, v: np.ndarray, intrinsics: np.ndarray, distortion: np.ndarray, new_intrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Move pixel positions measured in the distorted image to where they fall in the undistorted one."""
    import cv2

    pts = np.stack([u, v], axis=-1).reshape(-1, 1, 2).astype(np.float64)
    out = cv2.undistortPoints(
        pts, intrinsics.astype(np.float64), np.asarray(distortion, np.float64), P=new_intrinsics
    )
    return out[:, 0, 0].reshape(np.shape(u)), out[:, 0, 1].reshape(np.shape(v))


# ---------------------------------------------------------------------------------------------------- poses


def quaternion_to_matrix(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """3×3 rotation of a (w, x, y, z) quaternion (normalised first; Hamilton convention)."""
    q = np.array([qw, qx, qy, qz], np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def pose_matrix(rotation: np.ndarray, translation) -> np.ndarray:
    """4×4 rigid transform from a 3×3 rotation and a translation."""
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def interpolate_pose(times: np.ndarray, quaternions: np.ndarray, translations: np.ndarray, t: float) -> np.ndarray:
    """4×4 pose at time t from timestamped (w, x, y, z) quaternions and translations: linear in translation,
    spherical-linear in rotation between the two nearest samples (clamped at the ends)."""
    i = int(np.searchsorted(times, t))
    if i <= 0 or i >= len(times):
        j = 0 if i <= 0 else len(times) - 1
        return pose_matrix(quaternion_to_matrix(*quaternions[j]), translations[j])
    t0, t1 = float(times[i - 1]), float(times[i])
    a = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
    q0, q1 = quaternions[i - 1] / np.linalg.norm(quaternions[i - 1]), quaternions[i] / np.linalg.norm(quaternions[i])
    if np.dot(q0, q1) < 0:
        q1 = -q1
    angle = math.acos(min(1.0, float(np.dot(q0, q1))))
    if angle < 1e-9:
        q = q0
    else:
        q = (math.sin((1 - a) * angle) * q0 + math.sin(a * angle) * q1) / math.sin(angle)
    return pose_matrix(quaternion_to_matrix(*q), (1 - a) * translations[i - 1] + a * translations[i])


# ------------------------------------------------------------------------------------------ depth statistics


def percentiles(values: np.ndarray, q: list[float] | tuple[float, ...]) -> list[float]:
    """``np.percentile(values, q)`` (its default ``linear`` method), to the last bit, for finite values, in a
    fraction of its time on the 16k–64k depth probes the filters and the manifest take per sample: the two order
    statistics around each virtual index ``(n − 1)·q/100`` are selected one rank at a time (`_select`; numpy's
    own partition at several ranks at once took twice a sort's time, a sort 1.5× the selections) and interpolated
    as numpy's ``_lerp`` does (numpy/lib/_function_base_impl.py, ``_QuantileMethods['linear']``,
    ``_get_indexes``, ``_lerp``). Equal values are alike, so where −0 and +0 meet at a rank either may come
    back, as from numpy. NaN in the values goes to numpy itself."""
    work = np.array(values, copy=True).ravel()
    fractions = np.true_divide(np.asarray(q, dtype=np.float64), 100).tolist()
    if not work.size or np.isnan(work.max()) or not all(0 <= f <= 1 for f in fractions):
        return [float(v) for v in np.percentile(work, q)]  # numpy's own answer, or its error
    return _interpolate(work, 0, work.size, fractions)


def finite_percentiles(values: np.ndarray, q: list[float] | tuple[float, ...]) -> list[float] | None:
    """`percentiles` of the finite values alone (NaN and ±inf left out, as ``values[np.isfinite(values)]``
    would), None when there is none. The infinities and NaN are counted, not removed: selection ranks them
    −inf, the finite values, +inf, NaN, so the finite values are the ranks between the counts."""
    fractions = np.true_divide(np.asarray(q, dtype=np.float64), 100).tolist()
    if not all(0 <= f <= 1 for f in fractions):
        return [float(v) for v in np.percentile(values, q)]  # numpy's error
    work = np.array(values, copy=True).ravel()  # contiguous: a strided probe took 12× as long to reduce
    if not work.size:
        return None
    low, high = float(work.min()), float(work.max())  # NaN if any value is NaN
    below = int(np.count_nonzero(work == -np.inf)) if not low > -np.inf else 0
    above = int(np.count_nonzero(work == np.inf)) if not high < np.inf else 0
    above += int(np.count_nonzero(np.isnan(work))) if math.isnan(high) else 0
    if below + above == work.size:
        return None
    return _interpolate(work, below, work.size - above, fractions)


def _interpolate(work: np.ndarray, first: int, end: int, fractions: list[float]) -> list[float]:
    """numpy's linear percentiles of the ranks ``first … end − 1`` of the flat array ``work`` (which it
    reorders), each fraction in [0, 1]; the arithmetic is numpy's, element for element: the virtual index and
    weight in float64, the step between the two order statistics in the values' dtype, the result in float64."""
    n = end - first
    spans = []
    for fraction in fractions:
        virtual = (n - 1) * fraction
        if virtual >= n - 1:  # numpy takes the last value twice, with its index −1 in the weight
            spans.append((n - 1, n - 1, virtual + 1))
        else:
            previous = math.floor(virtual)
            spans.append((previous, previous + 1, virtual - previous))
    ranked = _select(work, sorted({first + rank for span in spans for rank in span[:2]}))
    result = []
    for previous, following, gamma in spans:
        low, high = ranked[first + previous], ranked[first + following]
        step = float(high - low)
        result.append(float(high) - step * (1 - gamma) if gamma >= 0.5 else float(low) + step * gamma)
    return result


def order_statistics(values: np.ndarray, ranks: list[int]) -> dict[int, np.generic]:
    """The values at the given ranks (0-based, ascending, distinct) of the sorted flat array, as numpy scalars,
    without sorting it (`_select` on a copy). NaN ranks last, as numpy sorts it."""
    return _select(np.array(values, copy=True).ravel(), ranks)


def _select(work: np.ndarray, ranks: list[int]) -> dict[int, np.generic]:
    """`order_statistics` of the flat array ``work``, reordering it: it is partitioned (numpy's vectorised
    selection) at the wanted ranks, each within the span its neighbours left, except a rank just above a pivot,
    which is the smallest value between that pivot and the next."""
    pivots: list[int] = []
    for rank in ranks:
        if not pivots or pivots[-1] != rank - 1:
            pivots.append(rank)
    _partition(work, pivots, 0, work.size)
    found = {rank: work[rank] for rank in pivots}
    for rank in ranks:
        if rank not in found:  # rank − 1 is a pivot: the smallest value between it and the next pivot
            following = next((p for p in pivots if p > rank), work.size)
            found[rank] = np.fmin.reduce(work[rank:following])  # NaN (ranked last) only if all there are NaN
    return found


def _partition(work: np.ndarray, pivots: list[int], start: int, stop: int) -> None:
    """Put the value of each rank in ``pivots`` (all within [start, stop)) at its place, every value before it
    no larger and every value after it no smaller, touching only ``work[start:stop]``."""
    if not pivots:
        return
    _partition_ranks(_ordered_as_integers(work), pivots, start, stop)


def _ordered_as_integers(work: np.ndarray) -> np.ndarray:
    """``work`` itself, or, when it is float32 or float64 with no sign bit set anywhere (no negative number, no
    −0, no negative NaN), its bits as int32 / int64: for such floats the integers' order is the numbers' (+inf
    above them, the NaNs above +inf, as numpy sorts them), and numpy partitions integers with its vectorised
    (x86-simd-sort) selection, which it does not use for floats: 0.35× the time on a 77k-value depth probe."""
    integer = {np.dtype(np.float32): np.int32, np.dtype(np.float64): np.int64}.get(work.dtype)
    if integer is None or not work.size:
        return work
    bits = work.view(integer)
    return bits if bits.min() >= 0 else work


def _partition_ranks(work: np.ndarray, pivots: list[int], start: int, stop: int) -> None:
    """`_partition` on an array whose dtype numpy orders as the values are to be ordered."""
    if not pivots:
        return
    middle = len(pivots) // 2
    rank = pivots[middle]
    work[start:stop].partition(rank - start)
    _partition_ranks(work, pivots[:middle], start, rank)
    _partition_ranks(work, pivots[middle + 1:], rank + 1, stop)


def percentile(values: np.ndarray, q: float) -> float:
    """``np.percentile(values, q)`` for one percentile given as a Python number, to the last bit, as `percentiles`
    computes it; numpy interpolates a scalar ``q`` in the values' own dtype (its ``weak_q``: float32 values give
    a float32 result), a list in float64."""
    values = np.asarray(values).ravel()
    ordered = np.sort(_ordered_as_integers(values)).view(values.dtype)
    if not ordered.size or np.isnan(ordered[-1]) or not 0 <= q <= 100:
        return float(np.percentile(ordered, q))  # numpy's own answer, or its error
    virtual = (ordered.size - 1) * np.true_divide(q, 100)
    if virtual >= ordered.size - 1:
        return float(ordered[-1])
    previous = int(np.floor(virtual))
    gamma = float(virtual - previous)
    low, high = ordered[previous], ordered[previous + 1]
    step = high - low
    return float(high - step * (1 - gamma) if gamma >= 0.5 else low + step * gamma)


def shrink_area(image: np.ndarray, long_side: int) -> np.ndarray:
    """A uint8 H×W or H×W×C image shrunk by area averaging so that its long side is ``long_side`` (never
    enlarged): to ``round(w·s) × round(h·s)``, s = long_side / max(h, w), as one ``cv2.INTER_AREA`` resize would
    give, but by exact halvings (OpenCV's vectorised 2×2 average) while both sides are even and at least twice
    the target, then one INTER_AREA step from there. One resize from 1920×1280 straight to 320 px took 2.4 ms on
    a grey image and 5.6 ms on a colour one (OpenCV's general area path); this takes a fifth to a half. Where the
    target is one exact halving away (640×480 → 320×240) the result is the one resize's, pixel for pixel.
    Otherwise it is a slightly different area filter: the last step weighs each 2ᵏ×2ᵏ block that a target
    pixel's edge cuts as a whole, and each halving rounds, so on detail at the finest scale a pixel differs from
    the one resize's by a few levels (on 1920×1280 renders, 0.4–0.8 levels on average)."""
    import cv2

    h, w = image.shape[:2]
    scale = long_side / max(h, w)
    if scale >= 1:
        return image
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    while image.shape[1] % 2 == 0 and image.shape[0] % 2 == 0 and image.shape[1] >= 2 * size[0] \
            and image.shape[0] >= 2 * size[1]:
        image = cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2), interpolation=cv2.INTER_AREA)
    if (image.shape[1], image.shape[0]) != size:
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image
