"""Curation throughput against the codec floor, timed in the same run, one worker, at a real frame size.

Two modes (``--mode both`` by default):

- ``task``: the real `run_task` (validate, filters, manifest row with depth statistics, encode, shard write,
  thumbnail, parquet manifest, ``_done`` marker) fed pre-rendered synthetic samples, once without filters (the
  spine's own cost) and once with the default chain. Floor: JPEG q95 + EXR (half, ZIP, written by the OpenEXR
  library) + tar write of the same samples.
- ``process``: what a user pays: ``curate run --source folder --workers 1`` as a fresh process (start-up,
  planning, reading and decoding the files, finalize) on the same samples exported in the folder format
  (``image.png``, float32 ``depth.exr``). Floor: read the files + PNG decode + EXR decode + the task floor above.
  It runs on N and on 2N samples: the ratio at 2N includes the process's fixed costs (interpreter, imports,
  plan, finalize: about a second), the marginal ratio (2N − N) is the per-sample cost a long run pays, and the
  target applies to it.

Rounds alternate between floor and pipeline; each round's ratio floor time / pipeline time is taken, and the
median over rounds is reported (with the rounds' range), in wall-clock time (the target's measure, on a quiet
machine) and in CPU time (user + system, of this process or of the child: steadier on a busy one), beside the
pipeline's median samples/s. Target: ≥ 0.8 with the default filters, in both
modes and at every size (issue 19). Scene generation is not counted (it is timed and printed apart).

    python bench/curate_throughput.py [--size 640x480] [--samples 48] [--rounds 7] [--mode task|process|both]
    python bench/curate_throughput.py --size 1920x1280 --samples 24
"""

from __future__ import annotations

import argparse
import io
import os
import resource
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
import types

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import OpenEXR  # noqa: E402

from adapters import synthetic  # noqa: E402
from adapters.folder import write_sample  # noqa: E402
from curate.config import resolve  # noqa: E402
from curate.executor import single_threaded_libraries  # noqa: E402
from curate.run import plan, prepare_run_dir, run_task  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TARGET = 0.8


class Clock:
    """Wall and CPU seconds (this process and its waited-for children) of the block it times."""

    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), _cpu()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.wall, _cpu() - self.cpu

    @property
    def times(self) -> tuple[float, float]:
        return self.wall, self.cpu


def _cpu() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def generate(n: int, size: str) -> tuple[list, float]:
    options = {**synthetic.OPTIONS, "resolutions": [size], "frames_per_scene": 8, "scenes": (n + 7) // 8}
    started = time.perf_counter()
    samples = [s for u in synthetic.list_units("", options) for s in synthetic.read_unit("", u, options)][:n]
    return samples, time.perf_counter() - started


def reference_exr(depth: np.ndarray) -> bytes:
    """Half-float ZIP EXR as the OpenEXR library writes it by default: the floor's depth encoder."""
    buf = io.BytesIO()
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"Z": depth.astype(np.float16)}).write(buf)
    return buf.getvalue()


def encode_floor(samples, path: str) -> None:
    """JPEG q95 + reference EXR + tar write of every sample."""
    with tarfile.open(path, "w") as tar:
        for s in samples:
            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(s.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
            for name, data in ((f"{s.key}.rgb.jpg", jpg.tobytes()), (f"{s.key}.depth.exr", reference_exr(s.depth))):
                info = tarfile.TarInfo(name)
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))


def task_floor(samples, directory: str) -> tuple[float, float]:
    with Clock() as clock:
        encode_floor(samples, f"{directory}/floor.tar")
    return clock.times


def task_pipeline(samples, directory: str, name: str, sets: tuple[str, ...] = ()) -> tuple[float, float]:
    adapter = types.ModuleType("bench_cached_source")
    adapter.NAME, adapter.OPTIONS = "cached", {}
    adapter.list_units = lambda root, options: ["cached"]
    adapter.read_unit = lambda root, unit, options: iter(samples)
    sys.modules["bench_cached_source"] = adapter
    cfg = resolve("bench_cached_source", f"{directory}/{name}", workers=1, sets=sets)
    tasks = plan(cfg)
    prepare_run_dir(cfg, tasks)
    with Clock() as clock:
        for task in tasks:
            run_task(cfg.to_dict(), task)
    return clock.times


def export(samples, root: str, start: int = 0) -> None:
    """The samples in the folder format, named from ``start`` on (so a second export adds copies)."""
    for i, s in enumerate(samples, start):
        write_sample(f"{root}/{s.scene}/{i:05d}", s.rgb, s.depth, {
            "intrinsics": s.intrinsics, "cam_to_world": s.cam_to_world, "gravity": s.gravity,
            "label_type": s.label_type, "metric": s.metric, "domain": s.domain, "scene": s.scene})


def process_floor(root: str, directory: str) -> tuple[float, float]:
    """Read and decode every exported sample (PNG, float32 EXR), then the task floor on what was decoded."""
    with Clock() as clock:
        _decode_and_encode(root, directory)
    return clock.times


