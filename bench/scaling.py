"""Scaling of `curate run`: local workers, Ray's overhead per task, and the peak memory of a worker.

1. **Workers.** `curate run --source synthetic` (default resolutions, one unit per task) with 1, 2 and 4 local
   workers and 1, 2 and 4 Ray workers, each at two corpus sizes (N and 2N scenes). The marginal rate ΔN / Δt
   cancels the fixed start cost (spawning workers, starting Ray), which is printed apart. Target: 2 local workers
   ≥ 1.9× one (on a machine with 2 free cores). Each round runs every configuration in turn and ratios are
   medians of per-round ratios, so a VM whose speed drifts during the bench moves numerator and denominator alike.
   Each round also measures what two CPU-bound processes get together against one alone (`core_capacity`, 2.0
   on two free cores), printed beside the speedup: a VM's second vCPU is not always a free core.
2. **Ray's overhead per task** at each worker count: workers × (Δt_ray − Δt_local) / Δtasks, the wall time each
   task costs Ray beyond the local pool (scheduling, shipping the task and its marker, a worker's first
   imports amortised), and its share of a task of the default ``run.units_per_task``: reported. On a small
   machine it is mostly Ray's own processes (GCS, raylet, log monitor, dashboard agent) taking CPU from the
   workers, and it swings by hundreds of ms per task between runs on a 2-core VM. What a task costs Ray on a
   cluster, where those processes do not share the workers' cores, is taken with tasks that only sleep
   (``--dispatch``: warm workers, the real config and task shipped, a marker back), which CPU contention barely
   disturbs. Target, on that figure at 1, 2 and 4 workers: < 5 % of a default task.
3. **Peak memory of a worker** (this process runs the tasks: ``--workers 1``) on 2048×1550 frames (the size of
   Argoverse 2's ring cameras) read by the folder source, with 2 and with 20 samples per task: the peak RSS
   above the worker's own baseline (the interpreter with every library a task uses loaded and initialised by a
   run on one tiny frame, measured just before the real run). Targets: flat in samples per task (within 10 %),
   and ≤ 3× the raw arrays of one frame (RGB uint8 + depth float32 = 22.2 MB, so 66.7 MB).

    python bench/scaling.py [--scenes 8] [--rounds 3] [--skip-ray] [--skip-memory] [--dispatch]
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

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FRAMES = 8  # synthetic frames per scene (its default): a unit
RAW_FRAME_MB = (2048 * 1550 * 3 + 2048 * 1550 * 4) / 1e6


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")}


def curate_run(out: str, workers: int, scenes: int, *extra: str) -> float:
    """Wall seconds of one `curate run --source synthetic` in a fresh process, one scene per task."""
    command = [sys.executable, "-m", "curate.cli", "run", "--source", "synthetic", "--out", out,
               "--workers", str(workers), "--set", f"synthetic.scenes={scenes}", "--set", "run.units_per_task=1",
               *extra]
    started = time.perf_counter()
    subprocess.run(command, cwd=REPO, env=_env(), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - started


ROUNDS = 3
_SPIN = ("import time\nt = time.perf_counter()\nx = 0\nfor i in range(20_000_000):\n    x += i\n"
         "print(time.perf_counter() - t)")


def core_capacity() -> float:
    """How many cores' worth two CPU-bound processes get here now: 2 × (one loop's seconds alone) ÷ (the slower
    of two run together); 2.0 on two free cores. A VM whose second vCPU is busy elsewhere gives less, and no
    pool can beat it."""
    def spins(n: int) -> float:
        procs = [subprocess.Popen([sys.executable, "-c", _SPIN], stdout=subprocess.PIPE, text=True) for _ in range(n)]
        return max(float(p.communicate()[0]) for p in procs)

    return 2 * spins(1) / spins(2)


def marginals(directory: str, configs: dict[str, tuple[int, tuple[str, ...]]], scenes: int, rounds: int = ROUNDS
              ) -> tuple[dict[str, list[tuple[float, float]]], list[float]]:
    """Per config (name → workers, extra flags), per round: (seconds per extra scene, fixed start seconds), from a
    run of ``scenes`` and one of ``2 × scenes`` scenes; and each round's `core_capacity`, taken before its runs.
    Every round runs every config in turn, so a machine that slows down or speeds up during the bench (a VM's
    neighbours) shifts all configs of that round alike: figures are medians over the rounds, and ratios the
    medians of each round's own ratio."""
    pairs: dict[str, list[tuple[float, float]]] = {name: [] for name in configs}
    capacities: list[float] = []
    for r in range(rounds):
        capacities.append(core_capacity())
        for name, (workers, extra) in configs.items():
            small = curate_run(f"{directory}/{name}-{r}-1", workers, scenes, *extra)
            large = curate_run(f"{directory}/{name}-{r}-2", workers, 2 * scenes, *extra)
            per_scene = (large - small) / scenes
            pairs[name].append((per_scene, small - scenes * per_scene))
    return pairs, capacities


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def workers_and_ray(directory: str, scenes: int, with_ray: bool, rounds: int = ROUNDS) -> tuple[bool, float]:
    """Print the local and Ray figures; (targets met, seconds of a default task on one worker)."""
    from curate.config import BASE_DEFAULTS

    counts = (1, 2, 4)
    configs = {f"local{w}": (w, ()) for w in counts}
    if with_ray:
        configs.update({f"ray{w}": (w, ("--executor", "ray")) for w in counts})
    runs, capacities = marginals(directory, configs, scenes, rounds)

    def median(name: str, field: int = 0) -> float:
        return statistics.median(pair[field] for pair in runs[name])

    def per_round(f) -> float:
        return statistics.median(f(r) for r in range(rounds))

    print(f"curate run --source synthetic, {scenes} and {2 * scenes} scenes of {FRAMES} frames, one scene per task; "
          f"{rounds} rounds, each running every configuration in turn")
    one = median("local1")
    for w in counts:
        speed = per_round(lambda r, w=w: runs["local1"][r][0] / runs[f"local{w}"][r][0])
        print(f"local, {w} worker(s): {FRAMES / median(f'local{w}'):7.1f} samples/s   {speed:.2f}×   "
              f"(fixed start {median(f'local{w}', 1):4.1f} s)")
    speedup = per_round(lambda r: runs["local1"][r][0] / runs["local2"][r][0])
    passed = speedup >= 1.9
    capacity = statistics.median(capacities)
    print(f"2 local workers vs 1: {speedup:.2f}×   target ≥ 1.90  {verdict(passed)}   (two CPU-bound processes got "
          f"{capacity:.2f}× one here, same rounds: {speedup / capacity:.2f} of what the cores gave"
          f"{'; the machine did not have 2 free cores' if capacity < 1.9 else ''})")
    per_task = one  # one worker's seconds for one unit (a scene)
    units = BASE_DEFAULTS["run.units_per_task"]
    if not with_ray:
        return passed, units * per_task
    print(f"a unit (scene) takes {per_task:.2f} s on one worker; the default task is run.units_per_task = {units} "
          f"units = {units * per_task:.2f} s")
    cores = len(os.sched_getaffinity(0))
    print(f"Ray end to end on this machine ({cores} cores, shared with Ray's own processes; reported, the target is "
          "judged on the dispatch figures below):")
    for w in counts:
        # each task's extra wall time on its worker, against the local pool of the same round
        overhead = per_round(lambda r, w=w: w * (runs[f"ray{w}"][r][0] - runs[f"local{w}"][r][0]))
        share = max(overhead, 0.0) / (units * per_task + max(overhead, 0.0))
        print(f"ray, {w} worker(s): {FRAMES / median(f'ray{w}'):7.1f} samples/s   "
              f"{median(f'local{w}') / median(f'ray{w}'):.2f} of local   overhead {overhead * 1000:6.1f} ms/task = "
              f"{100 * share:4.1f} % of a default task   "
              f"(fixed start {median(f'ray{w}', 1):4.1f} s vs {median(f'local{w}', 1):4.1f} s local)")
    return passed, units * per_task


