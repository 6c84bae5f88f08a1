"""Blur: Crete et al.'s re-blur ratio ("blur effect"), worst of four directions, at a fixed working size.

For each direction the image's gradient is compared with the gradient of a copy re-blurred by an 11-pixel box
along that direction: ``B = |Σ s − Σ max(0, s − s_blur)| / Σ s`` (0 = sharp, 1 = fully blurred). It is a ratio
of gradient sums, so flat, textureless regions add little to either sum and sharp plain renders are not punished
(variance of the Laplacian is; see filters-and-focal.md §1). The four directions are the two image axes and the
two axes of the central half rotated by 45°, so motion blur at any angle shows in one of them; ``spread`` (max −
min) is large under motion blur. Same values as ``skimage.measure.blur_effect(h_size=11)`` on each axis, computed
with OpenCV in float32 (about 10× faster).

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

    The sharp gradient is the uint8 image's 3×3 Sobel in int16 (``gradients`` = `cv2.spatialGradient`'s (∂x, ∂y)
    if the caller has them): whole numbers, the float32 Sobel's own inside the border rows and columns that the
    sums leave out, for less than half its cost. The re-blurred image's is a float32 Sobel, as skimage takes it."""
    import cv2

    image = gray.astype(np.float32)
    gx, gy = cv2.spatialGradient(gray) if gradients is None else gradients
    values = []
    for axis in (0, 1):
        dx, dy = (0, 1) if axis == 0 else (1, 0)
        blurred = box_blur(image, np.ones((h_size, 1) if axis == 0 else (1, h_size), np.float32))
        sharp = np.abs(gy if axis == 0 else gx).astype(np.float32)  # |Sobel| ≤ 1020: no int16 overflow
        reblurred = np.abs(cv2.Sobel(blurred, cv2.CV_32F, dx, dy, ksize=3, borderType=cv2.BORDER_REFLECT))
        lost = cv2.max(cv2.subtract(sharp, reblurred), 0.0)
        m1 = cv2.sumElems(sharp[2:-1, 2:-1])[0]  # skimage leaves out the same border rows and columns
        m2 = cv2.sumElems(lost[2:-1, 2:-1])[0]
        values.append(abs(m1 - m2) / m1 if m1 > 0 else math.nan)
    return values


def box_blur(image: np.ndarray, ones: np.ndarray) -> np.ndarray:
    """``cv2.blur(image, (w, h), borderType=cv2.BORDER_REFLECT)`` of a float32 image of whole numbers in
    [0, 255], to the bit, in 0.6× its time; ``ones`` is the h × w kernel of ones, one side 1, the other below
    2¹². The window sums are whole numbers below 2²⁴, so OpenCV's vectorised float32 correlation gets them
    exactly, as the box filter's float64 sums do; the box filter then scales by 1/n in float64 and rounds to
    float32, which for a whole number over n is the correctly rounded quotient that float32 division gives (a
    whole number over n is never within a float64 rounding of a float32 tie)."""
    import cv2

    sums = cv2.filter2D(image, cv2.CV_32F, ones, borderType=cv2.BORDER_REFLECT)
    return np.divide(sums, np.float32(ones.size), out=sums)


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
