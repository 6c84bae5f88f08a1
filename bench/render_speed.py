"""`curate render`: seconds per view at 256×192 and 1024×768 (Cycles on CPU), against same-run baselines.

Baselines: starting the Blender venv's Python and importing ``bpy`` (what every job pays once), and, for the
large size, the small size (16× the pixels). Each size renders the same views, one per procedural scene (room,
street, table) at fx / width 0.6, through the real driver (pose checks, render, EXR → folder conversion);
per view is the Blender-side time (checks + render + EXR write), the job total adds process start, scene
building and conversion.

    python bench/render_speed.py [--samples 16] [--threads 2] [--views 3] [--denoise]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from curate import render as R  # noqa: E402

SIZES = ((256, 192), (1024, 768))


def bpy_start() -> float:
    started = time.perf_counter()
    subprocess.run([R.env_python(), "-I", "-c", "import bpy"], check=True, capture_output=True)
    return time.perf_counter() - started


def render_size(directory: str, width: int, height: int, args) -> tuple[float, float, dict]:
    """(mean Blender-side seconds per view, job wall seconds per view, report)."""
    plan = os.path.join(directory, "plan.json")
    with open(plan, "w") as f:
        json.dump({"bands": [{"fx_norm_range": [0.6, 0.6000001], "count": args.views}]}, f)
    started = time.perf_counter()
    report = R.render(plan, "room,street,table", os.path.join(directory, f"{width}x{height}"), samples=args.samples,
                      width=width, height=height, threads=args.threads, device="cpu", denoise=args.denoise,
                      log=lambda *a: None)
    wall = time.perf_counter() - started
    seconds = [v["seconds"] for v in report["views"] if v["status"] == "ok"]
    return statistics.mean(seconds), wall / max(len(seconds), 1), report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--denoise", action="store_true", help="OpenImageDenoise on (off by default)")
    args = parser.parse_args()
    blender = R.check_env()
    start = min(bpy_start() for _ in range(3))
    print(f"Blender {blender}, Cycles CPU, {args.samples} spp, {args.threads} threads, "
          f"denoise {'on' if args.denoise else 'off'}, {args.views} views per size (room, street, table)")
    print(f"baseline: start Python + import bpy            {start:6.2f} s")
    rows = {}
    with tempfile.TemporaryDirectory() as directory:
        for width, height in SIZES:
            per_view, wall, report = render_size(directory, width, height, args)
            rows[width] = per_view
            extra = f"   ratio to {SIZES[0][0]}×{SIZES[0][1]}: {per_view / rows[SIZES[0][0]]:.1f}×" \
                if width != SIZES[0][0] else ""
            print(f"{width}×{height}: {per_view:6.2f} s per view (mean; {per_view / start:.1f}× the bpy start), "
                  f"{wall:6.2f} s per view for the whole job, {report['rendered']} rendered{extra}")


if __name__ == "__main__":
    main()
