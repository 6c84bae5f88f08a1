"""What the image filters share: the grey working image, computed once per sample."""

from __future__ import annotations

import numpy as np

# filters-and-focal.md recommends 512. 320 keeps all filters within half the codec cost of a 640×480 sample
# (an exact 2× INTER_AREA reduction is OpenCV's fast path; 384 alone cost 0.6 ms to resize), and the re-blur
# ratio barely depends on size (0.40 at 256 px vs 0.41 at 512 px there). The check set is calibrated at 320.
WORKING_LONG_SIDE = 320
_last: tuple[tuple, np.ndarray] | None = None


def working_gray(rgb: np.ndarray, long_side: int = WORKING_LONG_SIDE) -> np.ndarray:
    """uint8 luma (BT.601, as OpenCV) of the image, shrunk with INTER_AREA so its long side is at most
    ``long_side`` (never enlarged). The last result is kept, so several filters of one sample pay once."""
    import cv2

    global _last
    tag = (id(rgb), rgb.__array_interface__["data"][0], rgb.shape, long_side)
    if _last is not None and _last[0] == tag:
        return _last[1]
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    h, w = gray.shape
    scale = long_side / max(h, w)
    if scale < 1:
        gray = cv2.resize(gray, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    _last = (tag, gray)
    return gray
