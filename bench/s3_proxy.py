"""A loopback S3 store for benchmarks: moto's S3 application served on two ports of one process, one of them
through a middleware that waits ``delay`` seconds before each response (as a cloud store's time to first byte
does) and counts requests and body bytes.

Loopback only (both listen on 127.0.0.1) and bounded: at most ``MAX_CONNECTIONS`` client connections served at
once per port (others wait to be accepted), sockets with a timeout. The store runs in its own process, so it never
takes the benchmarked process's GIL. ``GET /__proxy__/stats`` and ``POST /__proxy__/reset`` (on the delayed port)
read and zero the counters (never delayed or counted).

It used to be moto behind a separate proxy process that relayed each response. The relay cost 1.1–1.4 ms of CPU
per MB (0.05–0.06 s of an epoch of 44 MB, 40 % of the store's CPU) on the cores the benchmarked loaders decode on,
where a real store's CPU is not the client's. A middleware in moto's process delays and counts the same responses
without copying them again: the store took 0.06–0.08 s of CPU per such epoch, against 0.12–0.15 s before, and
0.04–0.06 s (a 2-worker epoch of 14 GETs) now that it serves S3 alone (below; `bench/loader_throughput.py`
prints it).

The application is moto's S3 backend alone (``create_backend_app("s3")``), not ``moto.server``'s dispatcher of
every AWS service. For each request that dispatcher compares the host (here 127.0.0.1) with the names of moto's
service packages, which it finds by listing moto's package directory and testing each of its ~180 entries with
``isdir`` (``moto/backends.py``, ``list_of_moto_modules``; twice per request): 40 % of moto's CPU per GET. A
store has no such cost. With S3 alone moto takes 1.5 ms of CPU per 1-byte GET and 2.0 ms per whole 2.8 MB shard,
against 2.6–3.0 and 2.9–3.5 through the dispatcher (a GET of each of 16 shards, 5 times).

    with loopback_s3(delay=0.020) as store:      # store.direct: no delay, not counted; store.endpoint: delayed
        ...; store.reset(); ...; print(store.stats())   # {"requests": …, "bytes": …, "by_method": {…}}

    python bench/s3_proxy.py [--direct-port P] [--port Q] [--delay 0.02]   # the store alone
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from contextlib import contextmanager

MAX_CONNECTIONS = 64
SOCKET_TIMEOUT = 60
CONTROL = "/__proxy__/"


class _Counters:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        with self.lock:
            self.requests, self.bytes, self.by_method = 0, 0, {}

    def request(self, method: str) -> None:
        with self.lock:
            self.requests += 1
            self.by_method[method] = self.by_method.get(method, 0) + 1

    def sent(self, body_bytes: int) -> None:
        with self.lock:
            self.bytes += body_bytes

    def snapshot(self) -> dict:
        with self.lock:
            return {"requests": self.requests, "bytes": self.bytes, "by_method": dict(self.by_method)}


class _Counted:
    """A response body, passed through piece by piece, each piece counted before the server sends it (so a
    client that has read a whole response finds all of it in the counters)."""

    def __init__(self, body, counters: _Counters) -> None:
        self.body, self.counters = body, counters

    def __iter__(self):
        for piece in self.body:
            self.counters.sent(len(piece))
            yield piece

    def close(self) -> None:
        if hasattr(self.body, "close"):
            self.body.close()


class Delayed:
    """WSGI middleware: the wrapped application's response, sent ``delay`` seconds after it is ready."""

    def __init__(self, app, delay: float, counters: _Counters) -> None:
        self.app, self.delay, self.counters = app, delay, counters

    def __call__(self, environ, start_response):
        if environ.get("PATH_INFO", "").startswith(CONTROL):
            return self._control(environ, start_response)
        held: dict = {}
        early: list[bytes] = []

        def hold(status, headers, exc_info=None):
            held["response"] = (status, headers, exc_info)
            return early.append  # WSGI's legacy write(): kept and sent first

        self.counters.request(environ["REQUEST_METHOD"])
        body = self.app(environ, hold)
        time.sleep(self.delay)  # the store's time to first byte
        start_response(*held["response"])
        return _Counted([*early, *body] if early else body, self.counters)

    def _control(self, environ, start_response):
        if environ["PATH_INFO"].endswith("reset"):
            self.counters.reset()
        body = json.dumps(self.counters.snapshot()).encode()
        start_response("200 OK", [("Content-Type", "application/json"), ("Content-Length", str(len(body)))])
        return [body]


