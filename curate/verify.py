"""`curate verify RUN`: re-read a run (local or any fsspec URL) and list everything that does not add up.

Checks, each reported as one line naming the file (and the sample) and the problem, never as a traceback:
``plan.json``, ``index.json`` and every ``_done`` marker parse; every task of the plan has its marker; the
manifests on disk are exactly those ``index.json`` lists, and each reads; the shards and the thumbnail tars on
disk are exactly those of ``index.json``; each one's size and sha256 match the index, and its member names are
valid keys of its source; no key is stored by two tasks; and, unless ``quick``, every sample's bytes match the
``crc32`` of its manifest row, every sample decodes through our codecs and passes ``Sample.validate()``, every
thumbnail decodes, and the keys per shard equal the manifests' rows stored in that shard. When a shard's sha256
differs, the samples whose ``crc32`` differs are named (in ``quick`` mode too).
"""

from __future__ import annotations

import hashlib
from collections import defaultdict

from curate.codecs import decode_rgb
from curate.sample import KEY_PATTERN, SampleError
from curate.store import Store
from manifests.read import ManifestError, listed_manifests, read_manifests
from sharding.format import THUMB_EXTENSION, ShardFormatError, decode_sample, iter_shard_members, sample_crc32


class _Hashing:
    """A read-only stream that hashes and counts what is read through it."""

    def __init__(self, f) -> None:
        self.f, self.digest, self.size = f, hashlib.sha256(), 0

    def read(self, n: int = -1) -> bytes:
        data = self.f.read(n)
        self.digest.update(data)
        self.size += len(data)
        return data


def scan_shard(store: Store, rel: str, decode: bool = False, thumbs: bool = False):
    """(sha256, bytes, keys in order, problems) of one tar, reading it once; ``decode`` decodes every sample
    (or thumbnail)."""
    keys, problems = [], []
    try:
        with store.open(rel) as raw:
            f = _Hashing(raw)
            try:
                for key, members in iter_shard_members(f, shard=rel):
                    keys.append(key)
                    if decode:
                        problems += _decode_problems(rel, key, members, thumbs)
            except ShardFormatError as exc:
                problems.append(str(exc))
            for _ in iter(lambda: f.read(1 << 20), b""):
                pass
    except OSError as exc:
        return "", 0, keys, [f"{rel}: unreadable ({exc})"]
    return f.digest.hexdigest(), f.size, keys, problems


def _decode_problems(rel: str, key: str, members: dict, thumbs: bool) -> list[str]:
    try:
        if thumbs:
            if set(members) != {THUMB_EXTENSION}:
                return [f"{rel}: {key}: expected only {THUMB_EXTENSION}, got {sorted(members)}"]
            decode_rgb(members[THUMB_EXTENSION])
        else:
            sample, _ = decode_sample(members, shard=rel, key=key)
            sample.validate()
    except (ShardFormatError, SampleError, ValueError) as exc:
        return [f"{rel}: {key}: {exc}"]
    return []


def _read_json(store: Store, rel: str, problems: list[str]):
    try:
        return store.read_json(rel)
    except FileNotFoundError:
        problems.append(f"{rel}: missing")
    except (ValueError, UnicodeDecodeError) as exc:
        problems.append(f"{rel}: not valid JSON ({exc})")
    return None


def _crc_problems(store: Store, rel: str, rows: list[dict]) -> list[str]:
    """Samples of one shard whose bytes ``[offset, offset + size)`` do not match their manifest ``crc32``."""
    problems = []
    try:
        with store.open(rel) as f:
            for row in sorted(rows, key=lambda r: r["offset"]):
                f.seek(row["offset"])
                data = f.read(row["size"])
                if len(data) != row["size"]:
                    problems.append(f"{rel}: {row['key']}: cut short (the shard ends inside this sample)")
                elif sample_crc32(data) != row["crc32"]:
                    problems.append(f"{rel}: {row['key']}: bytes differ from the manifest's crc32 (damaged)")
    except OSError as exc:
        problems.append(f"{rel}: unreadable ({exc})")
    return problems


def _folder_problems(store: Store, folder: str, listed: dict, what: str) -> list[str]:
    on_disk = {n for n in store.listdir(folder) if n.endswith(".tar")}
    problems = [f"{folder}/{n}: listed in index.json but missing" for n in sorted(set(listed) - on_disk)]
    problems += [f"{folder}/{n}: {what} on disk but not in index.json (stray)" for n in sorted(on_disk - set(listed))]
    return problems


