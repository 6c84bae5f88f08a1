"""`curate render`: the plan → views logic and conventions without Blender; then real Cycles renders (skipped with
the reason where the Blender venv is missing; CI makes it with `curate render --setup`) checked against known
geometry, by reprojection between views, by ingestion with `--source folder`, and by closing a focal gap."""

import json
import math

import numpy as np
import pytest

from curate import blender_script as B
from curate import render as R
from curate.codecs import decode_depth_exr, decode_rgb
from curate.geometry import depth_to_points, project_points, transform_points
from tests.conftest import run_cli
from tests.curate.test_focal import fake_run

SMALL = {"width": 64, "height": 48, "samples": 2, "threads": 2, "denoise": False, "device": "cpu"}
# Denoised, so that the blur filter keeps them (2 noisy samples read as defocus at its depth edges).
INGESTIBLE = {**SMALL, "width": 128, "height": 96, "samples": 4, "denoise": True}


def write_plan(path, bands):
    path.write_text(json.dumps({"bands": [{"fx_norm": math.sqrt(lo * hi), "fx_norm_range": [lo, hi], "count": n}
                                          for (lo, hi), n in bands], "total": sum(n for _, n in bands)}))
    return str(path)


# ------------------------------------------------------------------------------------------ no Blender


def test_a_bad_plan_or_scene_fails_naming_the_key_and_the_choices(tmp_path):
    (tmp_path / "p.json").write_text(json.dumps({"bands": [{"fx_norm": 0.6, "count": 3}]}))
    with pytest.raises(R.RenderError, match=r"bands\[0\] lacks fx_norm_range"):
        R.load_plan(str(tmp_path / "p.json"))
    (tmp_path / "q.json").write_text(json.dumps({"plan": []}))
    with pytest.raises(R.RenderError, match="needs key 'bands'"):
        R.load_plan(str(tmp_path / "q.json"))
    with pytest.raises(R.RenderError, match="0 < lo < hi"):
        R.load_plan(write_plan(tmp_path / "r.json", [((0.7, 0.6), 2)]))
    for band in ({"fx_norm_range": [0.5], "count": 2}, {"fx_norm_range": [0.5, 0.6], "count": "two"},
                 {"fx_norm_range": [0.5, 0.6], "count": 2.5}):
        (tmp_path / "s.json").write_text(json.dumps({"bands": [band]}))
        with pytest.raises(R.RenderError, match=r"bands\[0\]: fx_norm_range must be \[lo, hi\]"):
            R.load_plan(str(tmp_path / "s.json"))
    with pytest.raises(R.RenderError, match="unknown scene 'kitchen': choose from room, street, table, wall"):
        R.parse_scenes("room,kitchen")
    with pytest.raises(R.RenderError, match="names room more than once"):
        R.parse_scenes("room,street,room")
    with pytest.raises(R.RenderError, match="--variant 'many': choose one of diverse, single, both"):
        R.plan_views([0.6], R.parse_scenes("room"), "many", None)
    plan = write_plan(tmp_path / "ok.json", [((0.5, 0.6), 2)])
    with pytest.raises(R.RenderError, match="4:3"):
        R.render(plan, "room", str(tmp_path / "out"), width=640, height=360)
    with pytest.raises(R.RenderError, match="--device 'tpu': choose one of auto, cpu, gpu"):
        R.render(plan, "room", str(tmp_path / "out"), device="tpu")
    bad = run_cli("render", "--plan", plan, "--out", str(tmp_path / "out"), "--scenes", "moon")
    assert bad.returncode == 2 and "unknown scene 'moon'" in bad.stderr


def test_diverse_focals_are_stratified_in_each_band_seeded_and_the_counts_scale_to_a_limit():
    bands = [{"fx_norm_range": [0.5, 0.6], "count": 10}, {"fx_norm_range": [0.6, 0.8], "count": 30}]
    focals = R.diverse_focals(bands, [10, 30], seed=3)
    assert focals == R.diverse_focals(bands, [10, 30], seed=3) and focals != R.diverse_focals(bands, [10, 30], 4)
    first = np.sort([f for f in focals if f < 0.6])
    assert len(first) == 10 and first.min() >= 0.5
    strata = np.floor((np.log(first) - np.log(0.5)) / (np.log(0.6) - np.log(0.5)) * 10)
    assert strata.tolist() == list(range(10))  # one view per stratum
    assert R.scale_counts([10, 30], 8) == [2, 6] and R.scale_counts([10, 30], None) == [10, 30]
    assert sum(R.scale_counts([7, 7, 7], 10)) == 10


