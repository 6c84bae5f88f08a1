"""Blur: Crete et al.'s re-blur ratio ("blur effect"), worst of four directions, at a fixed working size.

For each direction the image's gradient is compared with the gradient of a copy re-blurred by an 11-pixel box
along that direction: ``B = |Σ s − Σ max(0, s − s_blur)| / Σ s`` (0 = sharp, 1 = fully blurred). It is a ratio
of gradient sums, so flat, textureless regions add little to either sum and sharp plain renders are not punished
(variance of the Laplacian is; see filters-and-focal.md §1). The four directions are the two image axes and the
two axes of the central half rotated by 45°, so motion blur at any angle shows in one of them; ``spread`` (max −
min) is large under motion blur. Same values as ``skimage.measure.blur_effect(h_size=11)`` on each axis, to
float64's rounding, computed exactly in int16 with OpenCV (`crete_blur`).

A second, depth-aware vote catches isotropic (defocus) blur, which the ratio sees less well: on pixels where
the depth jumps by more than 5 % and the 7×7 intensity range exceeds 12 levels, the image gradient over the local
range (Sobel ÷ 8) is 0.5 for an ideal step edge and falls as blur grows; ``edge_sharpness`` is its 90th
percentile over ``edge_pixels`` such pixels (filters-and-focal.md §1, "depth-edge sharpness").

Scores: ``b4`` (worst direction), ``spread``, ``edge_sharpness``, ``edge_pixels``. Reasons: ``blur_high``
(b4 > ``max``), ``blur_motion`` (b4 > ``motion_max`` with a directional spread > ``motion_spread``),
``blur_defocus`` (edge_sharpness < ``min_edge_sharpness`` over at least ``min_edge_pixels``). A sample with no
gradient at all (a constant image) scores NaN and is left to the exposure filter.
"""

from __future__ import annotations

import math

import numpy as np

from curate.geometry import percentile
from filters._image import working_gray

NAME = "blur"
# Calibrated at the 320 px working size on the labelled check set (tests/filters/checkset.py): sharp renders,
# textured or plain, score b4 ≤ 0.43 and edge sharpness ≥ 0.35; 15 px motion blur (7.5 px at working size)
# scores b4 ≥ 0.53, defocus σ ≥ 3 px edge sharpness ≤ 0.26. filters-and-focal.md measured sharp photos at
# b4 ≤ 0.46 and recommends 0.65 to reject, 0.55 to suspect, at 512 px where the same blur scores higher.
THRESHOLDS = {
    "max": 0.52,
    "motion_max": 0.50,
    "motion_spread": 0.2,
    "min_edge_sharpness": 0.28,
    "min_edge_pixels": 200,
}
H_SIZE = 11


def crete_blur(gray: np.ndarray, h_size: int = H_SIZE, gradients: tuple | None = None) -> list[float]:
    """Blur effect along rows (axis 0) and columns (axis 1) of a grey image; NaN where there is no gradient.

    Exact: skimage's ``blur_effect`` (skimage/measure/_blur_effect.py) to float64's rounding, in int16 arithmetic,
    except that no gradient at all gives NaN here (skimage's ε floor makes it 1).
    The sharp gradient is the uint8 image's 3×3 Sobel (``gradients`` = `cv2.spatialGradient`'s (∂x, ∂y) if the
    caller has them). The re-blurred image is the window sum of ``h_size`` (odd) pixels over ``h_size``, so its
    Sobel along the axis is ``Sobel(sums) / h_size``, and ``sums[i + 1] − sums[i − 1]`` telescopes to the four
    pixels ``g[i + r + 1] + g[i + r] − g[i − r] − g[i − r − 1]`` (r = h_size // 2, the image reflected beyond its
    edge as ``scipy.ndimage`` and ``cv2.BORDER_REFLECT`` do), smoothed 1-2-1 across the axis. Then
    ``Σ max(0, |sharp| − |Sobel(sums)| / h_size)`` is an integer over ``h_size``, and each direction's ratio a
    quotient of whole numbers, rounded once. (The float32 re-blur it replaces was within 4·10⁻⁷ of it.)"""
    import cv2

    if h_size % 2 != 1 or not 1 <= h_size <= 31:  # 31·1020 is int16's last safe multiple of a Sobel
        raise ValueError(f"h_size must be odd, 1 … 31, got {h_size}")
    gx, gy = cv2.spatialGradient(gray) if gradients is None else gradients
    return [_reblur_ratio(gray, gy, 0, h_size), _reblur_ratio(gray, gx, 1, h_size)]


