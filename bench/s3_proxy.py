"""A loopback S3 store for benchmarks: a moto server, and in front of it a proxy that waits ``delay`` seconds
before each response (as a cloud store's time to first byte does) and counts requests and body bytes.

Loopback only (both listen on 127.0.0.1 and the proxy forwards only to the moto port it was given) and bounded:
at most ``MAX_CONNECTIONS`` client connections served at once (others wait to be accepted), bodies streamed in
1 MiB pieces, sockets with a timeout. Each runs in its own process, so neither takes the benchmarked process's
GIL. ``GET /__proxy__/stats`` and ``POST /__proxy__/reset`` read and zero the counters (never delayed or counted).

    with loopback_s3(delay=0.020) as store:      # store.direct: moto itself; store.endpoint: through the proxy
        ...; store.reset(); ...; print(store.stats())   # {"requests": …, "bytes": …, "by_method": {…}}

    python bench/s3_proxy.py --upstream-port P [--port Q] [--delay 0.02]   # the proxy alone
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

MAX_CONNECTIONS = 64
CHUNK = 1 << 20
HOP_BY_HOP = {"connection", "keep-alive", "proxy-connection", "transfer-encoding", "upgrade", "te", "trailer"}
CONTROL = "/__proxy__/"


class _Counters:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        with self.lock:
            self.requests, self.bytes, self.by_method = 0, 0, {}

    def add(self, method: str, body_bytes: int) -> None:
        with self.lock:
            self.requests += 1
            self.bytes += body_bytes
            self.by_method[method] = self.by_method.get(method, 0) + 1

    def snapshot(self) -> dict:
        with self.lock:
            return {"requests": self.requests, "bytes": self.bytes, "by_method": dict(self.by_method)}


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    timeout = 60
    upstream_port = 0
    delay = 0.0
    counters = _Counters()

    def log_message(self, *args) -> None:  # quiet
        pass

    def _control(self) -> bool:
        if not self.path.startswith(CONTROL):
            return False
        if self.path.endswith("reset"):
            self.counters.reset()
        body = json.dumps(self.counters.snapshot()).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)
        return True

    def _request_body(self) -> bytes | None:
        if "chunked" in self.headers.get("Transfer-Encoding", "").lower():
            parts = []
            while True:
                size = int(self.rfile.readline().split(b";")[0].strip() or b"0", 16)
                if size == 0:
                    while self.rfile.readline() not in (b"\r\n", b"\n", b""):
                        pass
                    return b"".join(parts)
                parts.append(self.rfile.read(size))
                self.rfile.readline()
        length = int(self.headers.get("Content-Length", 0) or 0)
        return self.rfile.read(length) if length else None

    def _forward(self) -> None:
        if self._control():
            return
        body = self._request_body()
        headers = {k: v for k, v in self.headers.items() if k.lower() not in HOP_BY_HOP}
        if body is not None:
            headers["Content-Length"] = str(len(body))
        upstream = getattr(self, "_upstream", None)
        if upstream is None:
            upstream = self._upstream = http.client.HTTPConnection("127.0.0.1", self.upstream_port, timeout=60)
        upstream.request(self.command, self.path, body=body, headers=headers)
        response = upstream.getresponse()
        time.sleep(self.delay)  # the store's time to first byte
        self.send_response(response.status, response.reason)
        length = response.getheader("Content-Length")
        payload = None
        if length is None and self.command != "HEAD":
            payload = response.read()
            length = str(len(payload))
        for key, value in response.getheaders():
            if key.lower() not in HOP_BY_HOP and key.lower() not in ("content-length", "server", "date"):
                self.send_header(key, value)
        if length is not None:
            self.send_header("Content-Length", length)
        self.end_headers()
        sent = 0
        if self.command != "HEAD":
            if payload is not None:
                self.wfile.write(payload)
                sent = len(payload)
            else:
                while piece := response.read(CHUNK):
                    self.wfile.write(piece)
                    sent += len(piece)
        response.close()
        self.counters.add(self.command, sent)

    do_GET = do_HEAD = do_PUT = do_POST = do_DELETE = _forward


class _BoundedServer(ThreadingHTTPServer):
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


def serve(upstream_port: int, port: int, delay: float) -> None:
    _Handler.upstream_port, _Handler.delay = upstream_port, delay
    server = _BoundedServer(("127.0.0.1", port), _Handler)
    print(f"ready {server.server_address[1]}", flush=True)
    server.serve_forever()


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
    def __init__(self, direct: str, endpoint: str) -> None:
        self.direct, self.endpoint = direct, endpoint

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
    """A moto S3 server and the latency proxy in front of it, each in its own process; stopped on exit."""
    moto_port, proxy_port = free_port(), free_port()
    env = {**os.environ, "AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench"}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    moto = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(moto_port)],
                            env=env, **quiet)
    proxy = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--upstream-port", str(moto_port),
                              "--port", str(proxy_port), "--delay", str(delay)], **quiet)
    try:
        _wait_for(moto_port, moto)
        _wait_for(proxy_port, proxy)
        yield LoopbackS3(f"http://127.0.0.1:{moto_port}", f"http://127.0.0.1:{proxy_port}")
    finally:
        for process in (proxy, moto):
            process.terminate()
        for process in (proxy, moto):
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--upstream-port", type=int, required=True, help="The loopback S3 server's port.")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--delay", type=float, default=0.020, help="Seconds before each response.")
    args = parser.parse_args()
    serve(args.upstream_port, args.port, args.delay)


if __name__ == "__main__":
    main()
