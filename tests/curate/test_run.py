"""End-to-end: the real pipeline writes a run; readers that are not ours read it back."""

import hashlib
import json
import subprocess
import textwrap

import numpy as np
import pyarrow.parquet as pq
import pytest
import webdataset as wds

from adapters import synthetic
from curate import codecs
from curate.geometry import depth_to_points, transform_points
from manifests.read import read_manifests
from sharding.format import iter_shard
from sharding.index import read_index
from tests.conftest import SMALL, run_cli, small_run

SMALL_OPTIONS = {**synthetic.OPTIONS, "resolutions": ["96x72", "64x48", "72x96"], "scenes": 6,
                 "frames_per_scene": 3}


def originals():
    units = synthetic.list_units("", SMALL_OPTIONS)
    return {s.key: s for u in units for s in synthetic.read_unit("", u, SMALL_OPTIONS)}


def shard_paths(run_dir):
    return [str(run_dir / "shards" / s["name"]) for s in read_index(str(run_dir))["shards"]]


def test_webdataset_and_tar_read_the_shards_and_every_sample_equals_what_was_written(half_run):
    truth = originals()
    paths = shard_paths(half_run)
    listed = [line for p in paths for line in subprocess.run(["tar", "-tf", p], capture_output=True, text=True,
                                                             check=True).stdout.split()]
    assert len(listed) == 3 * len(truth)
    seen = set()
    for item in wds.WebDataset(paths, shardshuffle=False):
        key = item["__key__"]
        original = truth[key]
        assert np.array_equal(codecs.decode_rgb(item["rgb.jpg"]),
                              codecs.decode_rgb(codecs.encode_rgb(original.rgb, "jpg", 95)))
        depth = codecs.decode_depth_exr(item["depth.exr"])
        assert np.array_equal(depth, original.depth.astype(np.float16).astype(np.float32), equal_nan=True)
        meta = json.loads(item["meta.json"])
        assert np.array_equal(np.array(meta["intrinsics"]), original.intrinsics)
        assert np.array_equal(np.array(meta["cam_to_world"]), original.cam_to_world)
        assert meta["label_type"] == "synthetic" and meta["metric"] is True
        seen.add(key)
    assert seen == set(truth)


@pytest.mark.parametrize("fixture, tolerance", [("float_run", 1e-4), ("half_run", 1e-3)])
def test_every_stored_point_lies_on_its_generating_surface(fixture, tolerance, request):
    run_dir = request.getfixturevalue(fixture)
    checked = 0
    for path in shard_paths(run_dir):
        for sample, meta in iter_shard(path):
            scene = synthetic.build_scene(sample.scene, meta["lineage"]["seed"])
            valid = np.isfinite(sample.depth)
            points = transform_points(sample.cam_to_world, depth_to_points(sample.depth, sample.intrinsics)[valid])
            ray_length = np.linalg.norm(points - sample.cam_to_world[:3, 3], axis=1)
            assert (scene.surface_distance(points) / ray_length).max() <= tolerance, sample.key
            checked += 1
    assert checked == 18