def test_single_and_diverse_variants_share_scenes_and_pose_slots():
    scenes = R.parse_scenes("room,street")
    views = R.plan_views([0.5, 0.6, 0.7], scenes, "both", None)
    diverse = [v for v in views if v["variant"] == "diverse"]
    single = [v for v in views if v["variant"] == "single"]
    assert [(v["scene"], v["slot"]) for v in diverse] == [(v["scene"], v["slot"]) for v in single] \
        == [(0, 0), (1, 0), (0, 1)]
    assert {v["fx_norm"] for v in single} == {0.6} and [v["fx_norm"] for v in diverse] == [0.5, 0.6, 0.7]
    assert all(math.isclose(v["lens_mm"], v["fx_norm"] * 36.0) for v in views)
    assert {v["fx_norm"] for v in R.plan_views([0.5, 0.7], scenes, "single", 1.3)} == {1.3}


def test_trajectory_slots_and_poses():
    assert B.view_params(5, ["a", "b"]) == [("a", 1 / 6), ("b", 0.25), ("a", 0.5), ("b", 0.75), ("a", 5 / 6)]
    keys = [((0, 0, 0), (0, 1, 0)), ((2, 0, 0), (2, 1, 0)), ((2, 4, 0), (2, 5, 0))]
    assert B.pose_on(keys, 0.25) == ((1.0, 0.0, 0.0), (1.0, 1.0, 0.0))
    assert B.pose_on(keys, 1.0) == ((2.0, 4.0, 0.0), (2.0, 5.0, 0.0))


def test_conventions_intrinsics_pose_and_colour():
    k = R.intrinsics_of(24.0, 36.0, 256, 192)
    assert k[0, 0] == k[1, 1] == 24.0 / 36.0 * 256 and (k[0, 2], k[1, 2]) == (127.5, 95.5)
    # a Blender camera at (1, 2, 3) looking down world −Z (identity rotation): OpenCV z forward = world −Z
    pose = R.camera_to_world(np.array([[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1.0]]), scale=2.0)
    assert pose[:3, 2].tolist() == [0, 0, -1] and pose[:3, 1].tolist() == [0, -1, 0]
    assert pose[:3, 3].tolist() == [2, 4, 6]
    assert R.linear_to_srgb8(np.array([0.0, 0.0031308, 0.2159, 1.0, 7.0])).tolist() == [0, 10, 128, 255, 255]


def test_the_blender_venv_needs_python_3_11_and_says_how_to_make_it(tmp_path, monkeypatch):
    monkeypatch.setenv(R.ENV_VAR, str(tmp_path / "venv"))
    with pytest.raises(R.RenderError, match=f"no Blender venv at {tmp_path}/venv .*curate render --setup"):
        R.check_env()
    fake = tmp_path / "python3.12"
    fake.write_text("#!/bin/sh\necho 3.12\n")
    fake.chmod(0o755)
    with pytest.raises(R.RenderError, match="is Python 3.12: bpy 5.0 wheels exist only for Python 3.11"):
        R.setup_env(python=str(fake))
    with pytest.raises(R.RenderError, match="is Python not found"):
        R.setup_env(python=str(tmp_path / "no-such-python"))
    assert not (tmp_path / "venv").exists()
    (tmp_path / "venv").mkdir()  # not a venv: never deleted
    (tmp_path / "venv" / "keep.txt").write_text("mine")
    with pytest.raises(R.RenderError, match="is not a virtual environment"):
        R.setup_env(python="python3.11")
    assert (tmp_path / "venv" / "keep.txt").exists()


# --------------------------------------------------------------------------------------------- Blender


@pytest.fixture(scope="module")
def blender():
    try:
        return R.check_env()
    except R.RenderError as exc:
        pytest.skip(f"Blender env not available: {exc}")


