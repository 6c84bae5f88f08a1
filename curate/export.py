"""`curate export RUN --format folder --out DIR`: the kept samples of a run, back out in the folder format.

Sample ``source/a/b/c`` goes to ``DIR/a/b/c/`` with ``image.png`` (lossless), ``depth.exr`` (float32: what was
stored, exactly) and ``meta.json`` (intrinsics in pixels, label type, metric, pose, gravity, domain, scene), so
``curate run --source folder --root DIR --set folder.name=source`` reads the same samples under the same keys.
"""

from __future__ import annotations

import os

from adapters.folder import write_sample
from curate.store import Store
from sharding.format import decode_sample, iter_shard_members

FORMATS = ("folder",)


def export(run_dir: str, out: str, fmt: str = "folder") -> int:
    """Write every kept sample; returns how many."""
    if fmt not in FORMATS:
        raise ValueError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    store = Store(run_dir)
    index = store.read_json("index.json")
    written = 0
    for shard in index["shards"]:
        skip = set(shard.get("skip_keys", []))
        with store.open(f"shards/{shard['name']}") as f:
            for key, members in iter_shard_members(f, shard=shard["name"]):
                if key in skip:
                    continue
                sample, _ = decode_sample(members, shard=shard["name"], key=key)
                _write(sample, os.path.join(out, *key.split("/")[1:]))
                written += 1
    return written


def _write(sample, folder: str) -> None:
    write_sample(folder, sample.rgb, sample.depth, {
        "intrinsics": sample.intrinsics, "label_type": sample.label_type, "metric": bool(sample.metric),
        "cam_to_world": sample.cam_to_world, "gravity": sample.gravity,
        "domain": sample.domain, "scene": sample.scene, "lineage": sample.lineage,
    })