SLEEP = 0.25


def _sleeping_task(cfg_dict: dict, task: dict, progress=None) -> dict:
    time.sleep(SLEEP)
    return {"task": task["task"], "counts": {}}


def dispatch_overhead(workers: int, count: int = 12) -> float:
    """Ray's wall seconds per task beyond the sleep itself, in one warm local Ray instance of ``workers`` CPUs:
    workers × (t − ⌈count / workers⌉ × sleep) / count for a batch of ``count × workers`` tasks, after a first
    batch that starts the Ray workers."""
    import ray

    from curate.config import resolve
    from curate.executor import run_tasks

    cfg_dict = resolve("synthetic", "unused").to_dict()
    tasks = [{"task": i, "units": [f"room_{i:04d}"]} for i in range(count * workers)]
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        run_tasks(_sleeping_task, cfg_dict, tasks[:workers], workers, executor="ray")  # workers start: not timed
        started = time.perf_counter()
        run_tasks(_sleeping_task, cfg_dict, tasks, workers, executor="ray")
        seconds = time.perf_counter() - started
    finally:
        ray.shutdown()
    return workers * (seconds - count * SLEEP) / len(tasks)


def dispatch(default_task_seconds: float | None) -> bool:
    """Print Ray's dispatch overhead at 1, 2 and 4 workers; True when each is < 5 % of a default task (or when
    there is no default task to compare with)."""
    print(f"Ray dispatch, warm workers, tasks that sleep {SLEEP} s (the real config and task shipped, a marker "
          "back):")
    passed = True
    for w in (1, 2, 4):
        per_task = dispatch_overhead(w)
        share = ""
        if default_task_seconds is not None:
            fraction = max(per_task, 0) / (default_task_seconds + max(per_task, 0))
            passed &= fraction < 0.05
            share = f" = {100 * fraction:4.1f} % of a default task   target < 5 %  {verdict(fraction < 0.05)}"
        print(f"  {w} worker(s): {per_task * 1000:6.1f} ms per task{share}")
    return passed