def read_view(folder):
    meta = json.loads((folder / "meta.json").read_text())
    depth = decode_depth_exr((folder / "depth.exr").read_bytes())
    return meta, depth, np.asarray(meta["intrinsics"]), np.asarray(meta["cam_to_world"])


@pytest.fixture(scope="module")
def wall(blender, tmp_path_factory):
    """4 views of the calibration wall (front face: plane y = 5 m), fx / width 0.7: 2 fronto-parallel, 2 tilted."""
    tmp = tmp_path_factory.mktemp("wall")
    out = tmp / "out"
    report = R.render(write_plan(tmp / "plan.json", [((0.6, 0.8), 4)]), "wall", str(out), variant="single",
                      single_focal=0.7, **SMALL)
    return out, report


def analytic_wall_depth(k, pose, height, width):
    """Planar depth of the plane y = WALL_DISTANCE seen by a camera (K, cam_to_world in OpenCV axes)."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u, float)], -1)
    world = rays @ pose[:3, :3].T
    return (B.WALL_DISTANCE - pose[1, 3]) / world[..., 1]


def test_depth_of_a_wall_at_a_known_distance_and_the_requested_focal(wall):
    out, report = wall
    assert report["rendered"] == 4 and report["skipped"] == 0
    for entry in report["views"]:
        meta, depth, k, pose = read_view(out / entry["folder"])
        assert depth.shape == (48, 64) and np.isfinite(depth).all()
        assert math.isclose(k[0, 0], 0.7 * 64, rel_tol=1e-6) and k[0, 0] == k[1, 1]
        assert meta["lineage"]["fx_norm_requested"] == 0.7 and meta["label_type"] == "synthetic" and meta["metric"]
        if entry["trajectory"] == "front":  # fronto-parallel at y = 0: planar depth is the distance everywhere
            assert pose[1, 3] == 0 and np.abs(depth - B.WALL_DISTANCE).max() < 1e-4
            continue
        expected = analytic_wall_depth(k, pose, 48, 64)  # turned 20°, pitched 15°: depth varies across the image
        assert expected.max() - expected.min() > 2.0
        error = np.abs(depth / expected - 1)
        assert np.median(error) < 2e-3 and error.max() < 0.02, (np.median(error), error.max())
        wrong = analytic_wall_depth(k * np.diag([1.1, 1.1, 1.0]), pose, 48, 64)  # a 10 % wrong focal shows up
        assert np.median(np.abs(depth / wrong - 1)) > 5 * np.median(error)


@pytest.fixture(scope="module")
def scenes(blender, tmp_path_factory):
    """Both variants of 12 views over the room, street and table (4 each: 2 poses on each of 2 trajectories)."""
    tmp = tmp_path_factory.mktemp("scenes")
    out = tmp / "out"
    report = R.render(write_plan(tmp / "plan.json", [((0.5, 0.6), 6), ((0.9, 1.1), 6)]), "room,street,table",
                      str(out), variant="both", seed=1, **INGESTIBLE)
    return out, report


def reproject(view_a, view_b):
    """View A's pixels (with depth) in view B: B's pixel (row, col), the points' z in B, and which land inside."""
    (_, depth_a, k_a, pose_a), (_, depth_b, k_b, pose_b) = view_a, view_b
    points = transform_points(np.linalg.inv(pose_b), transform_points(pose_a, depth_to_points(depth_a, k_a)))
    u, v, z = project_points(points.reshape(-1, 3), k_b)
    col, row = np.round(u).astype(int), np.round(v).astype(int)
    inside = (z > 0) & (col >= 0) & (col < depth_b.shape[1]) & (row >= 0) & (row < depth_b.shape[0])
    return row[inside], col[inside], z[inside]


