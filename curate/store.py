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
import re
import shutil
import socket
import tempfile
import threading
import time
from typing import Any

LOCK = ".lock"
STALE_LOCK_SECONDS = 120.0  # object storage: a lock not refreshed for this long belonged to a dead run
HEARTBEAT_SECONDS = 20.0
# What a run directory holds, by folder: the names curate itself gives its files (`--force` deletes only these).
OWN_FILES = {
    "": re.compile(r"(config|plan|index|stats|filters)\.json(\.tmp)?|(weights|catalogue)\.parquet(\.tmp)?"),
    "shards": re.compile(r"[A-Za-z0-9_.-]+-\d{5}-\d{4}\.tar(\.tmp)?"),
    "thumbs": re.compile(r"[A-Za-z0-9_.-]+-\d{5}-\d{4}\.tar(\.tmp)?"),
    "manifests": re.compile(r"[A-Za-z0-9_.-]+-\d{5}\.parquet(\.tmp)?"),
    "logs": re.compile(r"[A-Za-z0-9_.-]+-\d{5}\.log"),
    "_done": re.compile(r"\d{5}\.json(\.tmp)?"),
    "report": re.compile(r"(focal\.(png|html|json)|render_plan\.json|filters\.(html|json)|filter_[a-z_]+\.png"
                         r"|check\.(html|json)|check[_-][A-Za-z0-9_-]*\.png)(\.tmp)?"),
}


class RunLockedError(RuntimeError):
    """Another process holds the run directory's lock; the message names it."""


class NotARunError(RuntimeError):
    """A path that is not (verifiably) a curate run directory; the message says why."""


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
        """Relative paths matching a pattern under the run directory, sorted (the run directory's own path is
        literal: its glob characters match only themselves)."""
        from adapters._io import escape_glob

        prefix = self.root + "/"
        found = self.fs.glob(f"{escape_glob(self.root)}/{pattern}")
        return sorted(p[len(prefix):] if p.startswith(prefix) else p for p in found)

    def listdir(self, rel: str = "") -> list[str]:
        """Names directly inside a folder of the run directory ([] when it does not exist), sorted."""
        path = self.path(rel) if rel else self.root
        try:
            return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(path, detail=False))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def is_file(self, rel: str = "") -> bool:
        return self.fs.isfile(self.path(rel) if rel else self.root)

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


# ------------------------------------------------------------------------------------------- ownership, lock


def read_own_config(store: Store) -> dict:
    """The run's ``config.json`` if curate wrote it (an object whose ``hash`` is the hash of its ``config``),
    else `NotARunError` saying what is wrong."""
    from curate.config import RunConfig

    try:
        data = store.read_json("config.json")
    except (ValueError, UnicodeDecodeError) as exc:
        raise NotARunError(f"{store.url}/config.json is not valid JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("config"), dict) or "hash" not in data:
        raise NotARunError(f"{store.url}/config.json was not written by curate (not a run's config object)")
    try:
        same = RunConfig.from_dict(data["config"]).hash() == data["hash"]
    except (TypeError, ValueError):
        same = False
    if not same:
        raise NotARunError(f"{store.url}/config.json was not written by curate (its hash does not match)")
    return data


def remove_run_files(store: Store) -> list[str]:
    """Delete what a curate run directory holds, and only that: the files curate names (`OWN_FILES`), its
    staging folder, then the folders left empty. Refuses (`NotARunError`) unless ``config.json`` is curate's.
    Returns the removed paths."""
    read_own_config(store)
    removed = []
    for folder, pattern in OWN_FILES.items():
        for name in store.listdir(folder):
            rel = f"{folder}/{name}" if folder else name
            if pattern.fullmatch(name) and store.is_file(rel):
                store.fs.rm(store.path(rel))
                removed.append(rel)
        if folder and store.local and store.exists(folder) and not store.listdir(folder):
            os.rmdir(store.path(folder))
    if store.exists(".staging"):
        store.remove(".staging")
        removed.append(".staging")
    return removed


class RunLock:
    """One writer per run directory. Locally an ``flock`` on ``RUN/.lock`` (the kernel drops it when its process
    dies, however it dies, so a killed run's lock is never stale); on object storage a ``.lock`` object naming
    its holder, refreshed every `HEARTBEAT_SECONDS` and taken over once `STALE_LOCK_SECONDS` old (or at once when
    its holder was a process of this host that is gone). Taking it never waits: a second run refuses at once."""

    def __init__(self, store: Store, command: str = "curate run") -> None:
        self.store, self.command = store, command
        self.token = f"{socket.gethostname()}:{os.getpid()}:{time.time():.6f}"
        self._file = None
        self._stop = threading.Event()

    def __enter__(self) -> RunLock:
        holder = {"host": socket.gethostname(), "pid": os.getpid(), "command": self.command, "since": time.time(),
                  "token": self.token}
        if self.store.local:
            self._lock_local(holder)
        else:
            self._lock_remote(holder)
        return self

    def _lock_local(self, holder: dict) -> None:
        import fcntl

        os.makedirs(self.store.root, exist_ok=True)
        self._file = open(self.store.path(LOCK), "a+")  # noqa: SIM115 - held open for the lock's lifetime
        try:
            fcntl.flock(self._file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._file.seek(0)
            text = self._file.read().strip()
            self._file.close()
            self._file = None
            raise RunLockedError(f"{self.store.url} is in use by another process ({text or 'unknown'}); "
                                 "wait for it to finish, or use another --out") from None
        self._file.seek(0)
        self._file.truncate()
        self._file.write(f"{holder['command']} pid {holder['pid']} on {holder['host']}\n")
        self._file.flush()

    def _lock_remote(self, holder: dict) -> None:
        if self.store.exists(LOCK):
            try:
                old = self.store.read_json(LOCK)
            except (ValueError, OSError):
                old = {}
            if isinstance(old, dict) and not _stale(old):
                raise RunLockedError(
                    f"{self.store.url} is in use by {old.get('command', 'another process')} (pid {old.get('pid')} on "
                    f"{old.get('host')}); wait for it, or remove {LOCK} if that run is gone")
        self.store.write_json(LOCK, {**holder, "beat": time.time()})
        if self.store.read_json(LOCK).get("token") != self.token:
            raise RunLockedError(f"{self.store.url}: another process took the lock at the same moment")
        thread = threading.Thread(target=self._beat, args=(holder,), daemon=True)
        thread.start()

    def _beat(self, holder: dict) -> None:
        while not self._stop.wait(HEARTBEAT_SECONDS):
            try:
                self.store.write_json(LOCK, {**holder, "beat": time.time()})
            except OSError:
                pass

    def __exit__(self, *exc) -> None:
        if self._file is not None:
            self._file.close()  # closing drops the flock; the file stays (removing it would race a new run)
            self._file = None
        elif not self.store.local:
            self._stop.set()
            try:
                if self.store.read_json(LOCK).get("token") == self.token:
                    self.store.remove(LOCK)
            except (OSError, ValueError):
                pass


def _stale(lock: dict) -> bool:
    if time.time() - float(lock.get("beat", 0)) > STALE_LOCK_SECONDS:
        return True
    if lock.get("host") == socket.gethostname():
        try:
            pid = int(lock.get("pid", 0))
            if pid <= 0:
                return True
            os.kill(pid, 0)
        except (ProcessLookupError, ValueError, TypeError):
            return True
        except PermissionError:
            return False
    return False
