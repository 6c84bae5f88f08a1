"""Evaluation benchmarks' cameras: the presets in ``configs/benchmarks.toml``, or read from a benchmark's files.

A benchmark's camera distribution is a list of (fx / width, share) pairs, resolution-independent, plus the
resolution the benchmark is evaluated at (for the pixel-focal view).
"""

from __future__ import annotations

import glob
import json
import os
import tomllib
from dataclasses import dataclass
from importlib import resources

VIEWS = ("eval", "native")


class BenchmarkError(ValueError):
    pass


@dataclass(frozen=True)
class Benchmark:
    name: str
    width: int
    height: int
    cameras: tuple[tuple[float, float], ...]  # (fx / width, share), shares sum to 1
    source: str

    @property
    def fx_norm(self) -> float:
        """The share-weighted mean fx / width."""
        return sum(f * s for f, s in self.cameras)


def presets() -> dict[str, dict]:
    return tomllib.loads(resources.files("configs").joinpath("benchmarks.toml").read_text())


def load_presets(names: list[str], view: str = "eval") -> list[Benchmark]:
    """The named presets at the chosen view (``eval``: as MoGe evaluates; ``native``: the dataset's own)."""
    table = presets()
    if view not in VIEWS:
        raise BenchmarkError(f"--benchmark-view {view!r}: choose one of {', '.join(VIEWS)}")
    unknown = [n for n in names if n not in table]
    if unknown:
        raise BenchmarkError(f"unknown benchmark {unknown[0]!r}; choose from {', '.join(table)}")
    out = []
    for name in names:
        entry, camera = table[name], table[name][view]
        total = sum(share for _, share in camera["cameras"])
        cameras = tuple((fx / camera["width"], share / total) for fx, share in camera["cameras"])
        out.append(Benchmark(entry["name"], camera["width"], camera["height"], cameras, entry["source"]))
    return out


def _resolve(directory: str, relative: str) -> str | None:
    """A file named in an annotation, looked up under ``directory`` by ever shorter suffixes of its path."""
    parts = relative.replace("\\", "/").split("/")
    for start in range(len(parts)):
        candidate = os.path.join(directory, *parts[start:])
        if os.path.isfile(candidate):
            return candidate
    return None


def _image_size(path: str) -> tuple[int, int]:
    import cv2

    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise BenchmarkError(f"{path}: not a readable image")
    return image.shape[1], image.shape[0]


def from_directory(directory: str, name: str | None = None) -> Benchmark:
    """A benchmark's cameras from its own files: ``*annotations*.json`` in the KITTI/NYU style of Metric3D
    (``files: [{cam_in: [fx, fy, cx, cy], rgb: path}]``; entries whose image is absent are skipped), or MoGe
    evaluation folders (``**/meta.json`` with normalised ``intrinsics``)."""
    name = name or os.path.basename(os.path.normpath(directory))
    values: list[float] = []
    size = (0, 0)
    for path in sorted(glob.glob(os.path.join(directory, "*annotations*.json"))):
        with open(path) as f:
            for entry in json.load(f).get("files", []):
                image = _resolve(directory, entry.get("rgb", ""))
                if image is None:
                    continue
                size = _image_size(image)
                values.append(float(entry["cam_in"][0]) / size[0])
    if not values:
        for path in sorted(glob.glob(os.path.join(directory, "**", "meta.json"), recursive=True)):
            with open(path) as f:
                meta = json.load(f)
            if "intrinsics" in meta:
                values.append(float(meta["intrinsics"][0][0]))
                size = (int(meta.get("width", 0)), int(meta.get("height", 0)))
    if not values:
        raise BenchmarkError(f"{directory}: found no annotation json with existing images and no meta.json")
    shares: dict[float, float] = {}
    for v in values:
        shares[round(v, 6)] = shares.get(round(v, 6), 0.0) + 1.0 / len(values)
    return Benchmark(name, size[0], size[1], tuple(sorted(shares.items())), f"files under {directory}")