def _key_problems(rel: str, keys: list[str], sources: set[str]) -> list[str]:
    bad = [k for k in keys if not KEY_PATTERN.match(k) or (sources and k.split("/", 1)[0] not in sources)]
    return [f"{rel}: member key {k!r} is not a valid key of {', '.join(sorted(sources)) or 'its source'}"
            for k in bad[:5]]


def _manifest_rows(run_dir: str, store: Store, index: dict, problems: list[str]) -> list[dict] | None:
    try:
        names = listed_manifests(run_dir)
    except ManifestError as exc:
        problems.append(str(exc))
        return None
    on_disk = {n for n in store.listdir("manifests") if n.endswith(".parquet")}
    problems += [f"manifests/{n}: on disk but not listed by index.json (stray; readers ignore it)"
                 for n in sorted(on_disk - set(names))]
    rows = []
    for name in names:
        try:
            rows += read_manifests(run_dir, columns=["key", "task", "status", "shard", "offset", "size", "crc32"],
                                   names=[name]).to_pylist()
        except ManifestError as exc:
            problems.append(str(exc))
    tasks_of = defaultdict(set)
    for row in rows:
        tasks_of[row["key"]].add(row["task"])
    twice = sorted(k for k, tasks in tasks_of.items() if len(tasks) > 1)
    problems += [f"key {k}: stored by more than one task ({sorted(tasks_of[k])})" for k in twice[:20]]
    return rows


def verify(run_dir: str, quick: bool = False) -> tuple[list[str], dict]:
    """(problems, summary). No problems means the run is complete and every shard is intact. A path that is no
    run directory at all raises FileNotFoundError."""
    store = Store(run_dir)
    if not store.exists("plan.json") and not store.exists("index.json"):
        raise FileNotFoundError(f"{run_dir}: no plan.json or index.json")
    problems: list[str] = []
    plan, index = _read_json(store, "plan.json", problems), _read_json(store, "index.json", problems)
    if not isinstance(index, dict) or not isinstance(index.get("shards"), list):
        if index is not None:
            problems.append("index.json: not a curate index (no shard list)")
        return problems, {"shards": 0, "checked": 0, "samples": 0, "quick": quick}
    done = [n for n in store.listdir("_done") if n.endswith(".json")]
    for name in done:
        _read_json(store, f"_done/{name}", problems)
    planned = plan.get("tasks", []) if isinstance(plan, dict) else []
    if len(done) != len(planned):
        problems.append(f"{len(done)} of {len(planned)} tasks have a _done marker: rerun `curate run` to finish")
    rows = _manifest_rows(run_dir, store, index, problems)
    stored = defaultdict(list)
    for row in rows or []:
        if row["shard"]:
            stored[row["shard"]].append(row)
    sources = set(index.get("sources", {}))
    checked = 0
    for folder, records, thumbs in (("shards", index["shards"], False), ("thumbs", index.get("thumbs", []), True)):
        listed = {r["name"]: r for r in records}
        problems += _folder_problems(store, folder, listed, "thumbnail tar" if thumbs else "shard")
        for name, record in sorted(listed.items()):
            rel = f"{folder}/{name}"
            if not store.exists(rel):
                continue
            problems += _check_tar(store, rel, record, thumbs, quick, sources, stored.get(name), rows is not None)
            checked += not thumbs
    summary = {"shards": len(index["shards"]), "checked": checked, "samples": index.get("num_samples", 0),
               "thumbs": len(index.get("thumbs", [])), "quick": quick}
    return problems, summary


def _check_tar(store, rel, record, thumbs, quick, sources, rows, have_rows) -> list[str]:
    sha, size, keys, problems = scan_shard(store, rel, decode=not quick, thumbs=thumbs)
    if size != record["bytes"]:
        problems.append(f"{rel}: {size} bytes, index.json says {record['bytes']} (truncated or rewritten)")
    sha_differs = sha != record["sha256"]
    if sha_differs:
        problems.append(f"{rel}: sha256 differs from index.json (corrupted or rewritten)")
    problems += _key_problems(rel, keys, sources)
    if len(keys) != record["count"]:
        problems.append(f"{rel}: {len(keys)} samples, index.json says {record['count']}")
    if thumbs or not have_rows:
        return problems
    if set(keys) != {r["key"] for r in rows or []}:
        problems.append(f"{rel}: keys differ from the manifests' rows for this shard")
    if (sha_differs or not quick) and rows:
        problems += _crc_problems(store, rel, [r for r in rows if r["crc32"] is not None])
    return problems
