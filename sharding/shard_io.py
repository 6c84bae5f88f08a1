"""Reading samples' bytes from shards, one process at a time: in place from a local disk; from object storage
through a byte-limited cache that a background prefetcher fills with whole shards.

Everything here belongs to the process that made it (`ShardReader`; the stream makes one per process, after a
DataLoader forks): fsspec filesystems (s3fs refuses an instance inherited across a fork), the prefetch threads,
and file descriptors.

**Local shards** are read in place, one ``os.pread`` per sample, through at most ``max_open`` descriptors (the
least recently used is closed first).

**Remote shards** are fetched whole, by at most ``prefetch`` background threads, in the order in which the
process's schedule will first need them (`ShardReader.want`), into the cache directory; samples are then read from
the local copy. Each byte is fetched once per epoch per cache directory. At most ``max_open`` shards are held per
process: the ones being read and the next ones fetched. A shard outside that window (more live shards than
``max_open``, or a sample read outside the schedule by ``Stream.read_row``), and a shard that the cache has no room
for, is read by one ranged request per sample instead, never by a read-ahead that re-fetches the rest of the shard.

**How a shard is fetched.** On S3, by one GET of a presigned URL (`presigned_get`): s3fs signs it, and ``urllib``
streams the body in 1 MiB ``readinto`` calls, which release the GIL. A sample whose bytes have landed is read
while the rest of its shard is still arriving (`_Landed`), so the first batch waits for one request, not for
whole shards. On the cores that decode, this path costs the reading process 0.2–0.5 ms of Python per MB, against
1.4–1.6 ms for s3fs's ``get_file`` (64 KiB awaits through aiobotocore); `bench/loader_throughput.py` prints both.
``fs.get_file`` (parallel parts above s3fs's block size) is used instead:
- for other stores;
- where the options change what a GET must send (``requester_pays``, ``s3_additional_kwargs``,
  ``version_aware``);
- for a shard whose presigned GET fails, and, after any failure but a missing object, for every later shard of
  that run (an endpoint that needs s3fs's own TLS or proxy settings, say).
When the reader's caller checks every sample's crc32, botocore does not also check each whole shard's
(`shard_options`).

**The cache** (`ShardCache`) is shared by every process that names the same directory (the DataLoader workers of
a rank, the ranks of a node): a shard is downloaded once, by the first process that claims it, and read by all.
Files are named by the shard's sha256 and size (content-addressed: never stale, shared by runs that hold the same
shard). The sizes of its files (complete shards, plus the full size of each download in flight) never add up to
more than ``cache_bytes``: space is reserved under a directory lock before a download starts, by evicting the
least recently used shards that no process holds. A held shard carries a shared ``flock``, which the kernel
releases when its process dies; a download left by a dead process is recognised the same way and removed.
"""

from __future__ import annotations

import concurrent.futures
import fcntl
import hashlib
import os
import threading
import time
import urllib.error
import urllib.request
from collections import Counter, OrderedDict
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager

from sharding.catalogue import Catalogue, filesystem, is_s3

PART = ".part"
SHARD_SUFFIX = ".tar"
GET_CHUNK = 1 << 20  # bytes per readinto of a presigned GET's body
PRESIGNED_SECONDS = 3600  # a URL is signed just before its one GET
GET_TIMEOUT = 60  # seconds a presigned GET's socket may wait on the store
CHANGES_A_GET = ("requester_pays", "s3_additional_kwargs", "version_aware")  # s3fs options a presigned GET lacks


def cache_name(sha256: str, size: int, url: str) -> str:
    """The cache file of a shard: its content digest (or its URL's, when the index has none) and its size."""
    digest = sha256 or hashlib.sha256(url.encode()).hexdigest()
    return f"{digest}-{int(size)}{SHARD_SUFFIX}"


def _reserved(name: str) -> int:
    """The size a download in flight has reserved: the number in its name (``DIGEST-SIZE.tar.part``)."""
    stem = name[: -len(SHARD_SUFFIX + PART)]
    try:
        return int(stem.rsplit("-", 1)[1])
    except (IndexError, ValueError):
        return 0


