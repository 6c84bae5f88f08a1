"""`curate render`: the data engine. Renders the focal bands of a render plan with Blender and writes the views in
the ``folder`` format, so ``curate run --source folder --root DIR/VARIANT`` ingests them (synthetic, metric).

Two processes. This driver (main environment) reads ``render_plan.json`` (written by ``curate focal``), turns
its bands × counts into a deterministic list of views, writes ``DIR/_work/job.json`` and runs
``curate/blender_script.py`` in the Blender venv (``bpy`` 5.0.x needs exactly Python 3.11 and numpy < 2, so it
lives in its own venv: ``$CURATE_BLENDER_VENV``, default ``~/.cache/curate/blender-venv``, made by ``curate
render --setup``). Then it converts each multilayer EXR into ``image.png``, ``depth.exr`` and ``meta.json``.

Focal per view (fx / width; the lens is ``fx_norm · 36`` mm on a 36 mm wide sensor, fit HORIZONTAL):
``diverse`` stratifies each band's ``count`` views over its ``fx_norm_range`` in log space (one seeded jitter per
stratum), then shuffles all views with the seed; ``single`` gives every view one focal (``--single-focal``, else
the median of the diverse focals) on the same scenes, trajectories and poses. View k goes to scene k mod S.

Conventions written: depth is planar z in metres (Blender's Z pass × the scene's unit scale), +inf where no
surface was hit (sky); K in pixels with pixel centres at integers, so ``cx = W/2 − 0.5`` (Blender's principal
point W/2 is in the +0.5 convention); cam_to_world in OpenCV axes: ``matrix_world · diag(1, −1, −1, 1)`` in
Blender's Z-up world; gravity = the world's −Z in camera axes.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import time
from collections import Counter

import numpy as np

from adapters.folder import write_sample
from curate import blender_script as B
from curate.geometry import make_intrinsics
from curate.store import write_json

ENV_VAR = "CURATE_BLENDER_VENV"
DEFAULT_ENV = "~/.cache/curate/blender-venv"
REQUIREMENTS = ("bpy==5.0.*", "numpy<2")
VARIANTS = ("diverse", "single", "both")
DEVICES = ("auto", "cpu", "gpu")
SENSOR_WIDTH = 36.0
BAND_KEYS = ("fx_norm_range", "count")
BLEND_MAX_SKY = 0.5
SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "blender_script.py")
CV_FROM_BLENDER = np.diag([1.0, -1.0, -1.0, 1.0])
OWNED = ("_work", "diverse", "single")  # what a render writes under --out, besides render_report.json


class RenderError(ValueError):
    """A bad plan, flag or environment; the message names the key and what is allowed."""


# ------------------------------------------------------------------------------------------ Blender venv


def env_dir(path: str | None = None) -> str:
    return os.path.expanduser(path or os.environ.get(ENV_VAR) or DEFAULT_ENV)


def env_python(path: str | None = None) -> str:
    return os.path.join(env_dir(path), "bin", "python")


def check_env(path: str | None = None) -> str:
    """Blender's version string from the venv at ``path``; RenderError saying why it cannot be used."""
    python = env_python(path)
    if not os.path.exists(python):
        raise RenderError(f"no Blender venv at {env_dir(path)} (set {ENV_VAR} or run `curate render --setup`)")
    probe = "import bpy, numpy; assert numpy.__version__ < '2', numpy.__version__; print(bpy.app.version_string)"
    done = subprocess.run([python, "-I", "-c", probe], capture_output=True, text=True, timeout=300)
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RenderError(f"the Blender venv at {env_dir(path)} cannot import bpy with numpy < 2: {tail[0]} "
                          "(remove it and run `curate render --setup`)")
    return done.stdout.strip().splitlines()[-1]


def setup_env(path: str | None = None, python: str = "python3.11", log=print) -> str:
    """Make the Blender venv once: ``python3.11 -m venv``, then ``pip install 'bpy==5.0.*' 'numpy<2'`` (a 374 MB
    wheel, about 1.2 GB installed). Returns Blender's version. An existing working venv is kept."""
    target = env_dir(path)
    try:
        return check_env(path)
    except RenderError:
        pass
    if os.path.exists(target) and not os.path.isfile(os.path.join(target, "pyvenv.cfg")):
        raise RenderError(f"the Blender venv path {target} ({ENV_VAR}) exists and is not a virtual environment: "
                          "it is left alone; choose another path")  # a broken venv of ours is replaced below
    found = shutil.which(python) or python
    try:
        version = subprocess.run([found, "-c", "import sys; print('%d.%d' % sys.version_info[:2])"],
                                 capture_output=True, text=True, timeout=60).stdout.strip()
    except OSError:
        version = ""
    if version != "3.11":
        raise RenderError(f"--python {python!r} is Python {version or 'not found'}: bpy 5.0 wheels exist only for "
                          "Python 3.11 (install python3.11, or pass --python /path/to/python3.11)")
    log(f"making the Blender venv at {target} (one time: ~400 MB download, ~1.2 GB on disk)")
    if os.path.exists(target):
        shutil.rmtree(target)
    subprocess.run([found, "-m", "venv", target], check=True)
    subprocess.run([env_python(path), "-m", "pip", "install", "-q", *REQUIREMENTS], check=True)
    return check_env(path)


