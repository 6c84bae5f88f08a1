"""The stream's catalogue: one file per run written at finalize, the listed manifests as the fallback, never a
stray parquet, old runs without crc32."""

import json
import os
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from sharding.catalogue import CATALOGUE, CatalogueError, load_catalogue
from sharding.stream import Stream
from tests.conftest import small_run


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("catalogue") / "RUN"
    small_run(out, "shard.max_bytes=30000")
    return out


def columns(cat):
    return {name: getattr(cat, name).tolist() for name in ("shard", "offset", "size", "crc32", "run", "source",
                                                           "focal_bin", "weight", "shard_bytes")} | {
        "key": cat.key.to_pylist(), "shard_names": cat.shard_names, "sha": cat.shard_sha256}


def test_finalize_writes_one_file_that_equals_the_listed_manifests(run, tmp_path):
    assert (run / CATALOGUE).exists()
    with_file = load_catalogue([str(run)])
    assert with_file.fallbacks == [] and with_file.requests == 1 and len(with_file) == 18
    copy = tmp_path / "RUN"
    shutil.copytree(run, copy)
    os.remove(copy / CATALOGUE)
    from_manifests = load_catalogue([str(copy)])
    assert from_manifests.fallbacks == [str(copy)] and from_manifests.requests > 3
    assert columns(with_file) == columns(from_manifests)
    assert np.all(np.diff(with_file.shard) >= 0)  # canonical (shard, offset) order: a shard's rows are contiguous
    assert with_file.shard_rows[-1] == 18 and (with_file.crc32 >= 0).all()


@pytest.mark.parametrize("with_catalogue", [True, False])
def test_a_stray_manifest_is_never_adopted(run, tmp_path, with_catalogue):
    copy = tmp_path / "RUN"
    shutil.copytree(run, copy)
    first = sorted(os.listdir(copy / "manifests"))[0]
    shutil.copy(copy / "manifests" / first, copy / "manifests" / "copied-by-hand.parquet")
    if not with_catalogue:
        os.remove(copy / CATALOGUE)
    keys = [s["key"] for s in Stream([str(copy)], decode=False)]
    assert len(keys) == len(set(keys)) == 18


def test_the_manifests_named_by_index_json_are_the_ones_read(run, tmp_path):
    copy = tmp_path / "RUN"
    shutil.copytree(run, copy)
    os.remove(copy / CATALOGUE)
    index = json.loads((copy / "index.json").read_text())
    names = sorted(os.listdir(copy / "manifests"))
    index["manifests"] = names[:1]  # what finalize lists (issue 16 item 8); the _done markers are the fallback
    (copy / "index.json").write_text(json.dumps(index))
    only_first = pq.read_table(copy / "manifests" / names[0]).to_pylist()
    expected = sorted(r["key"] for r in only_first if r["status"] == "kept")
    assert sorted(load_catalogue([str(copy)]).key.to_pylist()) == expected


def test_a_run_written_before_crc32_existed_still_streams(run, tmp_path):
    copy = tmp_path / "RUN"
    shutil.copytree(run, copy)
    os.remove(copy / CATALOGUE)
    for i, name in enumerate(sorted(os.listdir(copy / "manifests"))):
        table = pq.read_table(copy / "manifests" / name)
        index = table.schema.get_field_index("crc32")
        nulls = pa.nulls(table.num_rows, pa.int64())
        table = table.remove_column(index) if i % 2 else table.set_column(index, "crc32", nulls)  # none, or nulls
        pq.write_table(table, copy / "manifests" / name)
    stream = Stream([str(copy)])
    assert (stream.catalogue.crc32 == -1).all()
    assert len(list(stream)) == 18 and stream.errors == []


def test_curate_filter_rewrites_the_catalogue(run, tmp_path):
    from curate.filtering import refilter

    copy = tmp_path / "RUN"
    shutil.copytree(run, copy)
    refilter(str(copy), ["filters.exposure.max_median=100"])
    kept = {r["key"] for name in os.listdir(copy / "manifests")
            for r in pq.read_table(copy / "manifests" / name).to_pylist() if r["status"] == "kept"}
    cat = load_catalogue([str(copy)])
    assert cat.fallbacks == [] and 0 < len(kept) < 18 and set(cat.key.to_pylist()) == kept


