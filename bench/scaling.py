"""Scaling of `curate run` on the synthetic source: 1 and 2 local workers and 2 under local Ray, as ratios to one
worker measured in the same run; and the peak memory of a worker as the samples per task grow 10×.

Each configuration runs at two corpus sizes (N and 2N scenes); the marginal rate ΔN / Δt cancels the fixed start
cost (spawning workers, starting Ray), which is printed apart. Targets: ≥ 1.8× at 2 workers (on a machine with
2 free cores), Ray within 10 % of local at the same worker count, flat peak memory per worker.

    python bench/scaling.py [--scenes 24]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def curate_run(out: str, workers: int, *extra: str) -> tuple[float, float]:
    """(seconds, peak RSS in MB of the largest process below it) of one `curate run` in a fresh process."""
    command = [sys.executable, "-m", "curate.cli", "run", "--source", "synthetic", "--out", out,
               "--workers", str(workers), *extra]
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    started = time.perf_counter()
    subprocess.run(command, cwd=REPO, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seconds = time.perf_counter() - started
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return seconds, max(peak, before) / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=24)
    args = parser.parse_args()
    def sets(scenes):
        return ["--set", f"synthetic.scenes={scenes}", "--set", "synthetic.frames_per_scene=6",
                "--set", "synthetic.resolutions=320x240", "--set", "run.units_per_task=1"]
    def marginal(name, workers, *extra):
        small = curate_run(f"{directory}/{name}-1", workers, *extra, *sets(args.scenes))[0]
        large = curate_run(f"{directory}/{name}-2", workers, *extra, *sets(2 * args.scenes))[0]
        rate = args.scenes * 6 / (large - small)
        return rate, small - args.scenes * 6 / rate

    with tempfile.TemporaryDirectory() as directory:
        one, fixed_one = marginal("one", 1)
        two, fixed_two = marginal("two", 2)
        ray_two, fixed_ray = marginal("ray", 2, "--executor", "ray")
        print(f"{args.scenes * 6} and {args.scenes * 12} samples at 320x240, synthetic source (generation included)")
        print(f"local, 1 worker:   {one:7.1f} samples/s   1.00×   (fixed start {fixed_one:4.1f} s)")
        print(f"local, 2 workers:  {two:7.1f} samples/s   {two / one:.2f}×   (fixed start {fixed_two:4.1f} s; "
              "target ≥ 1.8×)")
        print(f"ray, 2 workers:    {ray_two:7.1f} samples/s   {ray_two / one:.2f}×   (fixed start {fixed_ray:4.1f} s; "
              f"{ray_two / two:.2f} of local at 2 workers, target ≥ 0.9)")
        # peak memory of a worker as a task holds 10× more samples (one process, so the worker is this process)
        small = ["--set", "synthetic.scenes=2", "--set", "synthetic.frames_per_scene=6", "--set",
                 "synthetic.resolutions=640x480", "--set", "run.units_per_task=2"]
        large = ["--set", "synthetic.scenes=20", "--set", "synthetic.frames_per_scene=6", "--set",
                 "synthetic.resolutions=640x480", "--set", "run.units_per_task=20"]
        for name, flags in (("12 samples per task", small), ("120 samples per task", large)):
            code = ("import resource, sys; from curate.cli import main; sys.argv = ['curate', 'run', '--source', "
                    f"'synthetic', '--out', '{directory}/{name[:3].strip()}', '--workers', '1', "
                    f"{', '.join(repr(f) for f in flags)}]\ntry: main()\nexcept SystemExit: pass\n"
                    "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)")
            result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
            print(f"peak memory of the worker, {name}: {result.stdout.split()[-1]} MB")


if __name__ == "__main__":
    main()
