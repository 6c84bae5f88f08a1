"""File access for adapters on any fsspec filesystem: ROOT may be a local path or a URL (s3://, gs://, file://).
Paths handed around are relative to ROOT, with '/' separators."""

from __future__ import annotations

from functools import lru_cache


@lru_cache(maxsize=16)
def filesystem(root: str):
    """(filesystem, ROOT's path on it)."""
    import fsspec

    fs, base = fsspec.core.url_to_fs(root)
    return fs, base.rstrip("/")


def full(root: str, rel: str) -> str:
    return f"{filesystem(root)[1]}/{rel}"


def glob(root: str, pattern: str) -> list[str]:
    """Paths relative to ROOT matching a glob pattern, sorted."""
    fs, base = filesystem(root)
    return sorted(p[len(base) + 1:] for p in fs.glob(f"{base}/{pattern}"))


def exists(root: str, rel: str) -> bool:
    fs, _ = filesystem(root)
    return fs.exists(full(root, rel))


def read_bytes(root: str, rel: str) -> bytes:
    fs, _ = filesystem(root)
    return fs.cat_file(full(root, rel))


def open_file(root: str, rel: str, mode: str = "rb"):
    fs, _ = filesystem(root)
    return fs.open(full(root, rel), mode)
