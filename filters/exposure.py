"""Exposure: clipped fractions near 0 and 255, median and percentiles of luma, on the 8-bit image as stored.

Entropy is deliberately not used (a correctly exposed plain render has 4 bits, a photo 7.5; filters-and-focal.md
§2), and the clipped-fraction limits are loose because correct photos can have 14 % near-black background.

Scores: ``dark_frac`` (Y ≤ 5), ``bright_frac`` (Y ≥ 250), ``clipped_frac`` (any channel ≥ 250: over-exposure
clips colour channels one by one, so luma alone misses it), ``median``, ``p1``, ``p99`` (luma levels, 0–255).
Reasons: ``exposure_over`` (many bright pixels, or a very bright median, or mostly clipped channels with a bright
median: a blue sky alone clips one channel but keeps the median moderate), ``exposure_under``,
``exposure_low_contrast``.
"""

from __future__ import annotations

import numpy as np

from filters._image import working_gray

NAME = "exposure"
THRESHOLDS = {
    "max_bright_frac": 0.30,
    "max_median": 235.0,
    "max_clipped_frac": 0.5,
    "clipped_median": 180.0,
    "max_dark_frac": 0.50,
    "dark_median": 15.0,
    "dark_p99": 60.0,
    "min_contrast": 12.0,
}


def _percentile(cumulative: np.ndarray, q: float) -> float:
    """The smallest level whose cumulative share reaches ``q`` (a nearest-rank percentile of a histogram)."""
    return float(np.searchsorted(cumulative, q * cumulative[-1], side="left"))


def every_fourth_pixel(rgb: np.ndarray) -> np.ndarray:
    """``rgb[::4, ::4]`` as a contiguous array, each pixel moved as one 3-byte item: numpy's strided copy of
    single bytes took 2.5× as long (0.24 vs 0.10 ms at 640×480, 2.1 vs 0.8 ms at 1920×1280)."""
    h, w, channels = rgb.shape
    if channels != 3 or not rgb.flags.c_contiguous:
        return np.ascontiguousarray(rgb[::4, ::4])
    pixels = rgb.view(np.dtype((np.void, 3))).reshape(h, w)
    return np.ascontiguousarray(pixels[::4, ::4]).view(np.uint8).reshape((h + 3) // 4, (w + 3) // 4, 3)


def score(sample, thresholds: dict) -> dict[str, float]:
    gray = working_gray(sample.rgb)
    import cv2

    probe = every_fourth_pixel(sample.rgb)
    red, green, blue = cv2.split(probe)  # some channel is ≥ 250 exactly where the brightest one is
    clipped = cv2.threshold(cv2.max(cv2.max(red, green), blue), 249, 255, cv2.THRESH_BINARY)[1]
    histogram = cv2.calcHist([gray], [0], None, [256], [0, 256]).ravel()
    cumulative = np.cumsum(histogram)
    total = float(cumulative[-1])
    return {
        "dark_frac": float(cumulative[5]) / total,
        "bright_frac": float(total - cumulative[249]) / total,
        "clipped_frac": cv2.countNonZero(clipped) / clipped.size if clipped.size else 0.0,
        "median": _percentile(cumulative, 0.50),
        "p1": _percentile(cumulative, 0.01),
        "p99": _percentile(cumulative, 0.99),
    }


def decide(scores: dict[str, float], thresholds: dict) -> str | None:
    clipped = (scores["clipped_frac"] > thresholds["max_clipped_frac"]
               and scores["median"] > thresholds["clipped_median"])
    bright = scores["bright_frac"] > thresholds["max_bright_frac"] or scores["median"] > thresholds["max_median"]
    if bright or clipped:
        return "exposure_over"
    dark = scores["median"] < thresholds["dark_median"] and scores["p99"] < thresholds["dark_p99"]
    if scores["dark_frac"] > thresholds["max_dark_frac"] or dark:
        return "exposure_under"
    if scores["p99"] - scores["p1"] < thresholds["min_contrast"]:
        return "exposure_low_contrast"
    return None