def _decode_and_encode(root: str, directory: str) -> None:
    decoded = []
    for folder in sorted(os.path.join(dp) for dp, _, files in os.walk(root) if "meta.json" in files):
        with open(f"{folder}/image.png", "rb") as f:
            bgr = cv2.imdecode(np.frombuffer(f.read(), np.uint8), cv2.IMREAD_COLOR)
        with open(f"{folder}/depth.exr", "rb") as f:
            depth = OpenEXR.File(io.BytesIO(f.read()), separate_channels=True).channels()["Z"].pixels
        with open(f"{folder}/meta.json", "rb") as f:
            f.read()
        decoded.append(types.SimpleNamespace(key=folder.replace("/", "_"), rgb=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
                                             depth=depth))
    encode_floor(decoded, f"{directory}/process-floor.tar")


def process_pipeline(root: str, out: str) -> tuple[float, float]:
    command = [sys.executable, "-m", "curate.cli", "run", "--source", "folder", "--root", root, "--out", out,
               "--workers", "1"]
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")}
    with Clock() as clock:
        subprocess.run(command, cwd=REPO, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return clock.times


def report(name: str, n: int, floor: list, pipeline: list, target: float | None) -> bool:
    """Print samples/s and the floor/pipeline ratios (wall, its range over the rounds, then CPU); True when the
    wall ratio meets the target. A ratio is the median of the rounds' own ratios, each of a floor and a pipeline
    timed one after the other, so a VM whose speed drifts between rounds moves both sides of each alike."""
    walls = [f[0] / p[0] for f, p in zip(floor, pipeline, strict=True)]
    cpus = [f[1] / p[1] for f, p in zip(floor, pipeline, strict=True)]
    ratio = statistics.median(walls)
    verdict = "" if target is None else f"   target ≥ {target:.2f}  {'PASS' if ratio >= target else 'FAIL'}"
    print(f"{name:44s} {n / statistics.median(t[0] for t in pipeline):8.1f} samples/s   ratio {ratio:.2f} "
          f"({min(walls):.2f}–{max(walls):.2f}; cpu {statistics.median(cpus):.2f}){verdict}")
    return target is None or ratio >= target


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="640x480", help="WIDTHxHEIGHT of every sample")
    parser.add_argument("--samples", type=int, default=48)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--mode", choices=("task", "process", "both"), default="both")
    args = parser.parse_args()
    single_threaded_libraries()  # one worker is one core, as in a worker process
    samples, gen_seconds = generate(args.samples, args.size)
    n = len(samples)
    print(f"{n} samples at {args.size}, one worker, medians over {args.rounds} alternating rounds")
    print(f"synthetic generation (not counted): {n / gen_seconds:8.1f} samples/s")
    passed = True
    with tempfile.TemporaryDirectory() as directory:
        if args.mode in ("task", "both"):
            task_pipeline(samples[:2], directory, "warm-up")  # first-use imports and initialisation: not timed
            floor, bare, full = [], [], []
            for r in range(args.rounds):
                floor.append(task_floor(samples, directory))
                bare.append(task_pipeline(samples, directory, f"bare{r}", ("filters.enabled=",)))
                full.append(task_pipeline(samples, directory, f"full{r}"))
            print(f"task floor (jpeg q95 + exr half zip + tar):  {n / statistics.median(t[0] for t in floor):8.1f} "
                  "samples/s")
            report("run_task without filters", n, floor, bare, None)
            passed &= report("run_task with the default filters", n, floor, full, TARGET)
        if args.mode in ("process", "both"):
            small, large = f"{directory}/folder-n", f"{directory}/folder-2n"
            export(samples, small)
            export(samples, large, start=n)
            export(samples, large)
            floors, wholes = {small: [], large: []}, {small: [], large: []}
            for r in range(args.rounds):
                for root in (small, large):
                    floors[root].append(process_floor(root, directory))
                    wholes[root].append(process_pipeline(root, f"{directory}/process{r}-{len(wholes[root])}"
                                                         f"-{os.path.basename(root)}"))
            print(f"process floor (read + decode + task floor):  "
                  f"{2 * n / statistics.median(t[0] for t in floors[large]):8.1f} samples/s")
            report(f"curate run --source folder, {2 * n} samples", 2 * n, floors[large], wholes[large], None)
            marginal_floor = [(b[0] - a[0], b[1] - a[1]) for a, b in zip(floors[small], floors[large], strict=True)]
            marginal_whole = [(b[0] - a[0], b[1] - a[1]) for a, b in zip(wholes[small], wholes[large], strict=True)]
            passed &= report(f"  the same, marginal ({n} → {2 * n} samples)", n, marginal_floor, marginal_whole,
                             TARGET)
    print("PASS" if passed else "FAIL")


if __name__ == "__main__":
    main()