# --------------------------------------------------------------------------------------- plan → views


def load_plan(path: str) -> list[dict]:
    """The bands of a render_plan.json; each needs ``fx_norm_range`` [lo, hi] (0 < lo < hi) and ``count`` ≥ 0."""
    import json

    try:
        with open(path) as f:
            plan = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise RenderError(f"--plan {path}: not a readable JSON file ({exc})") from None
    if not isinstance(plan, dict) or not isinstance(plan.get("bands"), list):
        raise RenderError(f"--plan {path}: needs key 'bands' (a list), as `curate focal` writes in render_plan.json")
    for i, band in enumerate(plan["bands"]):
        missing = [k for k in BAND_KEYS if k not in band] if isinstance(band, dict) else list(BAND_KEYS)
        if missing:
            raise RenderError(f"--plan {path}: bands[{i}] lacks {', '.join(missing)} (needs {', '.join(BAND_KEYS)})")
        try:
            lo, hi = (float(v) for v in band["fx_norm_range"])
            ok = 0 < lo < hi and int(band["count"]) == band["count"] >= 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise RenderError(f"--plan {path}: bands[{i}]: fx_norm_range must be [lo, hi] with 0 < lo < hi and "
                              f"count an integer ≥ 0, got {band['fx_norm_range']!r} and {band['count']!r}")
    return plan["bands"]


def scale_counts(counts: list[int], limit: int | None) -> list[int]:
    """Counts scaled down to sum to at most ``limit`` (largest remainders; order kept). None = as planned."""
    total = sum(counts)
    if limit is None or total <= limit:
        return list(counts)
    exact = [c * limit / total for c in counts]
    out = [math.floor(e) for e in exact]
    for i in sorted(range(len(counts)), key=lambda i: (out[i] - exact[i], i))[: limit - sum(out)]:
        out[i] += 1
    return out


def diverse_focals(bands: list[dict], counts: list[int], seed: int) -> list[float]:
    """fx / width per view: each band's count stratified in log space over its range, then all shuffled."""
    rng = np.random.default_rng(seed)
    values = []
    for band, count in zip(bands, counts, strict=True):
        lo, hi = np.log(np.asarray(band["fx_norm_range"], np.float64))
        values += np.exp(lo + (np.arange(count) + rng.random(count)) / max(count, 1) * (hi - lo)).tolist()
    order = rng.permutation(len(values))
    return [values[i] for i in order]


def parse_scenes(spec: str) -> list[dict]:
    """``room,street,table`` and/or paths to .blend files → scene entries of the job."""
    scenes = []
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        if item.endswith(".blend"):
            if not os.path.isfile(item):
                raise RenderError(f"--scenes: {item} is not a file")
            name = "".join(c if c.isalnum() or c in "_-" else "_" for c in os.path.basename(item)[:-6])
            scenes.append({"name": name, "blend": os.path.abspath(item), "max_sky": BLEND_MAX_SKY,
                           "domain": "in-the-wild"})
        elif item in B.SCENES:
            scenes.append({"name": item, "blend": None, "max_sky": B.SCENES[item]["max_sky"],
                           "domain": B.SCENES[item]["domain"]})
        else:
            raise RenderError(f"--scenes: unknown scene {item!r}: choose from {', '.join(B.SCENES)} or a .blend path")
    if not scenes:
        raise RenderError(f"--scenes is empty: choose from {', '.join(B.SCENES)} or .blend paths")
    names = [s["name"] for s in scenes]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise RenderError(f"--scenes names {', '.join(twice)} more than once (scene names are output folders)")
    return scenes


def plan_views(focals: list[float], scenes: list[dict], variant: str, single_focal: float | None) -> list[dict]:
    """The job's views: view k on scene k mod S, slot k // S of that scene (the slot fixes the pose)."""
    if variant not in VARIANTS:
        raise RenderError(f"--variant {variant!r}: choose one of {', '.join(VARIANTS)}")
    variants = ("diverse", "single") if variant == "both" else (variant,)
    single = single_focal if single_focal is not None else (float(np.median(focals)) if focals else 1.0)
    views = []
    for name in variants:
        for k, fx_norm in enumerate(focals):
            value = fx_norm if name == "diverse" else single
            views.append({"id": f"{name}-{k:06d}", "variant": name, "scene": k % len(scenes),
                          "slot": k // len(scenes), "fx_norm": value, "lens_mm": value * SENSOR_WIDTH,
                          "sensor_width": SENSOR_WIDTH})
    return views