def _server(port: int, app):
    """A threaded WSGI server on 127.0.0.1 serving at most ``MAX_CONNECTIONS`` connections at once."""
    from moto.server import MotoRequestHandler
    from werkzeug.serving import ThreadedWSGIServer

    class Handler(MotoRequestHandler):
        timeout = SOCKET_TIMEOUT

        def log_request(self, *args) -> None:  # quiet
            pass

    class Bounded(ThreadedWSGIServer):
        daemon_threads = True

        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.slots = threading.BoundedSemaphore(MAX_CONNECTIONS)

        def process_request(self, request, client_address) -> None:
            self.slots.acquire()
            super().process_request(request, client_address)

        def process_request_thread(self, request, client_address) -> None:
            try:
                super().process_request_thread(request, client_address)
            finally:
                self.slots.release()

    return Bounded("127.0.0.1", port, app, handler=Handler)


def serve(direct_port: int, port: int, delay: float) -> None:
    """moto's S3 on ``direct_port`` as it is, and on ``port`` delayed and counted: one store, two doors."""
    from moto.server import create_backend_app

    app = create_backend_app("s3")  # S3 alone: see the module docstring
    servers = [_server(direct_port, app), _server(port, Delayed(app, delay, _Counters()))]
    for server in servers[1:]:
        threading.Thread(target=server.serve_forever, daemon=True).start()
    print(f"ready {servers[0].server_address[1]} {servers[1].server_address[1]}", flush=True)
    servers[0].serve_forever()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(port: int, process: subprocess.Popen, seconds: float = 30) -> None:
    deadline = time.time() + seconds
    while time.time() < deadline and process.poll() is None:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port}")


class LoopbackS3:
    def __init__(self, direct: str, endpoint: str, pid: int) -> None:
        self.direct, self.endpoint, self.pid = direct, endpoint, pid  # pid: the store's process

    def _control(self, what: str, method: str) -> dict:
        request = urllib.request.Request(f"{self.endpoint}{CONTROL}{what}", method=method)
        with urllib.request.urlopen(request, timeout=10) as response:
            return json.loads(response.read())

    def stats(self) -> dict:
        return self._control("stats", "GET")

    def reset(self) -> None:
        self._control("reset", "POST")

    def storage_options(self, direct: bool = False) -> dict:
        return {"endpoint_url": self.direct if direct else self.endpoint, "key": "bench", "secret": "bench"}


@contextmanager
def loopback_s3(delay: float = 0.020):
    """The store (see the module docstring) in its own process; stopped on exit."""
    direct_port, port = free_port(), free_port()
    env = {**os.environ, "AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench"}
    store = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--direct-port", str(direct_port),
                              "--port", str(port), "--delay", str(delay)], env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        _wait_for(direct_port, store)
        _wait_for(port, store)
        yield LoopbackS3(f"http://127.0.0.1:{direct_port}", f"http://127.0.0.1:{port}", store.pid)
    finally:
        store.terminate()
        try:
            store.wait(timeout=10)
        except subprocess.TimeoutExpired:
            store.kill()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--direct-port", type=int, default=0, help="moto without the delay (uploads).")
    parser.add_argument("--port", type=int, default=0, help="moto with the delay, counted.")
    parser.add_argument("--delay", type=float, default=0.020, help="Seconds before each response.")
    args = parser.parse_args()
    serve(args.direct_port, args.port, args.delay)


if __name__ == "__main__":
    main()
