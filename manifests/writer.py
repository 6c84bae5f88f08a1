"""One parquet manifest per task, written under a temporary name and published by rename when complete."""

from __future__ import annotations

import os
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from manifests.schema import SCHEMA


class ManifestWriter:
    """Collects a task's rows in memory (a task is thousands of rows, not millions) and writes them at close."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.rows: list[dict[str, Any]] = []

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)

    def close(self) -> str:
        """Write the parquet file and publish it; returns its path."""
        table = pa.Table.from_pylist(self.rows, schema=SCHEMA)
        tmp = self.path + ".tmp"
        pq.write_table(table, tmp, compression="zstd", write_statistics=True)
        os.replace(tmp, self.path)
        return self.path
