"""The point-map schema: one `Sample` is one image with its geometry.

Conventions (every adapter produces exactly these; every consumer may rely on them):

- ``key``: ``source/scene/camera/frame``, characters ``[A-Za-z0-9_-/]`` only (no dots: WebDataset splits a
  member name into key and extension at the first dot), stable across runs.
- ``rgb``: uint8 H×W×3, RGB channel order (never BGR), sRGB.
- ``depth``: float32 H×W, **planar z** along the optical axis (never the distance to the camera centre);
  metres when ``metric`` is true, otherwise relative units. ``NaN`` = unknown, ``+inf`` = sky / infinitely far.
  Finite values are ≥ 0; ``-inf`` is not allowed.
- ``intrinsics``: float64 3×3 pinhole K in pixels of *this* image: ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
  Pixel (row i, column j) has its centre at u = j, v = i (OpenCV). Distorted images are undistorted first.
- ``cam_to_world``: float64 4×4 or None, camera axes OpenCV (x right, y down, z forward), world frame of the
  source.
- ``gravity``: float64 3-vector or None: the unit "down" direction in the camera frame.
- ``label_type``: ``synthetic`` | ``sfm`` | ``lidar`` (picks the Stage-1 losses).
- ``metric``: depth is in metres.
- ``domain``: indoor | outdoor | driving | in-the-wild | object.
- ``lineage``: original file paths (relative to the source root) with sizes, and the adapter version.

The point map is derived, never stored: ``points = depth * K⁻¹ [u, v, 1]ᵀ`` (see `curate.geometry`).
"""

from __future__ import annotations

import re
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np

LABEL_TYPES = ("synthetic", "sfm", "lidar")
DOMAINS = ("indoor", "outdoor", "driving", "in-the-wild", "object")
KEY_PATTERN = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


class SampleError(ValueError):
    """A sample breaks the schema; the message names the key, the field and the problem."""