def test_poses_reproject_between_views_of_a_room(scenes):
    """Unproject view A with its depth, K and pose; project into view B: B's depth agrees there (128×96 and one
    Z sample per pixel: within 5 % but for edges and occlusions). Blender's +0.5 principal point fits worse."""
    out, report = scenes
    views = [read_view(out / e["folder"]) for e in report["views"] if e["scene"] == "room"]
    errors, errors_shifted = [], []
    for i, a in enumerate(views):
        for b in views[i + 1:]:
            row, col, z = reproject(a, b)
            if len(z) < 1200:  # these two poses barely overlap
                continue
            rel = np.abs(b[1][row, col] / z - 1)
            assert np.median(rel) < 0.01 and (rel < 0.05).mean() > 0.85, (np.median(rel), (rel < 0.05).mean())
            shifted = [(m, d, k + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]), p) for m, d, k, p in (a, b)]
            row, col, z = reproject(*shifted)
            errors.append(np.median(rel))
            errors_shifted.append(np.median(np.abs(b[1][row, col] / z - 1)))
    assert len(errors) >= 4 and np.mean(errors) < 0.8 * np.mean(errors_shifted), (errors, errors_shifted)


def test_sky_is_inf_and_variants_share_poses_with_their_own_focals(scenes):
    out, report = scenes
    assert report["rendered"] == 24 and report["skipped"] == 0
    by_id = {e["id"]: e for e in report["views"]}
    street = [e for e in report["views"] if e["scene"] == "street"]
    sky = []
    for entry in street:
        _, depth, _, _ = read_view(out / entry["folder"])
        sky.append(np.isposinf(depth).mean())
        assert not np.isnan(depth).any() and np.isfinite(depth[48:]).all()  # sky only above the horizon
        assert abs(sky[-1] - entry["sky_fraction"]) < 0.1 and entry["sky_fraction"] <= B.SCENES["street"]["max_sky"]
        assert depth[np.isfinite(depth)].max() < B.CLIP[1]
    assert max(sky) > 0.02
    for entry in report["views"]:
        if entry["variant"] != "diverse":
            continue
        twin = by_id[entry["id"].replace("diverse", "single")]
        assert twin["folder"] == entry["folder"].replace("diverse/", "single/", 1)
        pose, twin_pose = (read_view(out / e["folder"])[3] for e in (entry, twin))
        assert np.array_equal(pose, twin_pose)
    diverse = sorted(e["fx_norm"] for e in report["views"] if e["variant"] == "diverse")
    assert sum(0.5 <= f <= 0.6 for f in diverse) == 6 and sum(0.9 <= f <= 1.1 for f in diverse) == 6
    assert {e["fx_norm"] for e in report["views"] if e["variant"] == "single"} == {float(np.median(diverse))}


def test_rendered_views_ingest_as_synthetic_metric_and_are_all_kept(scenes, tmp_path):
    out, _ = scenes
    result = run_cli("run", "--source", "folder", "--root", str(out / "diverse"), "--out", str(tmp_path / "RUN"),
                     "--set", "folder.name=render", "--workers", "1")
    assert result.returncode == 0, result.stderr
    stats = json.loads((tmp_path / "RUN" / "stats.json").read_text())
    assert stats["totals"]["seen"] == stats["totals"]["kept"] == 12, stats["by_source"]
    import pyarrow.parquet as pq

    rows = pq.read_table(tmp_path / "RUN" / "manifests").to_pylist()
    assert {r["label_type"] for r in rows} == {"synthetic"} and all(r["metric"] for r in rows)
    import tarfile

    shard = next((tmp_path / "RUN" / "shards").glob("*.tar"))
    with tarfile.open(shard) as tar:
        meta = json.loads(tar.extractfile(next(m for m in tar if m.name.endswith(".meta.json"))).read())
    assert meta["lineage"]["variant"] == "diverse" and meta["lineage"]["renderer"].startswith("blender 5.0")
    rgb = decode_rgb((out / report_folder(out, "table")).joinpath("image.png").read_bytes())
    assert rgb.shape == (96, 128, 3) and rgb.std() > 5


def report_folder(out, scene):
    report = json.loads((out / "render_report.json").read_text())
    return next(e["folder"] for e in report["views"] if e["scene"] == scene)