def _reblur_ratio(gray: np.ndarray, sharp: np.ndarray, axis: int, h_size: int) -> float:
    """One direction of `crete_blur`; ``sharp`` is the Sobel along ``axis``. Like skimage, it sums over the
    interior: rows and columns 2 … n − 2."""
    import cv2

    if min(gray.shape) < 4:
        return math.nan
    r, n, m, across = h_size // 2, gray.shape[axis], gray.shape[1 - axis], 1 - axis
    pad = (r + 1, r + 1, 0, 0) if axis == 0 else (0, 0, r + 1, r + 1)
    padded = cv2.copyMakeBorder(gray, *pad, cv2.BORDER_REFLECT)  # padded[k] = gray[k − r − 1] along the axis
    pairs = cv2.add(_span(padded, axis, 1, None), _span(padded, axis, 0, -1), dtype=cv2.CV_16S)
    # pairs[k] = gray[k − r − 1] + gray[k − r], so sums[i + 1] − sums[i − 1] = pairs[i + 2r + 1] − pairs[i]
    step = cv2.subtract(_span(pairs, axis, 2 * r + 3, 2 * r + n), _span(pairs, axis, 2, n - 1))  # i = 2 … n − 2
    halves = cv2.add(_span(step, across, 1, m - 1), _span(step, across, 2, m))  # step[j] + step[j + 1]
    reblurred = cv2.add(_span(halves, across, 0, -1), _span(halves, across, 1, None))  # 1-2-1, j = 2 … m − 2
    inner = sharp[2:-1, 2:-1]
    m1 = cv2.norm(inner, cv2.NORM_L1)  # Σ |sharp|, a whole number
    if m1 == 0:
        return math.nan
    scaled = np.multiply(np.abs(inner), np.int16(h_size))  # ≤ 1020·h_size
    # Σ max(0, x) = (Σ x + Σ |x|) / 2, x = h_size·|sharp| − |Sobel(sums)|: whole numbers, exact in float64
    lost = (h_size * m1 - cv2.norm(reblurred, cv2.NORM_L1) + cv2.norm(scaled, np.abs(reblurred), cv2.NORM_L1)) / 2
    return abs(h_size * m1 - lost) / (h_size * m1)


def _span(array: np.ndarray, axis: int, start: int, stop: int | None) -> np.ndarray:
    """``array[start:stop]`` along ``axis`` (0 or 1) of a 2-D array, as a view."""
    return array[start:stop] if axis == 0 else array[:, start:stop]


def rotated_centre(gray: np.ndarray, degrees: float = 45.0) -> np.ndarray:
    """The central half (width/2 × height/2) of the image turned by ``degrees`` about its centre."""
    import cv2

    h, w = gray.shape
    matrix = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), degrees, 1.0)
    matrix[:, 2] -= [w / 4, h / 4]  # move the output window onto the central half
    return cv2.warpAffine(gray, matrix, (max(w // 2, 1), max(h // 2, 1)), flags=cv2.INTER_LINEAR)


def depth_edge_sharpness(gray: np.ndarray, depth: np.ndarray, gradients: tuple | None = None) -> tuple[float, int]:
    """(90th percentile of |∇I| / local range on textured depth edges, number of such pixels); ``gradients``: the
    grey image's `cv2.spatialGradient` (the int16 3×3 Sobel, OpenCV's default border), if at hand."""
    import cv2

    h, w = gray.shape
    z = nearest_resize(depth, (h, w))
    # a depth jump of more than 5 % between horizontal or vertical neighbours (NaN compares false)
    jump = np.zeros((h, w), np.uint8)
    jump[:, :-1] = cv2.absdiff(z[:, 1:], z[:, :-1]) > 0.05 * cv2.min(z[:, 1:], z[:, :-1])
    jump[:-1, :] |= cv2.absdiff(z[1:, :], z[:-1, :]) > 0.05 * cv2.min(z[1:, :], z[:-1, :])
    kernel = np.ones((7, 7), np.uint8)
    local_range = cv2.subtract(cv2.dilate(gray, kernel), cv2.erode(gray, kernel))
    where = np.flatnonzero((jump > 0) & (local_range > 12))
    count = int(where.size)
    if count == 0:
        return math.nan, 0
    gx, gy = cv2.spatialGradient(gray) if gradients is None else gradients
    gx, gy = (g.ravel().take(where).astype(np.float32) for g in (gx, gy))
    # Sobel of uint8 gives integers, so gx² + gy² (< 2²⁴) is exact in float32 and its square root correctly
    # rounded. cv2.magnitude is not: its SIMD square root is approximate and which elements get it depends on
    # where the output buffer happens to lie, so the same image scored differently from run to run (issue 16).
    magnitude = np.sqrt(gx * gx + gy * gy)
    ratio = magnitude / (8.0 * local_range.ravel().take(where).astype(np.float32))
    return percentile(ratio, 90), count


def nearest_resize(depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)``: output pixel (i, j) takes input pixel
    (⌊i·H/h⌋, ⌊j·W/w⌋). When both sides shrink by whole factors that is every k-th row and column, taken as a
    strided copy (a quarter of the resize's time at 640×480 → 320×240)."""
    import cv2

    (height, width), (h, w) = depth.shape, shape
    if (height, width) == (h, w):
        return depth
    if height % h == 0 and width % w == 0:
        return np.ascontiguousarray(depth[:: height // h, :: width // w])
    return cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)


def score(sample, thresholds: dict) -> dict[str, float]:
    gray = working_gray(sample.rgb)
    nan = {"b4": math.nan, "spread": math.nan, "edge_sharpness": math.nan, "edge_pixels": 0.0}
    if min(gray.shape) < 16:
        return nan
    import cv2

    gradients = cv2.spatialGradient(gray)  # shared by the re-blur ratio and the edge vote
    directions = crete_blur(gray, gradients=gradients) + crete_blur(rotated_centre(gray))
    if any(math.isnan(v) for v in directions):
        return nan
    sharpness, count = depth_edge_sharpness(gray, sample.depth, gradients)
    return {"b4": max(directions), "spread": max(directions) - min(directions),
            "edge_sharpness": sharpness, "edge_pixels": float(count)}


def decide(scores: dict[str, float], thresholds: dict) -> str | None:
    if scores["b4"] > thresholds["max"]:
        return "blur_high"
    if scores["b4"] > thresholds["motion_max"] and scores["spread"] > thresholds["motion_spread"]:
        return "blur_motion"
    if scores["edge_pixels"] >= thresholds["min_edge_pixels"] and (
            scores["edge_sharpness"] < thresholds["min_edge_sharpness"]):
        return "blur_defocus"
    return None
