"""Training-time augmentations that keep geometry exact: every crop and resize updates K through
`curate.geometry`, and depth is only ever resampled by nearest neighbour (never blended across edges).

- **Crop / resize / aspect / FOV**: a window of aspect ``out_width/out_height × jitter`` is cut at a random place,
  its size a random fraction (``fov_scale``) of the largest such window: a smaller window narrows the field of
  view (fx / width grows), as the paper's FOV augmentation does. The window is resized to the output size; with
  aspect jitter the two axes scale differently and fx ≠ fy, exactly. With ``centre_on_principal_point`` the
  window is centred on the principal point (clamped inside the image) instead of placed at random, so that the
  principal point stays where the source has it — MoGe's training crops keep it at the image centre (they turn
  the camera rather than shift the window), which a model reading directions from the image relies on.
- **Photometric** (image only): brightness / contrast / saturation jitter, occasional Gaussian blur, occasional
  JPEG re-compression through our codec.

`Augment` is a callable ``(sample dict, numpy Generator) -> sample dict`` for `sharding.stream.Stream`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import curate.geometry as geometry
from curate.codecs import decode_rgb, encode_rgb


@dataclass(frozen=True)
class Augment:
    out_width: int = 512
    out_height: int = 384
    fov_scale: tuple[float, float] = (0.6, 1.0)
    aspect_jitter: tuple[float, float] = (0.9, 1.1)
    colour: float = 0.2
    blur_prob: float = 0.1
    jpeg_prob: float = 0.1
    jpeg_quality: tuple[int, int] = (60, 95)
    centre_on_principal_point: bool = False

    def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
        rgb, depth, k = crop_resize(sample["rgb"], sample["depth"], sample["intrinsics"], self.out_width,
                                    self.out_height, rng, self.fov_scale, self.aspect_jitter,
                                    self.centre_on_principal_point)
        rgb = photometric(rgb, rng, self)
        return {**sample, "rgb": rgb, "depth": depth, "intrinsics": k}


def crop_window(width: int, height: int, aspect: float, scale: float, rng: np.random.Generator,
                centre: tuple[float, float] | None = None):
    """(x0, y0, w, h): a window of the given aspect, ``scale`` × the largest that fits, at a random place, or
    centred on ``centre`` = (x, y) in pixels (pixel j's centre at j), clamped inside the image."""
    w0 = min(width, height * aspect)
    w = max(1, min(width, int(round(w0 * scale))))
    h = max(1, min(height, int(round(w / aspect))))
    if centre is not None:
        x0 = int(np.clip(round(centre[0] - (w - 1) / 2), 0, width - w))
        y0 = int(np.clip(round(centre[1] - (h - 1) / 2), 0, height - h))
        return x0, y0, w, h
    x0 = int(rng.integers(0, width - w + 1))
    y0 = int(rng.integers(0, height - h + 1))
    return x0, y0, w, h


def crop_resize(rgb, depth, intrinsics, out_width, out_height, rng, fov_scale=(1.0, 1.0), aspect_jitter=(1.0, 1.0),
                centre_on_principal_point: bool = False):
    """Random crop then resize to out_width × out_height; returns (rgb, depth, K) with K exact."""
    h, w = depth.shape
    aspect = out_width / out_height * math.exp(rng.uniform(*np.log(aspect_jitter)))
    centre = (float(intrinsics[0, 2]), float(intrinsics[1, 2])) if centre_on_principal_point else None
    x0, y0, cw, ch = crop_window(w, h, aspect, rng.uniform(*fov_scale), rng, centre)
    rgb, depth, k = geometry.crop(rgb, depth, intrinsics, x0, y0, cw, ch, copy=False)  # resize makes new arrays
    return geometry.resize(rgb, depth, k, out_width, out_height)


def photometric(rgb: np.ndarray, rng: np.random.Generator, cfg: Augment) -> np.ndarray:
    import cv2

    out = rgb
    if cfg.colour > 0:
        image = rgb.astype(np.float32)
        gain = 1 + rng.uniform(-cfg.colour, cfg.colour)
        contrast = 1 + rng.uniform(-cfg.colour, cfg.colour)
        saturation = 1 + rng.uniform(-cfg.colour, cfg.colour)
        mean = image.mean()
        image = (image - mean) * contrast + mean * gain
        grey = image.mean(axis=2, keepdims=True)
        image = grey + (image - grey) * saturation
        out = np.clip(image + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < cfg.blur_prob:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.5, 1.5))
    if rng.random() < cfg.jpeg_prob:
        out = decode_rgb(encode_rgb(out, "jpg", int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))))
    return out
