"""Lossless depth encodings that any OpenEXR reader reads: encode time and size per option, decoded values checked.

Every option stores the same half (or float32) values and decodes to exactly them: OpenEXR's lossless
compressions (NONE, RLE, ZIPS, ZIP, PIZ) written by the OpenEXR library on one thread, ZIP at other levels
(OpenEXR's process-wide default level, set through its C API where the library exports it), and ZIP written by
`curate.codecs.write_zip_exr` (what the shards use) at libdeflate levels 1, 2, 4 and 6. Newer codecs (ZSTD,
HTJ2K) are left out: readers older than OpenEXR 3.4 cannot open them. Times are medians of alternating rounds,
as ratios to the library's ZIP at its default level measured in the same run; one core.

The maps are synthetic renders (smooth: they compress better than sensor depth) and, where the shared fixtures
are at hand (``--fixtures``, default ``$CURATE_FIXTURES`` or ``../shared/fixtures``), also NYUv2's Kinect and
Taskonomy's rendered depth PNGs (millimetres and 1/512 m), as a second table.

    python bench/depth_codecs.py [--size 640x480] [--frames 12] [--rounds 5] [--precision half]
"""

from __future__ import annotations

import argparse
import ctypes
import io
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import OpenEXR  # noqa: E402

from adapters import synthetic  # noqa: E402
from curate.codecs import decode_depth_exr, read_image_file, write_zip_exr  # noqa: E402

COMPRESSIONS = ("NO", "RLE", "ZIPS", "ZIP", "PIZ")


def zip_level_setter():
    """OpenEXR's ``exr_set_default_zip_compression_level`` from the loaded module, or None."""
    try:
        setter = ctypes.CDLL(OpenEXR.__file__).exr_set_default_zip_compression_level
    except (OSError, AttributeError):
        return None
    setter.argtypes = [ctypes.c_int]
    return setter


def encode(pixels: np.ndarray, compression: str) -> bytes:
    buf = io.BytesIO()
    header = {"compression": getattr(OpenEXR, f"{compression}_COMPRESSION"), "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"Z": pixels}).write(buf)
    return buf.getvalue()


def fixture_depths(root: str) -> list[np.ndarray]:
    """NYUv2 (uint16 mm) and Taskonomy (uint16, 1/512 m) depth PNGs from the shared fixtures, in metres."""
    found = []
    for rel, scale in (("nyuv2/depth/sync_depth_00000.png", 1e-3),
                       ("taskonomy/point_202_view_5_domain_depth_zbuffer.png", 1 / 512)):
        path = os.path.join(root, rel)
        if os.path.exists(path):
            found.append(read_image_file(path).astype(np.float32) * np.float32(scale))
    return found


def measure(frames: list[np.ndarray], rounds: int, label: str) -> None:
    setter = zip_level_setter()
    variants = [(c, -1) for c in COMPRESSIONS]
    if setter is not None:
        variants += [("ZIP", level) for level in (1, 2, 6, 9)]
    variants += [("ours ZIP", level) for level in (1, 2, 4, 6)]
    times: dict[tuple[str, int], list[float]] = {v: [] for v in variants}
    sizes: dict[tuple[str, int], int] = {}
    for _ in range(rounds):
        for compression, level in variants:
            if setter is not None and compression != "ours ZIP":
                setter(level)
            started = time.perf_counter()
            if compression == "ours ZIP":
                blobs = [write_zip_exr(d, level=level) for d in frames]
            else:
                blobs = [encode(d, compression) for d in frames]
            times[(compression, level)].append((time.perf_counter() - started) / len(frames))
            sizes[(compression, level)] = sum(map(len, blobs)) // len(frames)
            assert all(np.array_equal(decode_depth_exr(b), d.astype(np.float32), equal_nan=True)
                       for b, d in zip(blobs, frames, strict=True)), (compression, level)
    if setter is not None:
        setter(-1)
    reference = statistics.median(times[("ZIP", -1)])
    print(f"{label}; decoded values identical for every option")
    print(f"{'option':18s} {'encode ms':>10s} {'vs ZIP':>8s} {'KiB':>9s} {'vs ZIP':>8s}")
    for compression, level in variants:
        t = statistics.median(times[(compression, level)])
        name = f"{compression}" + ("" if level < 0 else f" level {level}")
        print(f"{name:18s} {1000 * t:10.2f} {t / reference:7.2f}× {sizes[(compression, level)] / 1024:9.1f} "
              f"{sizes[(compression, level)] / sizes[('ZIP', -1)]:7.2f}×")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--precision", choices=("half", "float32"), default="half")
    parser.add_argument("--fixtures", default=os.environ.get("CURATE_FIXTURES") or os.path.join(
        os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "..", "shared", "fixtures"))
    args = parser.parse_args()
    OpenEXR.set_global_thread_count(0)
    dtype = np.float16 if args.precision == "half" else np.float32
    options = {**synthetic.OPTIONS, "resolutions": [args.size], "frames_per_scene": 4,
               "scenes": (args.frames + 3) // 4}
    frames = [s.depth for u in synthetic.list_units("", options) for s in synthetic.read_unit("", u, options)]
    measure([d.astype(dtype) for d in frames[:args.frames]], args.rounds,
            f"{args.frames} synthetic depth maps at {args.size}, {args.precision}, one thread")
    real = fixture_depths(args.fixtures)
    if real:
        measure([d.astype(dtype) for d in real], args.rounds,
                f"\n{len(real)} sensor/rendered depth maps from {args.fixtures} (NYUv2, Taskonomy), {args.precision}")


if __name__ == "__main__":
    main()