def test_the_same_job_gives_the_same_bytes(blender, tmp_path):
    plan = write_plan(tmp_path / "plan.json", [((0.5, 0.6), 2)])
    for name in ("a", "b"):
        R.render(plan, "table", str(tmp_path / name), **SMALL)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a" / "diverse").rglob("*.*"))
    assert len(files) == 6
    assert all((tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() for f in files)


def test_the_rendered_fill_closes_the_gap_that_curate_focal_found(blender, tmp_path):
    values = np.exp(np.linspace(np.log(0.4), np.log(1.6), 100))
    values = values[(values < 0.52) | (values > 0.72)]  # no camera between HFOV 88° and 70°
    corpus = fake_run(tmp_path / "CORPUS", values)
    focal = run_cli("focal", corpus, "--target", "uniform", "--benchmarks", "eth3d,hammer")
    assert focal.returncode == 0, focal.stderr
    plan = tmp_path / "CORPUS" / "report" / "render_plan.json"
    bands = json.loads(plan.read_text())["bands"]
    assert bands and all(0.5 <= b["fx_norm"] <= 0.72 for b in bands)
    rendered = run_cli("render", "--plan", str(plan), "--out", str(tmp_path / "FILL"), "--size", "128x96",
                       "--samples", "4", "--threads", "2")
    assert rendered.returncode == 0, rendered.stderr
    ingest = run_cli("run", "--source", "folder", "--root", str(tmp_path / "FILL" / "diverse"), "--out",
                     str(tmp_path / "RENDERED"), "--set", "folder.name=render", "--workers", "1")
    assert ingest.returncode == 0, ingest.stderr
    after = run_cli("focal", corpus, str(tmp_path / "RENDERED"), "--target", "uniform", "--benchmarks",
                    "eth3d,hammer", "--out", str(tmp_path / "after"))
    assert after.returncode == 0, after.stderr
    before_json = json.loads((tmp_path / "CORPUS" / "report" / "focal.json").read_text())
    after_json = json.loads((tmp_path / "after" / "focal.json").read_text())
    gap = [i for i, b in enumerate(before_json["histogram"]) if b == 0 and 0.5 <= np.sqrt(
        before_json["bin_edges"][i] * before_json["bin_edges"][i + 1]) <= 0.72]
    target = sum(before_json["target"]["distribution"][i] for i in gap)
    share_after = sum(after_json["histogram"][i] for i in gap)
    coverage = {r["benchmark"]: r["share_within"] for r in before_json["coverage"]}
    share_before = sum(before_json["histogram"][i] for i in gap)
    band = f"{before_json['bin_edges'][gap[0]]:.3f}–{before_json['bin_edges'][gap[-1] + 1]:.3f}"
    planned = (sum(b["count"] for b in bands), sum(b["count"] for b in after_json["render_plan"]))
    within = ", ".join(f"{r['benchmark']} {coverage[r['benchmark']]:.3f} → {r['share_within']:.3f}"
                       for r in after_json["coverage"])
    print(f"\ngap fx/W {band}: share {share_before:.3f} → {share_after:.3f} (target {target:.3f}); "
          f"plan {planned[0]} → {planned[1]} views; within ±10 %: {within}")
    assert share_before == 0 and share_after >= 0.9 * target, (share_after, target)
    assert after_json["render_plan"] == []
    for row in after_json["coverage"]:
        assert row["share_within"] > 3 * coverage[row["benchmark"]]


def test_an_empty_plan_renders_nothing_and_an_earlier_render_is_replaced_only_with_force(blender, tmp_path):
    plan = write_plan(tmp_path / "plan.json", [])
    report = R.render(plan, "room", str(tmp_path / "out"), **SMALL)
    assert report["rendered"] == report["skipped"] == 0 and report["views"] == []
    with pytest.raises(R.RenderError, match="already holds a render .* --force"):
        R.render(plan, "room", str(tmp_path / "out"), **SMALL)
    assert R.render(plan, "room", str(tmp_path / "out"), force=True, **SMALL)["rendered"] == 0
    (tmp_path / "other" / "diverse").mkdir(parents=True)
    with pytest.raises(R.RenderError, match="holds diverse but no render_report.json"):
        R.render(plan, "room", str(tmp_path / "other"), **SMALL)
    assert (tmp_path / "other" / "diverse").is_dir()


MAKE_BLEND = """
import importlib.util, json, math, sys, bpy
spec = importlib.util.spec_from_file_location("blender_script", sys.argv[-3])
script = importlib.util.module_from_spec(spec)
spec.loader.exec_module(script)
script.build_procedural(bpy, "wall")
sc = bpy.context.scene
sc.unit_settings.scale_length = 2.0  # one Blender unit is 2 m: the wall's face is 10 m away
sc.view_layers[0].name = "Shot"  # the EXR's channels are then Shot.Combined.R …
cam = bpy.data.objects.new("shot", bpy.data.cameras.new("shot"))
sc.collection.objects.link(cam)
sc.camera = cam
sc.frame_start, sc.frame_end = 1, 9
for frame, location, turn in json.loads(sys.argv[-1]):
    cam.location, cam.rotation_euler = location, (math.pi / 2, 0, math.radians(turn))  # turn 0: looking along +y
    cam.keyframe_insert("location", frame=frame)
    cam.keyframe_insert("rotation_euler", frame=frame)
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[-2])
xs = []
for frame in (2, 5, 8):  # the frames nearest to t = 1/6, 1/2, 5/6 of 1 … 9
    sc.frame_set(frame)
    xs.append(cam.matrix_world.translation.x)
print("XS", *xs)
"""


def make_blend(path, keys) -> list[float]:
    """A .blend of the calibration wall (unit scale 2 m) whose camera moves through ``keys`` (frame, location,
    turn in degrees about z); returns the camera's x in metres at frames 2, 5 and 8, as Blender evaluates them."""
    import subprocess

    made = subprocess.run([R.env_python(), "-I", "-c", MAKE_BLEND, R.SCRIPT, str(path), json.dumps(keys)],
                          check=True, capture_output=True, text=True)
    return [2.0 * float(x) for x in next(ln for ln in made.stdout.splitlines() if ln.startswith("XS")).split()[1:]]


def test_a_user_blend_renders_along_its_camera_animation_in_its_units(blender, tmp_path):
    blend = tmp_path / "my_set.blend"
    expected = make_blend(blend, [(1, (-1, 0, 0), 0), (9, (1, 0, 0), 0)])
    report = R.render(write_plan(tmp_path / "plan.json", [((0.5, 0.6), 3)]), str(blend), str(tmp_path / "out"),
                      **SMALL)
    assert report["rendered"] == 3, report["views"]
    xs = []
    for entry in report["views"]:
        meta, depth, k, pose = read_view(tmp_path / "out" / entry["folder"])
        assert entry["scene"] == meta["scene"] == "my_set" and meta["domain"] == "in-the-wild"
        assert np.abs(depth - 2.0 * B.WALL_DISTANCE).max() < 1e-3  # metres, not Blender units
        assert np.allclose(pose[:3, 2], [0, 1, 0], atol=1e-6)  # OpenCV z forward = the file camera's view
        xs.append(pose[0, 3])
    assert np.allclose(sorted(xs), sorted(expected), atol=1e-5) and expected[0] < -1  # in metres


def test_invalid_poses_are_skipped_with_their_reason_and_the_run_goes_on(blender, tmp_path):
    make_blend(tmp_path / "inside.blend", [(1, (0, 5.5, 0), 0)])  # in the wall (y 5 … 6 units)
    make_blend(tmp_path / "near.blend", [(1, (0, 4.95, 0), 0)])  # 0.05 units = 0.1 m from its face
    make_blend(tmp_path / "away.blend", [(1, (0, 0, 0), 180)])  # looking at nothing
    scenes = ",".join(str(tmp_path / f"{n}.blend") for n in ("inside", "near", "away")) + ",wall"
    report = R.render(write_plan(tmp_path / "plan.json", [((0.5, 0.6), 4)]), scenes, str(tmp_path / "out"), **SMALL)
    reasons = {e["scene"]: e["reason"] for e in report["views"]}
    assert reasons == {"inside": "camera_inside_geometry", "near": "too_close_to_surface", "away": "too_much_sky",
                       "wall": None}
    assert report["rendered"] == 1 and report["skipped_reasons"] == {
        "camera_inside_geometry": 1, "too_close_to_surface": 1, "too_much_sky": 1}
    assert sorted(p.name for p in (tmp_path / "out" / "diverse").iterdir()) == ["wall"]