@dataclass(slots=True)
class Sample:
    key: str
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    label_type: str
    metric: bool
    source: str
    scene: str
    domain: str
    cam_to_world: np.ndarray | None = None
    gravity: np.ndarray | None = None
    lineage: dict[str, Any] = field(default_factory=dict)

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    def validate(self) -> Sample:
        """Raise `SampleError` naming the key, field and problem if the sample breaks the schema."""
        _check_key(self.key)
        fail = _failer(self.key)
        _check_rgb(self.rgb, fail)
        _check_depth(self.depth, self.rgb.shape[:2], fail)
        _check_intrinsics(self.intrinsics, fail)
        _check_optional_matrix("cam_to_world", self.cam_to_world, fail)
        _check_gravity(self.gravity, fail)
        if self.label_type not in LABEL_TYPES:
            fail("label_type", f"{self.label_type!r} is not one of {', '.join(LABEL_TYPES)}")
        if self.domain not in DOMAINS:
            fail("domain", f"{self.domain!r} is not one of {', '.join(DOMAINS)}")
        if not isinstance(self.metric, (bool, np.bool_)):
            fail("metric", f"must be a bool, got {type(self.metric).__name__}")
        for name in ("source", "scene"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                fail(name, "must be a non-empty string")
        if not isinstance(self.lineage, dict):
            fail("lineage", f"must be a dict, got {type(self.lineage).__name__}")
        return self


def _failer(key: str):
    def fail(field_name: str, problem: str) -> None:
        raise SampleError(f"{key}: {field_name}: {problem}")

    return fail


def _check_key(key: Any) -> None:
    if not isinstance(key, str) or not KEY_PATTERN.match(key):
        raise SampleError(
            f"{key!r}: key: only [A-Za-z0-9_-] separated by '/' is allowed (no dots, no empty parts)"
        )


def _check_rgb(rgb: Any, fail) -> None:
    if not isinstance(rgb, np.ndarray):
        fail("rgb", f"must be a numpy array, got {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        fail("rgb", f"dtype must be uint8, got {rgb.dtype}")
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0:
        fail("rgb", f"shape must be H×W×3, got {rgb.shape}")


def _check_depth(depth: Any, image_shape: tuple[int, int], fail) -> None:
    if not isinstance(depth, np.ndarray):
        fail("depth", f"must be a numpy array, got {type(depth).__name__}")
    if depth.dtype != np.float32:
        fail("depth", f"dtype must be float32, got {depth.dtype}")
    if depth.shape != tuple(image_shape):
        fail("depth", f"shape {depth.shape} does not match rgb {tuple(image_shape)}")
    census = depth_census(depth)
    negative = census.count_below(0.0)  # NaN compares false, -inf is counted
    if negative:
        if census.neginf:
            fail("depth", "-inf is not allowed (NaN = unknown, +inf = sky)")
        fail("depth", f"{negative} negative values (depth is planar z ≥ 0)")


def _check_intrinsics(k: Any, fail) -> None:
    if not isinstance(k, np.ndarray) or k.shape != (3, 3):
        fail("intrinsics", f"must be a 3×3 array, got {getattr(k, 'shape', type(k).__name__)}")
    if k.dtype != np.float64:
        fail("intrinsics", f"dtype must be float64, got {k.dtype}")
    if not np.isfinite(k).all():
        fail("intrinsics", "has non-finite entries")
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        fail("intrinsics", f"focal lengths must be positive, got fx={k[0, 0]}, fy={k[1, 1]}")
    if k[0, 1] != 0 or k[1, 0] != 0:
        fail("intrinsics", f"not pinhole: skew/off-diagonal entries {k[0, 1]}, {k[1, 0]}")
    if not np.array_equal(k[2], [0.0, 0.0, 1.0]):
        fail("intrinsics", f"bottom row must be [0, 0, 1], got {k[2].tolist()}")


# ``np.allclose(a, b, atol=…)`` is ``|a − b| ≤ atol + 1e-5·|b|`` element-wise; spelled out here with its
# tolerances precomputed, since the function's own overhead was most of a sample's validation (0.1 ms a pose).
_BOTTOM_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_BOTTOM_ROW_TOLERANCE = 1e-8 + 1e-5 * _BOTTOM_ROW
_IDENTITY = np.eye(3)
_ORTHONORMAL_TOLERANCE = 1e-5 + 1e-5 * _IDENTITY


def _check_optional_matrix(name: str, m: Any, fail) -> None:
    if m is None:
        return
    if not isinstance(m, np.ndarray) or m.shape != (4, 4) or m.dtype != np.float64:
        fail(name, f"must be a float64 4×4 array or None, got {getattr(m, 'shape', type(m).__name__)}")
    if not np.isfinite(m).all():
        fail(name, "has non-finite entries")
    if not (np.abs(m[3] - _BOTTOM_ROW) <= _BOTTOM_ROW_TOLERANCE).all():
        fail(name, f"bottom row must be [0, 0, 0, 1], got {m[3].tolist()}")
    rotation = m[:3, :3]
    orthonormal = (np.abs(rotation @ rotation.T - _IDENTITY) <= _ORTHONORMAL_TOLERANCE).all()
    if not orthonormal or np.linalg.det(rotation) < 0:
        fail(name, "rotation part is not a proper rotation")


def _check_gravity(g: Any, fail) -> None:
    if g is None:
        return
    if not isinstance(g, np.ndarray) or g.shape != (3,) or not np.isfinite(g).all():
        fail("gravity", f"must be a finite 3-vector or None, got {getattr(g, 'shape', type(g).__name__)}")
    if abs(np.linalg.norm(g) - 1.0) > 1e-5:
        fail("gravity", f"must be a unit vector, has norm {np.linalg.norm(g):.6f}")


@dataclass(slots=True)
class FrameError:
    """An adapter's report that one frame could not be read; the run records it as an ``error`` row."""

    key: str
    reason: str
    scene: str = ""


class DepthCensus:
    """The counts that validation, the filters and the manifest ask of one depth map, each taken once.

    At 1920×1280 one pass over a map costs about 0.5 ms, and a sample used to take some fifteen (negative
    values, any depth, NaN, sky, finite, below and above the depth range, twice). The census takes three (the
    NaN count and NaN-ignoring ``np.fmin`` / ``np.fmax`` reductions), one more per infinity present, and answers
    threshold counts from the extremes when they settle them (``count_below(t)`` is 0 when the smallest value is
    ≥ t), counting only when they do not. Every answer equals the direct count.

    ``low`` / ``high``: the smallest and largest value, infinities included, NaN ignored (NaN when all are
    NaN). ``finite`` excludes NaN and ±inf; ``sky`` counts +inf. The map must not change in place once counted
    (nothing does: the depth-range transform makes a new array)."""

    __slots__ = ("_depth", "size", "low", "high", "nan", "sky", "neginf", "finite", "_counts")

    def __init__(self, depth: np.ndarray) -> None:
        self._depth = weakref.ref(depth)
        self._counts: dict[tuple[str, float], int] = {}
        self.size = int(depth.size)
        flat = depth.reshape(-1)
        self.low = float(np.fmin.reduce(flat)) if self.size else float("nan")
        self.high = float(np.fmax.reduce(flat)) if self.size else float("nan")
        self.nan = self.size - int(np.count_nonzero(depth == depth))  # NaN ≠ NaN
        self.sky = int(np.count_nonzero(depth == np.inf)) if self.high == np.inf else 0
        self.neginf = int(np.count_nonzero(depth == -np.inf)) if self.low == -np.inf else 0
        self.finite = self.size - self.nan - self.sky - self.neginf

    def describes(self, depth: np.ndarray) -> bool:
        return self._depth() is depth

    def count_below(self, threshold: float) -> int:
        """Values < ``threshold`` (-inf included, NaN never)."""
        if not self.low < threshold:
            return 0
        return self._count("<", threshold)

    def count_finite_above(self, threshold: float) -> int:
        """Finite values > ``threshold`` (a finite number; +inf is sky, not counted)."""
        if not self.high > threshold:
            return 0
        return self._count(">", threshold) - self.sky

    def _count(self, op: str, threshold: float) -> int:
        key = (op, float(threshold))
        if key not in self._counts:
            depth = self._depth()
            if depth is None:
                raise RuntimeError("the depth map of this census is gone")
            self._counts[key] = int(np.count_nonzero(depth < threshold if op == "<" else depth > threshold))
        return self._counts[key]


_last_census: DepthCensus | None = None


def depth_census(depth: np.ndarray) -> DepthCensus:
    """The `DepthCensus` of a float depth map; the last one is kept (by a weak reference to its map, so no map
    outlives its sample), so the validation, the filters and the manifest row of one sample count once."""
    global _last_census
    if _last_census is None or not _last_census.describes(depth):
        _last_census = DepthCensus(depth)
    return _last_census