class ShardCache:
    """A directory of whole shards shared by processes, holding at most ``limit`` bytes (see the module doc)."""

    def __init__(self, directory: str, limit: int) -> None:
        os.makedirs(directory, exist_ok=True)
        self.directory, self.limit = directory, int(limit)
        self._lock_path = os.path.join(directory, ".lock")

    def acquire(self, name: str, size: int, download: Callable[[str], None]) -> int | None:
        """A read-only descriptor of the complete file ``name``, held (a shared lock, until it is closed) so no
        process evicts it; downloaded first by ``download(path)`` unless another process has it or is fetching it.
        None when it cannot fit: larger than the limit, or every other file held."""
        path = os.path.join(self.directory, name)
        part = path + PART
        while True:
            fd = self._hold(path)
            if fd is not None:
                return fd
            with self._locked():
                if os.path.exists(path):
                    continue
                waiter = _open_or_none(part, os.O_RDONLY)
                if waiter is None:
                    if not self._make_room(size):
                        return None
                    mine = os.open(part, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
                    fcntl.flock(mine, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a new file: never blocks
            if waiter is not None:  # another process is downloading it: wait until it is done (or dead)
                fcntl.flock(waiter, fcntl.LOCK_SH)
                os.close(waiter)
                with self._locked():
                    _remove_if_unheld(part)
                continue
            return self._download(path, part, mine, download)

    def usage(self) -> int:
        """Bytes the directory holds: complete shards plus what downloads in flight reserved (read under the
        directory lock, so a download being published is not counted twice)."""
        total = 0
        with self._locked():
            for entry in os.scandir(self.directory):
                if entry.name.endswith(SHARD_SUFFIX + PART):
                    total += _reserved(entry.name)
                elif entry.name.endswith(SHARD_SUFFIX):
                    total += _size_or_zero(entry)
        return total

    def remove(self, name: str) -> None:
        """Drop a cached file that turned out damaged (its holders keep reading what they have open)."""
        with self._locked():
            try:
                os.unlink(os.path.join(self.directory, name))
            except FileNotFoundError:
                pass

    def _download(self, path: str, part: str, fd: int, download: Callable[[str], None]) -> int:
        try:
            download(part)
        except BaseException:
            with self._locked():
                os.unlink(part)
            os.close(fd)
            raise
        with self._locked():  # publish and downgrade to a shared hold while no evictor can look
            os.replace(part, path)
            fcntl.flock(fd, fcntl.LOCK_SH)
        return fd

    @contextmanager
    def _locked(self):
        fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)

    @staticmethod
    def _hold(path: str) -> int | None:
        fd = _open_or_none(path, os.O_RDONLY)
        if fd is None:
            return None
        fcntl.flock(fd, fcntl.LOCK_SH)  # waits only while an evictor tests this file
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # evicted between the open and the lock
            os.close(fd)
            return None
        os.utime(path)  # most recently used
        return fd

    def _make_room(self, size: int) -> bool:
        """Under the directory lock: evict unheld shards, least recently used first, until ``size`` more fits."""
        if size > self.limit:
            return False
        used, candidates = 0, []
        for entry in os.scandir(self.directory):
            if entry.name.endswith(SHARD_SUFFIX + PART):
                if not _remove_if_unheld(entry.path):
                    used += _reserved(entry.name)
            elif entry.name.endswith(SHARD_SUFFIX):
                try:
                    stat = entry.stat()
                except FileNotFoundError:
                    continue
                used += stat.st_size
                candidates.append((stat.st_mtime, entry.path, stat.st_size))
        for _, victim, victim_size in sorted(candidates):
            if used + size <= self.limit:
                break
            if _remove_if_unheld(victim):
                used -= victim_size
        return used + size <= self.limit


def _open_or_none(path: str, flags: int) -> int | None:
    try:
        return os.open(path, flags)
    except FileNotFoundError:
        return None


def _size_or_zero(entry: os.DirEntry) -> int:
    try:
        return entry.stat().st_size
    except FileNotFoundError:
        return 0


def _remove_if_unheld(path: str) -> bool:
    """Delete ``path`` if no process holds it (a shared hold, or a download's exclusive one); True if gone."""
    fd = _open_or_none(path, os.O_RDONLY)
    if fd is None:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return False
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    os.close(fd)
    return True


def shard_options(storage_options: dict | None) -> dict:
    """S3 storage options for reading shards whose every sample is checked against its own crc32: botocore is told
    not to validate a GET's whole-object checksum as well (``response_checksum_validation = "when_required"``,
    unless the options say otherwise). That validation is a CRC32 of the whole body in Python's ``binascii``:
    a quarter to a third of the CPU time of fetching a shard on a 2-core VM (8 of 26 ms for an 8 MB shard;
    `bench/loader_throughput.py` prints it per MB), on the cores that decode."""
    options = dict(storage_options or {})
    config = dict(options.get("config_kwargs") or {})
    config.setdefault("response_checksum_validation", "when_required")
    options["config_kwargs"] = config
    return options


def presigned_get(url: str, fd: int, limit: int, landed: _Landed | None = None) -> int:
    """Stream the body of a GET of ``url`` into ``fd`` from offset 0, at most ``limit`` bytes (a body longer
    than that is cut there: the caller compares the size it expected); returns the bytes written. Raises
    ``urllib.error.HTTPError`` (``code`` 404: no such object) or another ``OSError``."""
    buffer = memoryview(bytearray(GET_CHUNK))
    written = 0
    with urllib.request.urlopen(urllib.request.Request(url), timeout=GET_TIMEOUT) as response:
        while written < limit:
            got = response.readinto(buffer[: min(GET_CHUNK, limit - written)])
            if not got:
                break
            os.pwrite(fd, buffer[:got], written)
            written += got
            if landed is not None:
                landed.advance(written)
    return written


class _Landed:
    """How much of a shard this process's download has written so far (in order, from byte 0), so that a
    sample whose bytes are all there is read before the download ends. Reads and the closing of the read
    descriptor happen under one lock, so a read never meets a closed (or reused) descriptor."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._fd: int | None = None
        self._written = 0
        self._ended = False

    def begin(self, path: str) -> None:
        """(The download.) Bytes start arriving in the file ``path``."""
        fd = os.open(path, os.O_RDONLY)
        with self._cond:
            if self._ended:
                os.close(fd)
            else:
                self._fd = fd

    def advance(self, written: int) -> None:
        with self._cond:
            self._written = written
            self._cond.notify_all()

    def end(self) -> None:
        """(The download, when it stops, whatever the outcome.) No more reads through here."""
        with self._cond:
            self._ended = True
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None
            self._cond.notify_all()

    def read(self, offset: int, size: int) -> bytes | None:
        """The bytes ``[offset, offset + size)`` once they have landed; None if the download ends first."""
        end = offset + size
        with self._cond:
            self._cond.wait_for(lambda: self._ended or (self._fd is not None and self._written >= end))
            if self._ended:
                return None
            return os.pread(self._fd, size, offset)


class ShardReader:
    """One process's reads of a catalogue's shards (see the module docstring). Not shared across processes."""

    def __init__(self, catalogue: Catalogue, *, max_open: int, prefetch: int, cache_dir: str, cache_bytes: int,
                 storage_options: dict | None = None, checked: bool = False) -> None:
        """``checked``: the caller checks every sample it reads against its crc32 (`Stream` with ``verify``), so
        a whole-shard download need not be checksummed again in transit (see `shard_options`)."""
        self.catalogue, self.max_open, self.prefetch = catalogue, max_open, prefetch
        self.cache_dir, self.cache_bytes, self.storage_options = cache_dir, cache_bytes, storage_options
        self.checked = checked
        self.pid = os.getpid()
        self.stats: Counter = Counter()
        self._stats_lock = threading.Lock()
        self._runs: dict[int, tuple] = {}
        self._local_fds: OrderedDict[int, int] = OrderedDict()
        self._held: OrderedDict[int, int] = OrderedDict()
        self._pending: dict[int, Future] = {}  # each with ``.landed``, its download's `_Landed`
        self._presign: dict[int, bool] = {}  # run → whether its shards are fetched by presigned GETs
        self._submitted: dict[int, int] = {}  # shard → releases seen when its fetch was submitted
        self._uncached: dict[int, int] = {}  # shard → releases seen when the cache had no room for it
        self._failed: set[int] = set()  # shards whose fetch raised (the stream skips their samples)
        self._releases = 0
        self._sizes: dict[int, int] = {}
        self._pool: ThreadPoolExecutor | None = None
        self._cache: ShardCache | None = None
        # what `want` last did nothing more to: (its shards, `_changes` then). A fetch ending, or a shard leaving
        # `_pending` elsewhere, adds to ``_changes`` (`_changed`), so the next call with the same shards looks again.
        self._settled: tuple[list[int], int] | None = None
        self._changes = 0

    # ------------------------------------------------------------------------------------------ locations

    def _run(self, run: int) -> tuple:
        """(filesystem, root path, is local) of a run, made in this process."""
        if run not in self._runs:
            from fsspec.implementations.local import LocalFileSystem

            url = self.catalogue.run_roots[run]
            fs, root = filesystem(url, shard_options(self.storage_options) if self.checked and is_s3(url) else
                                  self.storage_options)
            self._runs[run] = (fs, root, isinstance(fs, LocalFileSystem))
        return self._runs[run]

    def _where(self, shard: int) -> tuple:
        fs, root, local = self._run(int(self.catalogue.shard_run[shard]))
        return fs, f"{root}/shards/{self.catalogue.shard_names[shard]}", local

    def is_local(self, shard: int) -> bool:
        return self._run(int(self.catalogue.shard_run[shard]))[2]

    def size(self, shard: int) -> int:
        """The shard's size as stored now (raises FileNotFoundError for a missing shard)."""
        if shard not in self._sizes:
            fs, path, local = self._where(shard)
            self._sizes[shard] = os.path.getsize(path) if local else int(fs.size(path))
            self._count("size_requests", 0 if local else 1)
        return self._sizes[shard]

    # ---------------------------------------------------------------------------------------------- reads

    def read(self, shard: int, offset: int, size: int) -> bytes:
        """The bytes ``[offset, offset + size)`` of a shard (fewer at its end, if it is truncated)."""
        if self.is_local(shard):
            return os.pread(self._local_fd(shard), size, offset)
        pending = self._pending.get(shard)
        if pending is not None and not pending.done():
            started = time.perf_counter()
            data = pending.landed.read(offset, size)
            self._note_wait(started)
            if data is not None:
                self._count("early_reads", 1)
                return data
        fd = self._held_fd(shard)
        if fd is not None:
            return os.pread(fd, size, offset)
        self._count("range_requests", 1)
        fs, path, _ = self._where(shard)
        data = fs.cat_file(path, start=offset, end=offset + size)
        self._count("range_bytes", len(data))
        return data

    def _local_fd(self, shard: int) -> int:
        fd = self._local_fds.pop(shard, None)
        if fd is None:
            while len(self._local_fds) >= self.max_open:
                os.close(self._local_fds.popitem(last=False)[1])
            fd = os.open(self._where(shard)[1], os.O_RDONLY)
        self._local_fds[shard] = fd  # most recently used last
        return fd

    def _held_fd(self, shard: int) -> int | None:
        if shard in self._held:
            return self._held[shard]
        future = self._pending.pop(shard, None)
        if future is None:
            return None
        self._changed()
        if not future.done():
            started = time.perf_counter()
            concurrent.futures.wait([future])
            self._note_wait(started)
        if future.exception() is not None:  # a missing shard …: raised for the sample that needed it, not refetched
            self._failed.add(shard)
        fd = future.result()
        if fd is None:
            self._uncached[shard] = self._submitted.get(shard, self._releases)
            return None
        self._held[shard] = fd
        return fd

    def _note_wait(self, started: float) -> None:
        """Count a wait of the decode loop for bytes still in flight (one of a millisecond or more)."""
        waited = time.perf_counter() - started
        if waited >= 1e-3:
            self._count("waits", 1)
            self._count("wait_ms", round(waited * 1000))

    # ------------------------------------------------------------------------------------------- prefetch

    def want(self, shards: list[int]) -> None:
        """The shards this process will read next, in order of first use: hold the first ``max_open`` (fetching
        those not yet cached, ``prefetch`` at a time), release the others. Local shards need nothing. Called
        with the same shards as the last time and nothing changed since, it returns at once (a stream in one
        process calls it for every sample)."""
        shards = [s for s in shards if not self.is_local(s)][: self.max_open]
        if self._settled == (shards, self._changes):
            return
        changes = self._changes  # a fetch ending from here on is seen by the next call
        target = set(shards)
        for shard in [s for s in self._held if s not in target]:
            os.close(self._held.pop(shard))
            self._releases += 1
        for shard in [s for s, f in self._pending.items() if s not in target and (f.done() or f.cancel())]:
            _close_result(self._pending.pop(shard))
        for shard in [s for s, f in self._pending.items() if f.done() and f.exception() is None and f.result() is None]:
            self._pending.pop(shard)
            self._uncached[shard] = self._submitted.get(shard, self._releases)
        # a shard the cache had no room for is tried again once this process has released one
        self._uncached = {s: r for s, r in self._uncached.items() if s in target and r == self._releases}
        in_flight = sum(not f.done() for f in self._pending.values())
        for shard in shards:
            if in_flight >= self.prefetch or len(self._held) + len(self._pending) >= self.max_open:
                break
            if shard in self._held or shard in self._pending or shard in self._uncached or shard in self._failed:
                continue
            landed = _Landed()
            self._pending[shard] = self._threads().submit(self._fetch, shard, landed)
            self._pending[shard].landed = landed
            self._pending[shard].add_done_callback(self._fetch_ended)
            self._submitted[shard] = self._releases
            in_flight += 1
        self._settled = (shards, changes)

    def _fetch_ended(self, _: Future) -> None:
        self._changed()  # (a prefetch thread) ``want`` looks again: room to fetch more, or a result to take

    def _changed(self) -> None:
        """Count a change `want` must look at. Prefetch threads and the reading thread both count, so under a lock:
        ``+=`` is a read and a write, and an increment lost between them could leave the count at the value `want`
        settled on, hiding a fetch that ended."""
        with self._stats_lock:
            self._changes += 1

    def _threads(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.prefetch, thread_name_prefix="curate-prefetch")
        return self._pool

    def cache(self) -> ShardCache:
        if self._cache is None:
            self._cache = ShardCache(self.cache_dir, self.cache_bytes)
        return self._cache

    def _cache_name(self, shard: int, size: int) -> str:
        cat = self.catalogue
        return cache_name(cat.shard_sha256[shard], size, cat.shard_url(shard))

    def _fetch(self, shard: int, landed: _Landed) -> int | None:
        """(A prefetch thread.) The held descriptor of the shard's cached copy, downloading it if needed."""
        fs, path, _ = self._where(shard)
        expected = int(self.catalogue.shard_bytes[shard])
        if expected < 0:
            expected = self.size(shard)
        name = self._cache_name(shard, expected)
        run = int(self.catalogue.shard_run[shard])

        def download(target: str) -> None:
            if self._presigned(run):
                written = self._get_presigned(run, fs, path, target, expected, landed)
                if written is not None:
                    self._count("fetches", 1)
                    self._count("fetched_bytes", written)
                    return
            landed.end()  # s3fs rewrites the file from its start: no reads of it until it is complete
            fs.get_file(path, target)
            self._count("fetches", 1)
            self._count("fetched_bytes", os.path.getsize(target))

        try:
            fd = self.cache().acquire(name, expected, download)
        finally:
            landed.end()
        if fd is not None and os.fstat(fd).st_size != expected:  # the stored shard is not what the index says:
            self.cache().remove(name)  # read what it has (the samples' checks name the damage), never reuse it
        return fd

    def _presigned(self, run: int) -> bool:
        if run not in self._presign:
            options = self.storage_options or {}
            self._presign[run] = (is_s3(self.catalogue.run_roots[run])
                                  and not any(options.get(key) for key in CHANGES_A_GET))
        return self._presign[run]

    def _get_presigned(self, run: int, fs, path: str, target: str, expected: int, landed: _Landed) -> int | None:
        """Bytes written by one presigned GET of the shard into ``target``; None when it failed (the caller falls
        back to s3fs, which has its own retries and error mapping). Any failure but a missing object turns the
        run's presigned GETs off in this process."""
        try:
            with open(target, "r+b", buffering=0) as f:
                landed.begin(target)
                return presigned_get(fs.url(path, expires=PRESIGNED_SECONDS), f.fileno(), expected + 1, landed)
        except Exception as exc:  # noqa: BLE001 - TLS, proxies, throttling …: s3fs gets its chance
            self._count("presigned_failures", 1)
            if not (isinstance(exc, urllib.error.HTTPError) and exc.code == 404):
                self._presign[run] = False
            return None

    def forget(self, shard: int) -> None:
        """A sample of this shard's cached copy failed its check: drop the copy so no later reader trusts it."""
        if not self.is_local(shard) and (shard in self._held or shard in self._pending):
            if shard in self._pending:  # read before its download ended: remove the copy once it is published
                concurrent.futures.wait([self._pending[shard]])
            self.cache().remove(self._cache_name(shard, int(self.catalogue.shard_bytes[shard])))

    def _count(self, name: str, amount: int) -> None:
        with self._stats_lock:
            self.stats[name] += amount

    # ------------------------------------------------------------------------------------------- handles

    def open_handles(self) -> int:
        """Shard descriptors open now (local ones, held cached copies, fetches in flight or done)."""
        return len(self._local_fds) + len(self._held) + len(self._pending)

    def hold_only(self, shards: list[int]) -> None:
        """Between epochs: hold (and fetch) just these shards. A download of any other shard still in flight,
        which `want` cannot cancel (one whose samples were all read before it ended, say), is waited for and
        its descriptor closed, so nothing else stays open until the next epoch."""
        self.want(shards)
        for shard in [s for s in self._pending if s not in shards]:
            _close_result(self._pending.pop(shard), wait=True)
            self._changed()

    def release(self) -> None:
        """Close every shard descriptor (the cache keeps the files)."""
        self.hold_only([])
        while self._local_fds:
            os.close(self._local_fds.popitem()[1])

    def close(self) -> None:
        self.release()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def _close_result(future: Future, wait: bool = False) -> None:
    if future.cancelled() or (not wait and not future.done()):
        return
    try:
        fd = future.result()
    except Exception:  # a failed fetch of a shard no longer wanted: nothing to close
        return
    if fd is not None:
        os.close(fd)
