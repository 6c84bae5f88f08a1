"""Scores are a function of the sample alone: not of where its arrays lie in memory, what ran before in the
process, or how many threads the numeric libraries have (issue 16, item 13)."""

import math

import cv2
import numpy as np

import filters
from curate.config import resolve
from curate.sample import Sample
from filters import blur
from filters._image import working_gray


def textured_sample(seed: int, height: int = 240, width: int = 320) -> Sample:
    """Blocky texture over a depth map with steps, so that many depth edges are textured."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 256, (height // 8, width // 8, 3), dtype=np.uint8)
    rgb = cv2.resize(blocks, (width, height), interpolation=cv2.INTER_LINEAR)
    depth = np.repeat(np.repeat(rng.uniform(1.0, 9.0, (height // 16, width // 16)), 16, 0), 16, 1)
    k = np.array([[width, 0.0, (width - 1) / 2], [0.0, width, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return Sample(f"test/s/cam/{seed:04d}", rgb, depth.astype(np.float32), k, "synthetic", True, "test", "s",
                  "indoor", gravity=np.array([0.0, 1.0, 0.0]))


def exact_edge_sharpness(gray: np.ndarray, depth: np.ndarray) -> float:
    """The documented score, every step exactly rounded: float64 Sobel magnitude rounded once to float32."""
    h, w = gray.shape
    z = depth.astype(np.float64)
    jump = np.zeros((h, w), bool)
    jump[:, :-1] = np.abs(z[:, 1:] - z[:, :-1]) > 0.05 * np.minimum(z[:, 1:], z[:, :-1])
    jump[:-1, :] |= np.abs(z[1:, :] - z[:-1, :]) > 0.05 * np.minimum(z[1:, :], z[:-1, :])
    kernel = np.ones((7, 7), np.uint8)
    local_range = cv2.dilate(gray, kernel).astype(np.int32) - cv2.erode(gray, kernel)
    edges = jump & (local_range > 12)
    gx = cv2.Sobel(gray, cv2.CV_64F, 1, 0, ksize=3)[edges]
    gy = cv2.Sobel(gray, cv2.CV_64F, 0, 1, ksize=3)[edges]
    magnitude = np.sqrt(gx * gx + gy * gy).astype(np.float32)
    return float(np.percentile(magnitude / (8 * local_range[edges]).astype(np.float32), 90))


def test_edge_sharpness_is_the_exactly_rounded_value():
    for seed in range(16):
        sample = textured_sample(seed)
        gray = working_gray(sample.rgb)
        got, count = blur.depth_edge_sharpness(gray, sample.depth)
        assert count > 1000
        assert got == exact_edge_sharpness(gray, sample.depth), seed


def _scores_after(sample, values, clutter_bytes: int, keep: list) -> dict:
    keep.append(np.ones(clutter_bytes, np.uint8))  # moves where the next (heap-sized) arrays are allocated
    return filters.evaluate(sample, values)[1]


def test_scores_do_not_depend_on_the_allocator_or_the_thread_count():
    values = resolve("synthetic", "unused").values
    threads = cv2.getNumThreads()
    try:
        for seed in range(8):
            sample = textured_sample(seed, 96, 128)
            keep: list = []
            first = filters.evaluate(sample, values)[1]
            for step, clutter in enumerate((16, 48, 4096 + 32, 24, 1000, 7, 333, 40, 8)):
                cv2.setNumThreads(1 + step % 3)
                again = _scores_after(sample, values, clutter, keep)
                assert again.keys() == first.keys()
                assert all(again[k] == first[k] or (math.isnan(again[k]) and math.isnan(first[k])) for k in first), \
                    {k: (first[k], again[k]) for k in first if again[k] != first[k]}
    finally:
        cv2.setNumThreads(threads)


def test_the_grey_image_of_a_freed_sample_is_never_served_for_a_new_one():
    stale = 0
    for seed in range(12):
        rgb = np.random.default_rng(seed).integers(0, 256, (480, 640, 3), dtype=np.uint8)
        expected = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), (320, 240), interpolation=cv2.INTER_AREA)
        stale += not np.array_equal(working_gray(rgb), expected)
        del rgb  # its id and its memory are free for the next image
    assert stale == 0


def test_the_nearest_shrink_is_opencvs():
    rng = np.random.default_rng(1)
    for (height, width), (h, w) in [((480, 640), (240, 320)), ((1280, 1920), (213, 320)), ((960, 1280), (240, 320)),
                                    ((1550, 2048), (242, 320)), ((9, 7), (3, 7)), ((30, 30), (1, 1)), ((5, 6), (5, 6))]:
        depth = rng.random((height, width)).astype(np.float32)
        expected = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        assert np.array_equal(blur.nearest_resize(depth, (h, w)), expected)
