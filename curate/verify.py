"""`curate verify RUN`: re-read a run (local or any fsspec URL) and list everything that does not add up.

Checks: every task of the plan has its marker; the shards on disk are exactly those of ``index.json``; each
shard's size and sha256 match the index; and, unless ``quick``, every sample of every shard decodes through our
codecs, passes ``Sample.validate()``, and the keys per shard equal the manifests' rows stored in that shard.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict

from curate.sample import SampleError
from curate.store import Store
from manifests.read import read_manifests
from sharding.format import ShardFormatError, decode_sample, iter_shard_members


def _sha256(store: Store, rel: str) -> str:
    digest = hashlib.sha256()
    with store.open(rel) as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _decode_all(store: Store, rel: str) -> tuple[list[str], list[str]]:
    keys, problems = [], []
    try:
        with store.open(rel) as f:
            for key, members in iter_shard_members(f, shard=rel):
                try:
                    sample, _ = decode_sample(members, shard=rel, key=key)
                    sample.validate()
                except (ShardFormatError, SampleError, ValueError) as exc:
                    problems.append(f"{rel}: {key}: {exc}")
                keys.append(key)
    except ShardFormatError as exc:
        problems.append(str(exc))
    return keys, problems


def verify(run_dir: str, quick: bool = False) -> tuple[list[str], dict]:
    """(problems, summary). No problems means the run is complete and every shard is intact."""
    store = Store(run_dir)
    problems: list[str] = []
    planned = store.read_json("plan.json")["tasks"]
    done = store.glob("_done/*.json")
    if len(done) != len(planned):
        problems.append(f"{len(done)} of {len(planned)} tasks have a _done marker: rerun `curate run` to finish")
    index = store.read_json("index.json")
    listed = {s["name"]: s for s in index["shards"]}
    on_disk = {rel.split("/", 1)[1] for rel in store.glob("shards/*.tar")}
    problems += [f"shards/{n}: listed in index.json but missing" for n in sorted(set(listed) - on_disk)]
    problems += [f"shards/{n}: on disk but not in index.json" for n in sorted(on_disk - set(listed))]
    stored = defaultdict(set)
    if not quick:
        for row in read_manifests(run_dir, columns=["key", "shard"]).to_pylist():
            if row["shard"]:
                stored[row["shard"]].add(row["key"])
    checked = 0
    for name, record in sorted(listed.items()):
        rel = f"shards/{name}"
        if name not in on_disk:
            continue
        size = store.fs.size(store.path(rel))
        if size != record["bytes"]:
            problems.append(f"{rel}: {size} bytes, index.json says {record['bytes']}")
        if _sha256(store, rel) != record["sha256"]:
            problems.append(f"{rel}: sha256 differs from index.json (corrupted or rewritten)")
        if not quick:
            keys, decode_problems = _decode_all(store, rel)
            problems += decode_problems
            if len(keys) != record["count"]:
                problems.append(f"{rel}: {len(keys)} samples, index.json says {record['count']}")
            if set(keys) != stored.get(name, set()):
                problems.append(f"{rel}: keys differ from the manifests' rows for this shard")
        checked += 1
    summary = {"shards": len(listed), "checked": checked, "samples": index["num_samples"], "quick": quick}
    return problems, summary
