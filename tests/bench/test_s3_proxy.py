"""The benchmarks' loopback store (`bench/s3_proxy.py`): moto's S3 served directly and, on a second port, each
response held back by the delay and counted; the counters' own requests neither delayed nor counted."""

from __future__ import annotations

import time
import urllib.request

import pytest

from bench.s3_proxy import loopback_s3

DELAY = 0.15


@pytest.fixture(scope="module")
def store():
    pytest.importorskip("moto")
    pytest.importorskip("s3fs")
    with loopback_s3(delay=DELAY) as store:
        yield store


def _filesystem(store, direct: bool):
    import fsspec

    return fsspec.filesystem("s3", skip_instance_cache=True, **store.storage_options(direct=direct))


def test_objects_written_on_the_direct_port_are_served_delayed_and_counted(store):
    body = bytes(range(256)) * 1000
    direct = _filesystem(store, direct=True)
    direct.mkdir("proxy-test")
    direct.pipe_file("proxy-test/a/object.bin", body)
    url = _filesystem(store, direct=False).url("proxy-test/a/object.bin", expires=600)  # a presigned GET
    store.reset()
    started = time.perf_counter()
    with urllib.request.urlopen(url, timeout=30) as response:
        got = response.read()
    elapsed = time.perf_counter() - started
    assert got == body
    assert elapsed >= DELAY
    assert store.stats() == {"requests": 1, "bytes": len(body), "by_method": {"GET": 1}}


def test_the_direct_port_is_neither_delayed_nor_counted(store):
    direct = _filesystem(store, direct=True)
    direct.mkdir("proxy-direct")
    store.reset()
    direct.pipe_file("proxy-direct/x", b"x")
    assert direct.cat_file("proxy-direct/x") == b"x"
    assert store.stats()["requests"] == 0


def test_ranged_reads_and_listings_go_through_s3_semantics(store):
    direct = _filesystem(store, direct=True)
    direct.mkdir("proxy-range")
    direct.pipe_file("proxy-range/k/v.bin", b"0123456789")
    delayed = _filesystem(store, direct=False)
    store.reset()
    assert delayed.cat_file("proxy-range/k/v.bin", start=2, end=5) == b"234"
    assert delayed.ls("proxy-range/k", detail=False) == ["proxy-range/k/v.bin"]
    stats = store.stats()
    assert stats["by_method"]["GET"] == stats["requests"] >= 2
    assert stats["bytes"] >= 3


def test_both_ports_listen_on_loopback_only(store):
    for endpoint in (store.direct, store.endpoint):
        assert endpoint.startswith("http://127.0.0.1:")