def make_job(views: list[dict], scenes: list[dict], *, width: int, height: int, samples: int, seed: int,
             threads: int, device: str, denoise: bool) -> dict:
    entries = []
    for s, scene in enumerate(scenes):
        mine = [v for v in views if v["scene"] == s]
        slots = max((v["slot"] for v in mine), default=-1) + 1
        entries.append({**scene, "slots": slots, "views": [{k: v[k] for k in ("id", "slot", "lens_mm", "sensor_width")}
                                                           for v in mine]})
    return {"width": width, "height": height, "samples": samples, "seed": seed, "threads": threads,
            "device": device, "denoise": denoise, "scenes": entries}


# --------------------------------------------------------------------------------------- Blender → folder


def read_multilayer(path: str) -> dict[str, np.ndarray]:
    """Every channel of a (multi-part) multilayer EXR, by its full name (``ViewLayer.Depth.Z`` …)."""
    import OpenEXR

    channels = {}
    for part in OpenEXR.File(path, separate_channels=True).parts:
        channels.update({name: c.pixels for name, c in part.channels.items()})
    return channels


def linear_to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Scene-linear RGB → 8-bit sRGB (the piecewise sRGB curve: Blender's 'Standard' view transform)."""
    x = np.clip(linear.astype(np.float64), 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def camera_to_world(matrix_world, scale: float = 1.0) -> np.ndarray:
    """Blender's camera matrix_world (looks down −Z, +Y up; unit scale applied) → cam_to_world in OpenCV axes."""
    m = np.asarray(matrix_world, np.float64).copy()
    m[:3, 3] *= scale
    return m @ CV_FROM_BLENDER


def intrinsics_of(lens_mm: float, sensor_width: float, width: int, height: int) -> np.ndarray:
    """K in pixels for sensor_fit HORIZONTAL, square pixels, no shift; pixel centres at integers."""
    fx = lens_mm / sensor_width * width
    return make_intrinsics(fx, fx, width / 2 - 0.5, height / 2 - 0.5)


def convert_view(exr: str, record: dict, view: dict, scene: dict, job: dict, out: str, blender: str) -> str:
    """One rendered view → ``out/VARIANT/SCENE/TRAJECTORY/SLOT/{image.png, depth.exr, meta.json}``; its folder."""
    channels = {name.split(".", 1)[-1]: pixels for name, pixels in read_multilayer(exr).items()}  # layer dropped
    rgb = np.stack([channels[f"Combined.{c}"] for c in "RGB"], axis=-1)
    z = channels["Depth.Z"].astype(np.float64)
    scale = float(record.get("scale_length", 1.0))
    depth = np.where(z >= B.SKY_Z, np.inf, z * scale).astype(np.float32)
    pose = camera_to_world(record["matrix_world"], scale)
    k = intrinsics_of(record["lens_mm"], record["sensor_width"], job["width"], job["height"])
    rel = os.path.join(view["variant"], scene["name"], record["trajectory"], f"{view['slot']:05d}")
    meta = {
        "intrinsics": k, "cam_to_world": pose, "gravity": pose[:3, :3].T @ np.array([0.0, 0.0, -1.0]),
        "label_type": "synthetic", "metric": True, "domain": scene["domain"], "scene": scene["name"],
        "lineage": {"renderer": f"blender {blender} cycles", "scene": scene["name"],
                    "blend": scene["blend"] and os.path.basename(scene["blend"]), "trajectory": record["trajectory"],
                    "t": record["t"], "lens_mm": record["lens_mm"], "sensor_width_mm": record["sensor_width"],
                    "fx_norm_requested": view["fx_norm"], "variant": view["variant"], "seed": job["seed"],
                    "samples": job["samples"], "view": view["id"]},
    }
    write_sample(os.path.join(out, rel), linear_to_srgb8(rgb), depth, meta)
    return rel


# ------------------------------------------------------------------------------------------------ the run


def render(plan: str, scenes: str, out: str, *, samples: int = 64, width: int = 1024, height: int = 768,
           variant: str = "diverse", single_focal: float | None = None, limit: int | None = None, seed: int = 0,
           threads: int = 2, device: str = "auto", denoise: bool = True, venv: str | None = None,
           force: bool = False, log=print) -> dict:
    """Render the plan's views into ``out``; returns (and writes as ``out/render_report.json``) the report."""
    _check_settings(width, height, device, samples, threads, limit, single_focal)
    bands = load_plan(plan)
    scene_list = parse_scenes(scenes)
    _check_out(out, force)
    blender = check_env(venv)
    counts = scale_counts([int(b["count"]) for b in bands], limit)
    views = plan_views(diverse_focals(bands, counts, seed), scene_list, variant, single_focal)
    job = make_job(views, scene_list, width=width, height=height, samples=samples, seed=seed, threads=threads,
                   device=device, denoise=denoise)
    for name in OWNED:  # what an earlier render here wrote (--force)
        shutil.rmtree(os.path.join(out, name), ignore_errors=True)
    work = os.path.join(out, "_work")
    write_json(os.path.join(work, "job.json"), job)
    log(f"rendering {len(views)} views ({variant}) of {len(scene_list)} scenes at {width}×{height}, {samples} spp")
    started = time.perf_counter()
    rc = run_blender(os.path.join(work, "job.json"), len(views), venv, log) if views else 0
    report = _convert_all(views, scene_list, job, work, out, blender, rc)
    report.update(plan=os.path.abspath(plan), variant=variant, width=width, height=height, samples=samples,
                  threads=threads, seed=seed, device=device, denoise=denoise, blender=blender, limit=limit,
                  planned=sum(int(b["count"]) for b in bands), seconds=time.perf_counter() - started)
    write_json(os.path.join(out, "render_report.json"), report)
    return report


def _check_out(out: str, force: bool) -> None:
    """An earlier render in ``out`` is replaced only with --force; folders it would own but no report lists (a
    render that crashed, or someone else's) are never deleted."""
    if os.path.exists(os.path.join(out, "render_report.json")):
        if not force:
            raise RenderError(f"{out} already holds a render (render_report.json); pass --force to render again")
        return
    stray = [name for name in OWNED if os.path.exists(os.path.join(out, name))]
    if stray:
        raise RenderError(f"{out} holds {', '.join(stray)} but no render_report.json: remove them or choose "
                          "another --out")


def _check_settings(width, height, device, samples, threads, limit, single_focal) -> None:
    if width * 3 != height * 4:
        raise RenderError(f"--size {width}x{height}: images are 4:3 (e.g. 256x192, 1024x768)")
    if device not in DEVICES:
        raise RenderError(f"--device {device!r}: choose one of {', '.join(DEVICES)}")
    if samples < 1 or threads < 1 or (limit is not None and limit < 0):
        raise RenderError("--samples and --threads must be ≥ 1, --limit ≥ 0")
    if single_focal is not None and not single_focal > 0:
        raise RenderError(f"--single-focal {single_focal}: fx / width must be > 0")


def run_blender(job_path: str, total: int, venv: str | None = None, log=print) -> int:
    """Run the Blender script on a job (isolated mode: the script's folder must not shadow the stdlib), its output
    into ``_work/blender.log``, logging progress from its ``results.json``. Returns the exit code."""
    work = os.path.dirname(job_path)
    done = 0
    with open(os.path.join(work, "blender.log"), "w") as log_file:
        process = subprocess.Popen([env_python(venv), "-I", SCRIPT, job_path], stdout=log_file,
                                   stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        while process.poll() is None:
            time.sleep(0.5)
            now = len(_results(work))
            if now >= done + max(1, total // 10):
                done = now
                log(f"  {done}/{total} views")
    return process.returncode


def _results(work: str) -> dict[str, dict]:
    """The Blender script's records so far, by view id (empty when it has written none)."""
    import json

    try:
        with open(os.path.join(work, "results.json")) as f:
            return {r["id"]: r for r in json.load(f)["views"]}
    except (OSError, ValueError, KeyError):
        return {}


def _convert_all(views, scenes, job, work, out, blender, rc) -> dict:
    records = _results(work)
    entries = []
    for view in views:
        record = records.get(view["id"], {"status": "skipped", "reason": f"blender_exit_{rc}: see _work/blender.log"})
        entry = {k: view[k] for k in ("id", "variant", "fx_norm", "lens_mm")}
        entry.update({k: record.get(k) for k in ("status", "reason", "trajectory", "t", "sky_fraction", "seconds")},
                     scene=scenes[view["scene"]]["name"])
        if record["status"] == "ok":
            exr = os.path.join(work, record["exr"])
            try:
                entry["folder"] = convert_view(exr, record, view, scenes[view["scene"]], job, out, blender)
                os.remove(exr)
            except (OSError, KeyError, ValueError) as exc:
                entry.update(status="skipped", reason=f"convert_error: {type(exc).__name__}: {exc}")
        entries.append(entry)
    reasons = Counter(str(e["reason"]).split(":")[0] for e in entries if e["status"] != "ok")
    rendered = [e["seconds"] for e in entries if e["status"] == "ok"]
    return {"views": entries, "rendered": len(rendered), "skipped": len(entries) - len(rendered),
            "skipped_reasons": dict(sorted(reasons.items())), "blender_exit": rc,
            "seconds_per_view": float(np.mean(rendered)) if rendered else None}

