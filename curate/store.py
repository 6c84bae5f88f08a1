"""A run directory on any fsspec filesystem (a local path, ``file://``, ``s3://``, ``gs://`` …).

A task writes everything into a local staging folder first (shards, thumbnails, manifest, log, each complete
under its final name), then publishes: on a local filesystem by ``os.replace`` into place (atomic; staging lives
inside the run directory, on the same filesystem), elsewhere by uploading each file to its final name. Either
way the task's ``_done`` marker is written last and lists what was published, so a file that no marker lists is
an unfinished attempt's leftover, and the next run of the task deletes it.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from typing import Any


def write_json(path: str, obj: Any) -> None:
    """Write a local JSON file whole: under a temporary name, then renamed (sorted keys, indented)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
    os.replace(path + ".tmp", path)


class Store:
    def __init__(self, url: str) -> None:
        import fsspec
        from fsspec.implementations.local import LocalFileSystem

        self.url = url
        self.fs, self.root = fsspec.core.url_to_fs(url)
        self.root = self.root.rstrip("/")
        self.local = isinstance(self.fs, LocalFileSystem)

    def path(self, *parts: str) -> str:
        return "/".join([self.root, *parts])

    def exists(self, rel: str) -> bool:
        return self.fs.exists(self.path(rel))

    def read_json(self, rel: str) -> Any:
        with self.fs.open(self.path(rel), "r") as f:
            return json.load(f)

    def write_json(self, rel: str, obj: Any) -> None:
        """Write JSON whole: by rename on a local filesystem, as a single object upload elsewhere."""
        if self.local:
            write_json(self.path(rel), obj)
        else:
            self.fs.pipe_file(self.path(rel), json.dumps(obj, indent=1, sort_keys=True).encode())

    def glob(self, pattern: str) -> list[str]:
        """Relative paths matching a pattern under the run directory, sorted."""
        prefix = self.root + "/"
        return sorted(p[len(prefix):] if p.startswith(prefix) else p for p in self.fs.glob(self.path(pattern)))

    def remove(self, rel: str) -> None:
        if self.exists(rel):
            self.fs.rm(self.path(rel), recursive=True)

    def makedirs(self, *rels: str) -> None:
        if self.local:
            for rel in rels:
                os.makedirs(self.path(rel), exist_ok=True)

    def staging(self, task: int | str) -> str:
        """An empty local folder for a task's (or another writer's) files before they are published."""
        name = f"{task:05d}" if isinstance(task, int) else task
        if self.local:
            folder = self.path(".staging", name)
            shutil.rmtree(folder, ignore_errors=True)
            os.makedirs(folder)
            return folder
        return tempfile.mkdtemp(prefix=f"curate-{name}-")

    def publish(self, local_path: str, rel: str) -> None:
        """Move a finished local file to its final place in the run directory."""
        if self.local:
            os.makedirs(os.path.dirname(self.path(rel)), exist_ok=True)
            os.replace(local_path, self.path(rel))
        else:
            self.fs.put_file(local_path, self.path(rel))
            os.remove(local_path)

    def open(self, rel: str, mode: str = "rb"):
        return self.fs.open(self.path(rel), mode)
