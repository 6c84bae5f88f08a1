"""Reading a run's manifests as one table (the run directory may be a local path or any fsspec URL)."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq

from manifests.schema import SCHEMA


def _filesystem(run_dir: str):
    import fsspec

    fs, root = fsspec.core.url_to_fs(run_dir)
    return fs, root.rstrip("/")


def manifest_paths(run_dir: str) -> list[str]:
    """The published per-task manifests of a run, sorted (paths on the run's filesystem)."""
    fs, root = _filesystem(run_dir)
    return sorted(fs.glob(f"{root}/manifests/*.parquet"))


def read_manifests(run_dir: str, columns: list[str] | None = None) -> pa.Table:
    """All rows of a run (every task), optionally only some columns."""
    fs, _ = _filesystem(run_dir)
    paths = manifest_paths(run_dir)
    if not paths:
        return SCHEMA.empty_table() if columns is None else SCHEMA.empty_table().select(columns)
    return pa.concat_tables([pq.read_table(p, columns=columns, filesystem=fs) for p in paths])


def find_row(run_dir: str, key: str) -> dict | None:
    """The manifest row of one key, or None."""
    import pyarrow.compute as pc

    fs, _ = _filesystem(run_dir)
    for path in manifest_paths(run_dir):
        table = pq.read_table(path, filters=pc.field("key") == key, filesystem=fs)
        if table.num_rows:
            return table.slice(0, 1).to_pylist()[0]
    return None