def test_manifest_has_a_row_per_sample_and_stats_agree(half_run):
    table = read_manifests(str(half_run))
    rows = table.to_pylist()
    assert len(rows) == 18 and {r["status"] for r in rows} == {"kept"}
    assert all(r["shard"] and r["fx"] > 0 and 15 <= r["hfov_deg"] <= 120 for r in rows)
    assert all(abs(r["fx_norm"] - r["fx"] / r["width"]) < 1e-12 for r in rows)
    stats = json.loads((half_run / "stats.json").read_text())
    assert stats["totals"] == {"seen": 18, "kept": 18, "dropped": 0, "error": 0}
    index = read_index(str(half_run))
    assert index["num_samples"] == 18 == sum(index["focal_bins"].values())
    for shard in index["shards"]:
        data = (half_run / "shards" / shard["name"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == shard["sha256"] and len(data) == shard["bytes"]


def _digests(run_dir):
    files = sorted(f for name in ("shards", "manifests", "thumbs") for f in (run_dir / name).iterdir())
    return {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


def test_same_inputs_and_config_give_byte_identical_shards_and_manifests(tmp_path, half_run):
    small_run(tmp_path / "again", workers=2)  # another worker count, another directory
    assert _digests(tmp_path / "again") == _digests(half_run)


def test_limit_is_exact_and_deterministic(tmp_path):
    stats = small_run(tmp_path / "lim", limit=7)
    assert stats["totals"]["seen"] == 7
    assert len(pq.read_table(str(tmp_path / "lim" / "manifests")).to_pylist()) == 7


def test_rerun_skips_done_tasks_and_redoes_unfinished_ones(tmp_path, half_run):
    out = tmp_path / "resume"
    small_run(out)
    marker = out / "_done" / "00001.json"
    marker.unlink()
    (out / "shards" / "synthetic-00001-0007.tar.tmp").write_bytes(b"half-written junk")
    stats = small_run(out)
    assert stats["skipped_tasks"] == 2 and marker.exists()
    assert _digests(out) == _digests(half_run)


def test_rerun_with_another_config_refuses_naming_the_change_unless_forced(tmp_path):
    out = tmp_path / "changed"
    small_run(out, limit=4)
    from curate.run import RunDirError

    with pytest.raises(RunDirError, match="synthetic.seed"):
        small_run(out, "synthetic.seed=5", limit=4)
    assert small_run(out, "synthetic.seed=5", limit=4, force=True)["totals"]["kept"] == 4


BAD_ADAPTER = textwrap.dedent('''
    """A test adapter: good samples, an invalid one, a reported bad frame, and a unit that dies mid-way."""
    import numpy as np
    from adapters import synthetic
    from curate.sample import FrameError

    NAME = "bad"
    OPTIONS = {}
    SYNTH = {**synthetic.OPTIONS, "resolutions": ["32x24"], "frames_per_scene": 2}

    def list_units(root, options):
        return ["u0", "u1"]

    def _good(unit, frame):
        s = next(synthetic.read_unit("", "room_0000", {**SYNTH, "seed": frame}))
        s.key, s.source, s.scene = f"bad/{unit}/cam0/{frame:06d}", "bad", unit
        return s

    def read_unit(root, unit, options):
        yield _good(unit, 0)
        if unit == "u0":
            broken = _good(unit, 1)
            broken.depth = np.ones((5, 5), np.float32)
            yield broken
            yield FrameError("bad/u0/cam0/000002", "frame_error: u0/000002.png is truncated", scene="u0")
            yield _good(unit, 3)
        else:
            raise OSError("u1/poses.txt: no such file")
''')


@pytest.fixture()
def bad_adapter(tmp_path):
    (tmp_path / "bad_adapter.py").write_text(BAD_ADAPTER)
    from tests.conftest import REPO

    return {"PYTHONPATH": f"{tmp_path}:{REPO}"}


def test_bad_input_becomes_error_rows_and_the_run_goes_on(tmp_path, bad_adapter):
    out = tmp_path / "RUN"
    result = run_cli("run", "--source", "bad_adapter", "--out", str(out), "--workers", "1", env_extra=bad_adapter)
    assert result.returncode == 0, result.stderr
    rows = {r["key"]: r for r in read_manifests(str(out)).to_pylist()}
    assert rows["bad/u0/cam0/000001"]["status"] == "error"
    assert "depth: shape (5, 5) does not match rgb (24, 32)" in rows["bad/u0/cam0/000001"]["reason"]
    assert rows["bad/u0/cam0/000002"]["reason"].startswith("frame_error: u0/000002.png")
    assert rows["bad/u1"]["reason"].startswith("unit_error") and "poses.txt" in rows["bad/u1"]["reason"]
    assert [rows[k]["status"] for k in ("bad/u0/cam0/000000", "bad/u0/cam0/000003", "bad/u1/cam0/000000")] == [
        "kept"] * 3
    stats = json.loads((out / "stats.json").read_text())["by_source"]["bad"]
    assert stats["error"] == 3 and stats["kept"] == 3
    assert stats["error_reasons"] == {"frame_error": 1, "invalid_sample": 1, "unit_error": 1}


def test_strict_stops_at_the_first_error_naming_the_key(tmp_path, bad_adapter):
    result = run_cli("run", "--source", "bad_adapter", "--out", str(tmp_path / "RUN"), "--strict",
                     env_extra=bad_adapter)
    assert result.returncode != 0
    assert "bad/u0/cam0/000001" in result.stderr and "does not match" in result.stderr


def test_cli_run_of_the_synthetic_source_prints_a_summary(tmp_path):
    result = run_cli("run", "--source", "synthetic", "--out", str(tmp_path / "RUN"), "--limit", "6",
                     *[a for s in SMALL for a in ("--set", s)])
    assert result.returncode == 0, result.stderr
    assert "6 samples" in result.stdout and "synthetic" in result.stdout and "shards" in result.stdout


@pytest.mark.parametrize("args, words", [
    (["run", "--source", "wayno", "--out", "X"], ["unknown source 'wayno'", "synthetic"]),
    (["run", "--source", "synthetic", "--out", "X", "--wrokers", "2"], ["--wrokers", "Allowed options", "--workers"]),
    (["run", "--source", "synthetic", "--out", "X", "--set", "shard.depth=half"],
     ["unknown key 'shard.depth'", "shard.depth_precision"]),
    (["run", "--source", "synthetic", "--out", "X", "--set", "shard.depth_precision=float16"],
     ["shard.depth_precision", "choose from half, float32"]),
    (["run", "--source", "synthetic", "--out", "X", "--set", "synthetic.seed=abc"], ["synthetic.seed", "int"]),
])
def test_bad_flags_fail_at_once_listing_what_is_allowed(args, words, tmp_path):
    result = run_cli(*args, cwd=str(tmp_path))
    assert result.returncode == 2
    for word in words:
        assert word in result.stderr, result.stderr
    assert not (tmp_path / "X").exists()


def test_run_help_documents_every_flag():
    text = run_cli("run", "--help").stdout
    for flag in ("--source", "--out", "--root", "--limit", "--workers", "--strict", "--config", "--set", "--force"):
        assert flag in text


def test_sources_lists_the_synthetic_adapter():
    result = run_cli("sources")
    assert result.returncode == 0 and "synthetic" in result.stdout and "synthetic.seed" in result.stdout


def test_inspect_writes_rgb_depth_and_a_point_cloud(half_run, tmp_path):
    first = read_manifests(str(half_run)).to_pylist()[0]
    key = first["key"]
    result = run_cli("inspect", str(half_run), "--key", key, "--out", str(tmp_path / "look"))
    assert result.returncode == 0, result.stderr
    rgb = codecs.decode_rgb((tmp_path / "look" / "rgb.png").read_bytes())
    picture = codecs.decode_rgb((tmp_path / "look" / "depth.png").read_bytes())
    assert rgb.shape == picture.shape
    header = (tmp_path / "look" / "points.ply").read_bytes().split(b"end_header\n")[0].decode()
    sample, _ = next(s for s in iter_shard(str(half_run / "shards" / first["shard"])) if s[0].key == key)
    assert f"element vertex {int(np.isfinite(sample.depth).sum())}" in header
    missing = run_cli("inspect", str(half_run), "--key", "synthetic/nope", "--out", str(tmp_path / "x"))
    assert missing.returncode == 2 and "not in the manifests" in missing.stderr


@pytest.mark.parametrize("command", [["filter", "NOPE", "--set", "filters.blur.max=0.5"], ["verify", "NOPE"],
                                     ["focal", "NOPE"]])
def test_commands_on_a_missing_run_directory_say_so(command, tmp_path):
    result = run_cli(*command, cwd=str(tmp_path))
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
