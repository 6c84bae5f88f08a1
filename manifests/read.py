"""Reading a run's manifests as one table."""

from __future__ import annotations

import glob
import os

import pyarrow as pa
import pyarrow.parquet as pq

from manifests.schema import SCHEMA


def manifest_paths(run_dir: str) -> list[str]:
    """The published per-task manifests of a run, sorted."""
    return sorted(glob.glob(os.path.join(run_dir, "manifests", "*.parquet")))


def read_manifests(run_dir: str, columns: list[str] | None = None) -> pa.Table:
    """All rows of a run (every task), optionally only some columns."""
    paths = manifest_paths(run_dir)
    if not paths:
        return SCHEMA.empty_table() if columns is None else SCHEMA.empty_table().select(columns)
    return pa.concat_tables([pq.read_table(p, columns=columns) for p in paths])


def find_row(run_dir: str, key: str) -> dict | None:
    """The manifest row of one key, or None."""
    import pyarrow.compute as pc

    for path in manifest_paths(run_dir):
        table = pq.read_table(path, filters=pc.field("key") == key)
        if table.num_rows:
            return table.slice(0, 1).to_pylist()[0]
    return None
