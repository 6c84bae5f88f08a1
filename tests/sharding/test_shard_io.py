"""The shared shard cache: a byte limit that always holds, held shards never evicted, one download per shard
across processes, leftovers of dead processes cleaned up."""

import multiprocessing
import os
import threading
import time

import pytest

from sharding.shard_io import ShardCache, cache_name


def writer(payload: bytes, calls: list | None = None, delay: float = 0.0):
    def download(path):
        if calls is not None:
            calls.append(path)
        time.sleep(delay)
        with open(path, "wb") as f:
            f.write(payload)
    return download


def test_the_byte_limit_always_holds_and_held_shards_are_never_evicted(tmp_path):
    cache = ShardCache(str(tmp_path / "cache"), limit=10_000)
    peak = [0]
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            peak[0] = max(peak[0], cache.usage())
            time.sleep(0.001)

    watcher = threading.Thread(target=watch)
    watcher.start()
    held = {}
    try:
        for i in range(3):  # 3 × 3000 bytes held: a fourth cannot fit while they are held
            held[i] = cache.acquire(cache_name("", 3000, f"s{i}"), 3000, writer(bytes([i]) * 3000, delay=0.01))
        assert cache.acquire(cache_name("", 3000, "s3"), 3000, writer(b"x" * 3000)) is None
        for i in range(3):
            assert os.pread(held[i], 3000, 0) == bytes([i]) * 3000
        os.close(held.pop(0))  # released: evictable, least recently used first
        fd = cache.acquire(cache_name("", 3000, "s3"), 3000, writer(b"y" * 3000))
        assert fd is not None and os.pread(fd, 4, 0) == b"yyyy"
        os.close(fd)
        for i in range(4, 12):  # churn through more shards than fit
            fd = cache.acquire(cache_name("", 2500, f"s{i}"), 2500, writer(b"z" * 2500, delay=0.005))
            assert fd is not None
            os.close(fd)
        assert all(os.pread(held[i], 3000, 0) == bytes([i]) * 3000 for i in held)  # still intact
        assert cache.acquire("too-big-20000.tar", 20_000, writer(b"")) is None
    finally:
        stop.set()
        watcher.join()
        for fd in held.values():
            os.close(fd)
    assert 0 < peak[0] <= 10_000


def _acquire_in_child(directory, name, payload, barrier, result):
    barrier.wait()
    calls = []
    fd = ShardCache(directory, 1 << 20).acquire(name, len(payload), writer(payload, calls, delay=0.3))
    result.put((len(calls), os.pread(fd, len(payload), 0) == payload))


def test_two_processes_wanting_one_shard_download_it_once(tmp_path):
    context = multiprocessing.get_context("fork")
    barrier, result = context.Barrier(2), context.Queue()
    name, payload = cache_name("ab" * 32, 4096, "u"), os.urandom(4096)
    children = [context.Process(target=_acquire_in_child, args=(str(tmp_path), name, payload, barrier, result))
                for _ in range(2)]
    for child in children:
        child.start()
    outcomes = [result.get(timeout=30) for _ in children]
    for child in children:
        child.join(timeout=30)
    assert sorted(calls for calls, _ in outcomes) == [0, 1] and all(ok for _, ok in outcomes)


def test_a_download_left_by_a_dead_process_is_removed_and_redone(tmp_path):
    cache = ShardCache(str(tmp_path), limit=10_000)
    name = cache_name("", 4000, "s")
    (tmp_path / (name + ".part")).write_bytes(b"half")  # nobody holds it: its process died
    (tmp_path / (cache_name("", 4000, "t") + ".part")).write_bytes(b"")
    assert cache.usage() == 8000  # reservations count at their full size until recognised as dead
    calls = []
    fd = cache.acquire(name, 4000, writer(b"w" * 4000, calls))
    assert fd is not None and len(calls) == 1 and os.pread(fd, 4000, 0) == b"w" * 4000
    assert cache.usage() == 4000  # the other dead reservation was cleared to make room
    os.close(fd)