MEMORY_PROBE = """
import json, sys
from curate.cli import main
def rss_mb(field):
    for line in open("/proc/self/status"):
        if line.startswith(field):
            return int(line.split()[1]) / 1000
frames, out, per_task, tiny = sys.argv[1:5]
def run(root, out, per_task):
    sys.argv = ["curate", "run", "--source", "folder", "--root", root, "--out", out, "--workers", "1",
                "--set", f"folder.samples_per_unit={per_task}"]
    try:
        main()
    except SystemExit:
        pass
run(tiny, out + "-warm", 1)  # one tiny frame: every library loaded and initialised
baseline = rss_mb("VmRSS:")
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")  # reset the peak (VmHWM) to the current RSS
run(frames, out, per_task)
print(json.dumps({"baseline": baseline, "peak": rss_mb("VmHWM:")}))
"""


def _export(samples, root: str) -> None:
    from adapters.folder import write_sample

    for i, s in enumerate(samples):
        write_sample(f"{root}/{i:03d}", s.rgb, s.depth, {
            "intrinsics": s.intrinsics, "cam_to_world": s.cam_to_world, "gravity": s.gravity,
            "label_type": s.label_type, "metric": s.metric, "domain": s.domain, "scene": s.scene})


def memory(directory: str) -> bool:
    from adapters import synthetic

    root, tiny = f"{directory}/frames", f"{directory}/tiny"
    options = {**synthetic.OPTIONS, "resolutions": ["2048x1550"], "scenes": 3, "frames_per_scene": 7}
    _export([s for _, s in zip(range(20), (s for u in synthetic.list_units("", options)
                                           for s in synthetic.read_unit("", u, options)), strict=False)], root)
    _export(list(synthetic.read_unit("", "room_0000", {**options, "resolutions": ["64x48"],
                                                       "frames_per_scene": 1})), tiny)
    above = {}
    for per_task in (2, 20):
        result = subprocess.run([sys.executable, "-c", MEMORY_PROBE, root, f"{directory}/mem{per_task}",
                                 str(per_task), tiny], cwd=REPO, env=_env(), capture_output=True, text=True,
                                check=True)
        figures = json.loads(result.stdout.strip().splitlines()[-1])
        above[per_task] = figures["peak"] - figures["baseline"]
        print(f"worker, 2048x1550 frames, {per_task:2d} samples per task: baseline {figures['baseline']:6.1f} MB, "
              f"peak {figures['peak']:6.1f} MB, {above[per_task]:5.1f} MB above it")
    flat = above[20] <= 1.1 * above[2]
    bounded = max(above.values()) <= 3 * RAW_FRAME_MB
    print(f"peak above baseline, 20 vs 2 samples per task: {above[20] / above[2]:.2f}×   target ≤ 1.10  "
          f"{verdict(flat)}")
    print(f"peak above baseline vs one frame's raw arrays ({RAW_FRAME_MB:.1f} MB): "
          f"{max(above.values()) / RAW_FRAME_MB:.2f}×   target ≤ 3.00  {verdict(bounded)}")
    return flat and bounded


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=ROUNDS, help="pairs of runs per figure (their median)")
    parser.add_argument("--skip-ray", action="store_true")
    parser.add_argument("--skip-memory", action="store_true")
    parser.add_argument("--dispatch", action="store_true", help="only Ray's dispatch overhead with sleeping tasks")
    args = parser.parse_args()
    if args.dispatch:
        dispatch(None)
        return
    with tempfile.TemporaryDirectory() as directory:
        passed, default_task = workers_and_ray(directory, args.scenes, not args.skip_ray, args.rounds)
        if not args.skip_ray:
            passed &= dispatch(default_task)
        if not args.skip_memory:
            passed &= memory(directory)
    print("PASS" if passed else "FAIL")


if __name__ == "__main__":
    main()