@pytest.mark.parametrize("damage, message", [
    ("catalogue", "catalogue.parquet: unreadable"), ("index", "index.json: broken JSON"),
    ("manifest", "unreadable manifest"), ("nothing", "not a finished curate run")])
def test_a_broken_run_is_a_message_naming_the_file(run, tmp_path, damage, message):
    copy = tmp_path / "RUN"
    shutil.copytree(run, copy)
    if damage != "catalogue":
        os.remove(copy / CATALOGUE)
    target = {"catalogue": copy / CATALOGUE, "index": copy / "index.json",
              "manifest": copy / "manifests" / sorted(os.listdir(copy / "manifests"))[0]}.get(damage)
    if target is None:
        os.remove(copy / "index.json")
    else:
        target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
    with pytest.raises(CatalogueError, match=message):
        load_catalogue([str(copy)])


def test_a_forked_worker_makes_its_own_s3_client_without_parsing_botocore_models_again(s3):
    """A DataLoader worker is forked each epoch and makes its own S3 filesystem (s3fs refuses an inherited one);
    its client must reuse the service models the parent parsed, not read botocore's JSON files again."""
    import botocore.loaders

    from sharding.catalogue import filesystem

    env, fs = s3
    fs.pipe("curate-test/RUN/x", b"12345")
    options = {"endpoint_url": env["FSSPEC_S3_ENDPOINT_URL"], "key": "test", "secret": "test"}
    parent, _ = filesystem("s3://curate-test/RUN", options, private=True)
    assert parent.size("curate-test/RUN/x") == 5  # the parent's client parses the models (the catalogue load)
    reads, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the worker: count JSON model files that its first request reads
        try:
            files = []
            original = botocore.loaders.JSONFileLoader.load_file
            botocore.loaders.JSONFileLoader.load_file = lambda self, path: files.append(path) or original(self, path)
            child, _ = filesystem("s3://curate-test/RUN", options)
            answer = {"size": child.size("curate-test/RUN/x"), "files": files,
                      "own_session": child.session is not parent.session}
        except BaseException as exc:  # noqa: BLE001 - reported to the parent, which fails the test
            answer = {"error": repr(exc)}
        os.write(write, json.dumps(answer).encode())
        os._exit(0)
    os.close(write)
    with os.fdopen(reads) as r:
        answer = json.loads(r.read() or "{}")
    os.waitpid(pid, 0)
    assert answer.get("size") == 5, answer
    assert answer["own_session"] and answer["files"] == []


@pytest.mark.parametrize("where", ["index", "catalogue", "manifest row"])
def test_a_shard_name_that_is_a_path_outside_the_run_is_refused(run, tmp_path, where):
    """Shard names come from the run's own files, which may be anyone's: ``../../x.tar`` would have the stream
    open (locally) or fetch (on a store) a file outside the run. Refused when the catalogue loads, naming it."""
    copy = tmp_path / "RUN"
    shutil.copytree(run, copy)
    (tmp_path / "outside.tar").write_bytes(b"\0" * 1024)
    escape = "../../outside.tar"
    if where == "catalogue":
        table = pq.read_table(copy / CATALOGUE)
        meta = json.loads(table.schema.metadata[b"curate"])
        meta["shards"][0]["name"] = escape
        pq.write_table(table.replace_schema_metadata({**table.schema.metadata, b"curate": json.dumps(meta)}),
                       copy / CATALOGUE)
    else:
        os.remove(copy / CATALOGUE)
    if where == "index":
        index = json.loads((copy / "index.json").read_text())
        index["shards"][0]["name"] = escape
        (copy / "index.json").write_text(json.dumps(index))
    if where == "manifest row":
        path = copy / "manifests" / sorted(os.listdir(copy / "manifests"))[0]
        table = pq.read_table(path)
        shard = pa.array([escape] * table.num_rows, table.schema.field("shard").type)
        pq.write_table(table.set_column(table.schema.get_field_index("shard"), "shard", shard), path)
    with pytest.raises(CatalogueError, match=r"shard name '\.\./\.\./outside\.tar' is not a file name"):
        load_catalogue([str(copy)])