def test_a_failed_download_leaves_nothing_behind(tmp_path):
    cache = ShardCache(str(tmp_path), limit=10_000)

    def broken(path):
        open(path, "wb").write(b"partial")
        raise FileNotFoundError("gone")

    with pytest.raises(FileNotFoundError):
        cache.acquire(cache_name("", 100, "s"), 100, broken)
    assert cache.usage() == 0 and [p for p in os.listdir(tmp_path) if not p.startswith(".")] == []


# ------------------------------------------------------------------------ presigned GETs, reads as bytes land


class _SlowBody:
    """A real HTTP server on loopback whose one object is sent in two halves: the second only once ``go`` is
    set. Its Content-Length says ``claimed`` bytes (a body that ends early, or that runs on past what the
    reader allows, is how a damaged or replaced object reaches a reader)."""

    def __init__(self, body: bytes, claimed: int | None = None) -> None:
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        self.go = threading.Event()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 - http.server's name
                self.send_response(200)
                self.send_header("Content-Length", str(len(body) if claimed is None else claimed))
                self.end_headers()
                half = len(body) // 2
                self.wfile.write(body[:half])
                self.wfile.flush()
                outer.go.wait(10)
                self.wfile.write(body[half:])

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/shard.tar"

    def close(self) -> None:
        self.go.set()
        self.server.shutdown()
        self.server.server_close()


def _download_in_thread(url: str, path: str, limit: int, landed):
    from sharding.shard_io import presigned_get

    result = {}

    def run():
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            landed.begin(path)
            result["written"] = presigned_get(url, fd, limit, landed)
        except Exception as exc:  # noqa: BLE001 - the test reads it
            result["error"] = exc
        finally:
            landed.end()
            os.close(fd)

    thread = threading.Thread(target=run)
    thread.start()
    return thread, result


def test_a_sample_is_read_as_soon_as_its_bytes_land_before_the_rest_of_the_shard(tmp_path):
    from sharding.shard_io import _Landed

    body = os.urandom(3 << 20)  # three GET_CHUNKs: the first half lands while the server holds the second back
    server = _SlowBody(body)
    try:
        landed = _Landed()
        thread, result = _download_in_thread(server.url, str(tmp_path / "s.tar.part"), len(body) + 1, landed)
        assert landed.read(1000, 5000) == body[1000:6000]  # returned while the server still holds the rest
        assert not server.go.is_set() and thread.is_alive()
        server.go.set()
        assert landed.read(len(body) - 100, 100) in (body[-100:], None)  # the tail, or the download had ended
        thread.join(10)
        assert result == {"written": len(body)}
        assert (tmp_path / "s.tar.part").read_bytes() == body
        assert landed.read(0, 10) is None  # ended: later reads go to the complete, held copy
    finally:
        server.close()


def test_a_body_past_the_limit_is_cut_and_a_short_one_ends_every_waiting_read(tmp_path):
    from sharding.shard_io import _Landed

    body = os.urandom(100_000)
    server = _SlowBody(body)
    server.go.set()
    try:
        landed = _Landed()
        thread, result = _download_in_thread(server.url, str(tmp_path / "long.part"), 60_001, landed)
        thread.join(10)
        assert result == {"written": 60_001} and os.path.getsize(tmp_path / "long.part") == 60_001
    finally:
        server.close()
    short = _SlowBody(body, claimed=200_000)  # the connection closes 100,000 bytes short of its length
    short.go.set()
    try:
        landed = _Landed()
        thread, result = _download_in_thread(short.url, str(tmp_path / "short.part"), 200_001, landed)
        assert landed.read(150_000, 10) is None  # never lands: the waiting read ends with the download
        thread.join(10)
        assert "error" in result or result.get("written") == 100_000
    finally:
        short.close()
