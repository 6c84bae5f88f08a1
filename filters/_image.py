"""What the image filters share: the grey working image, computed once per sample."""

from __future__ import annotations

import numpy as np

from curate.geometry import shrink_area

# filters-and-focal.md recommends 512. 320 keeps all filters within half the codec cost of a 640×480 sample
# (an exact 2× INTER_AREA reduction is OpenCV's fast path; 384 alone cost 0.6 ms to resize), and the re-blur
# ratio barely depends on size (0.40 at 256 px vs 0.41 at 512 px there). The check set is calibrated at 320.
WORKING_LONG_SIDE = 320
# The last (image, long side, grey image). It holds the image itself, so no other array can take its id while it
# is cached: keyed by id alone, a freed image's id and memory were reused by the next one, which then got the
# freed image's grey (`forget` drops it once a sample's filters are done).
_last: tuple[np.ndarray, int, np.ndarray] | None = None


def working_gray(rgb: np.ndarray, long_side: int = WORKING_LONG_SIDE) -> np.ndarray:
    """uint8 luma (BT.601, as OpenCV) of the image, shrunk by area averaging (`curate.geometry.shrink_area`) so
    its long side is at most ``long_side`` (never enlarged). The last result is kept, so several filters of one
    sample pay once."""
    import cv2

    global _last
    if _last is not None and _last[0] is rgb and _last[1] == long_side:
        return _last[2]
    gray = shrink_area(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), long_side)
    _last = (rgb, long_side, gray)
    return gray


def forget() -> None:
    """Drop the kept grey image (and the image it was made from)."""
    global _last
    _last = None
