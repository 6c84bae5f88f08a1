"""Shared helpers: small synthetic runs written by the real pipeline into temporary run directories."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest
from hypothesis import settings

from curate.config import resolve
from curate.run import run

# Property tests are judged on their examples, not on wall time: a busy 2-core CI machine must not fail them.
settings.register_profile("curate", deadline=None)
settings.load_profile("curate")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Real sample files from the sources' own repositories (their licences keep them out of this one): see
# `scripts/fetch_fixtures.py` and the fixtures' README. Tests that need them skip when they are absent.
FIXTURES = os.environ.get("CURATE_FIXTURES") or os.path.join(REPO, "..", "shared", "fixtures")


def fixture_path(*parts: str) -> str:
    """The path of a shared fixture file or folder; the calling test is skipped, naming it, when it is absent."""
    path = os.path.join(FIXTURES, *parts)
    if not os.path.exists(path):
        pytest.skip(f"fixture {'/'.join(parts)} not found under {FIXTURES} (set CURATE_FIXTURES, or fetch the "
                    "files from their public origins: python scripts/fetch_fixtures.py)")
    return path
SMALL = ("synthetic.resolutions=96x72,64x48,72x96", "synthetic.scenes=6", "synthetic.frames_per_scene=3",
         "run.units_per_task=2")


def small_run(out, *sets: str, limit: int | None = None, workers: int = 1, source: str = "synthetic",
              force: bool = False) -> dict:
    """Run the real pipeline on a small synthetic corpus; returns the stats."""
    cfg = resolve(source, str(out), limit=limit, workers=workers, sets=[*SMALL, *sets])
    return run(cfg, force=force)


def run_cli(*args: str, env_extra: dict | None = None, cwd: str | None = None) -> subprocess.CompletedProcess:
    """Run the `curate` command line in a subprocess (real exit codes and output)."""
    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "curate.cli", *args], capture_output=True, text=True,
                          env=env, cwd=cwd or REPO, timeout=600)


@pytest.fixture(scope="session")
def half_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("half") / "RUN"
    small_run(out)
    return out


@pytest.fixture(scope="session")
def float_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("float") / "RUN"
    small_run(out, "shard.depth_precision=float32", "shard.rgb_format=png")
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def s3(tmp_path):
    """A real S3-compatible server (moto) on loopback, with one bucket; yields (env for clients, s3fs)."""
    pytest.importorskip("s3fs")
    pytest.importorskip("moto")
    port = _free_port()
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    env = {"FSSPEC_S3_ENDPOINT_URL": endpoint, "AWS_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": "test",
           "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}
    deadline = time.time() + 30
    while time.time() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            time.sleep(0.2)
    import s3fs

    fs = s3fs.S3FileSystem(endpoint_url=endpoint, key="test", secret="test")
    fs.mkdir("curate-test")
    yield env, fs
    server.terminate()
    server.wait(timeout=10)


def huge_png_header(width: int, height: int) -> bytes:
    """A PNG (per the PNG specification: signature, IHDR, IDAT, IEND, each chunk with its CRC) whose header claims
    width × height pixels of 8-bit RGB but whose data holds almost nothing."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 10))
            + chunk(b"IEND", b""))
