"""`curate filter` re-decides from stored scores; `curate report` shows what the thresholds do."""

import json

import pytest

from curate.codecs import decode_rgb
from curate.config import ConfigError
from curate.filtering import refilter
from curate.report import write_filter_report
from manifests.read import read_manifests
from sharding.index import read_index
from tests.conftest import small_run


def statuses(run_dir):
    return {r["key"]: (r["status"], r["reason"]) for r in read_manifests(str(run_dir)).to_pylist()}


def test_stricter_then_looser_thresholds_drop_and_restore_without_reading_images(tmp_path):
    out = tmp_path / "RUN"
    small_run(out)
    before = statuses(out)
    assert all(s == "kept" for s, _ in before.values())
    for shard in (out / "shards").iterdir():  # prove no image is read: shards become unreadable
        shard.write_bytes(b"")
    result = refilter(str(out), ["filters.blur.max=0.0"])
    after = statuses(out)
    assert set(after.values()) == {("dropped", "blur_high")} and result["changes"] == {"kept→dropped": 18}
    index = read_index(str(out))
    assert index["num_kept"] == 0 and sum(len(s["skip_keys"]) for s in index["shards"]) == 18
    assert json.loads((out / "stats.json").read_text())["by_source"]["synthetic"]["dropped_reasons"] == {
        "blur_high": 18}
    refilter(str(out), ["filters.blur.max=0.52"])
    assert statuses(out) == before and read_index(str(out))["num_kept"] == 18
    history = json.loads((out / "filters.json").read_text())["history"]
    assert [h["set"] for h in history] == [["filters.blur.max=0.0"], ["filters.blur.max=0.52"]]


def test_a_sample_dropped_at_run_time_and_not_stored_cannot_come_back(tmp_path):
    out = tmp_path / "RUN"
    small_run(out, "filters.exposure.min_contrast=300", limit=4)
    assert {s for s, _ in statuses(out).values()} == {"dropped"}
    refilter(str(out), ["filters.exposure.min_contrast=12"])
    assert {r.split(":")[0] for _, r in statuses(out).values()} == {"not_stored"}


def test_with_store_dropped_a_looser_threshold_brings_samples_back(tmp_path):
    out = tmp_path / "RUN"
    small_run(out, "filters.exposure.min_contrast=300", "shard.store_dropped=true", limit=4)
    index = read_index(str(out))
    assert index["num_samples"] == 4 and index["num_kept"] == 0
    refilter(str(out), ["filters.exposure.min_contrast=12"])
    assert {s for s, _ in statuses(out).values()} == {"kept"} and read_index(str(out))["num_kept"] == 4


@pytest.mark.parametrize("item, words", [
    ("shard.max_bytes=5", "takes filters.* keys"),
    ("filters.blur.maxx=1", "takes filters.* keys"),
    ("filters.depth_range.range=0,5", "changes pixels"),
    ("filters.blur.max=high", "expected float"),
])
def test_bad_settings_are_refused_before_anything_changes(tmp_path, item, words):
    out = tmp_path / "RUN"
    small_run(out, limit=2)
    before = statuses(out)
    with pytest.raises(ConfigError, match=words):
        refilter(str(out), [item])
    assert statuses(out) == before


def test_report_has_counts_and_a_contact_sheet_per_filter(tmp_path):
    out = tmp_path / "RUN"
    small_run(out, "filters.blur.max=0.35")
    written = write_filter_report(str(out), per_end=3)
    names = {p.split("/")[-1] for p in written}
    assert {"filters.html", "filters.json", "filter_blur.png", "filter_exposure.png", "filter_topdown.png"} <= names
    sheet = decode_rgb((out / "report" / "filter_blur.png").read_bytes())
    assert sheet.shape[0] > 2 * 120 and sheet.std() > 10  # two strips of real thumbnails, not blank
    page = (out / "report" / "filters.html").read_text()
    assert "blur_high" in page and "filter_blur.png" in page
    counts = json.loads((out / "report" / "filters.json").read_text())
    assert counts["by_source"]["synthetic"]["dropped"] == counts["by_source"]["synthetic"]["dropped_reasons"][
        "blur_high"] > 0


def test_thumbnails_cover_every_sample_that_was_not_an_error(tmp_path):
    from sharding.format import iter_thumbnails

    out = tmp_path / "RUN"
    small_run(out, limit=5)
    keys = [k for path in sorted((out / "thumbs").iterdir()) for k, rgb in iter_thumbnails(str(path))]
    assert sorted(keys) == sorted(statuses(out)) and len(keys) == 5


def test_tasks_redone_after_a_filter_follow_the_filters_thresholds(tmp_path):
    out = tmp_path / "RUN"
    small_run(out)
    refilter(str(out), ["filters.blur.max=0.0"])
    (out / "_done" / "00001.json").unlink()  # as if that task had died and is redone
    small_run(out)
    assert set(statuses(out).values()) == {("dropped", "blur_high")}
    history = json.loads((out / "filters.json").read_text())["history"]
    assert history == [{"set": ["filters.blur.max=0.0"]}]
