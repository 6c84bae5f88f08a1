"""The stream's catalogue: where every kept sample of one or several runs lies (shard, byte offset, size, crc32).

**One file per run.** At finalize (and so after every ``curate filter``, which ends in finalize) a run writes
``RUN/catalogue.parquet``: the kept rows of exactly the manifests that its ``_done`` markers list, sorted by
(shard, offset), with the run's shard table (name, bytes, sha256) and the manifests it came from in its
metadata. Loading a run is then one read of one file: a constant number of requests on object storage whatever
the number of tasks. A run without one (made before it existed) is read from the manifests that ``index.json``
lists (``"manifests"``, else each ``_done`` marker's ``manifest``); ``manifests/`` is never globbed, so a stray
parquet there is never adopted.

**Rows** are in the canonical order (run, shard name, offset) whichever way they were read, so the stream's order
depends only on the runs' contents. A shard's rows are contiguous: ``shard_rows[s] : shard_rows[s + 1]``.

**Memory**: numeric columns are numpy arrays and the keys one Arrow string array: no Python object per row, so
forked DataLoader workers share the catalogue copy-on-write (a per-row object's reference count would copy its
page into every worker). 10 M rows take about 1 GB.

``crc32`` is the manifest's (``zlib.crc32`` of the sample's bytes ``[offset, offset + size)``), -1 where the run
predates the column.
"""

from __future__ import annotations

import json
import os
import posixpath
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from curate.geometry import focal_bin_index

CATALOGUE = "catalogue.parquet"
FORMAT = "curate-catalogue/1"
COLUMNS = ("key", "source", "shard", "offset", "size", "crc32", "fx_norm")
NO_CRC = -1


class CatalogueError(ValueError):
    """A run that cannot be streamed (missing, unfinished, or a broken catalogue, index or manifest)."""


@dataclass
class Catalogue:
    """Kept samples of ``runs``; per row: shard id, offset, size, crc32, key, run, source code, focal bin, weight."""

    runs: list[str]
    run_roots: list[str]            # each run directory as given (a local path or an fsspec URL), without index.json
    shard_names: list[str]
    shard_run: np.ndarray           # int16 per shard
    shard_bytes: np.ndarray         # int64 per shard, -1 unknown
    shard_sha256: list[str]
    shard_rows: np.ndarray          # int64, len = shards + 1: the rows of shard s are shard_rows[s]:shard_rows[s+1]
    shard: np.ndarray               # int32 per row
    offset: np.ndarray              # int64
    size: np.ndarray                # int64
    crc32: np.ndarray               # int64, NO_CRC when unknown
    key: pa.Array                   # string
    run: np.ndarray                 # int16
    source: np.ndarray              # int16 code into source_names
    source_names: list[str]
    focal_bin: np.ndarray           # int16
    weight: np.ndarray              # float64 (weights.parquet, else 1)
    requests: int = 0               # files read to build it (each one or two requests on object storage)
    fallbacks: list[str] = field(default_factory=list)  # runs read from their manifests (no catalogue.parquet)

    def __len__(self) -> int:
        return len(self.shard)

    @property
    def num_shards(self) -> int:
        return len(self.shard_names)

    def shard_url(self, shard: int) -> str:
        return f"{self.run_roots[self.shard_run[shard]]}/shards/{self.shard_names[shard]}"

    def key_of(self, row: int) -> str:
        return self.key[int(row)].as_py()


def run_root(run: str) -> str:
    """A run directory as given (path or URL), without a trailing ``/index.json`` or slash."""
    run = run.rstrip("/")
    return run[: -len("/index.json")] if run.endswith("/index.json") or run == "index.json" else run


def is_s3(url: str) -> bool:
    """Whether a URL names S3 (s3fs serves ``s3://`` and ``s3a://``)."""
    return url.startswith(("s3://", "s3a://"))


def filesystem(url: str, storage_options: dict | None = None, private: bool = False):
    """(fsspec filesystem, path on it) of a URL: call it in the process that will use the filesystem.
    ``private``: a new instance, not fsspec's shared one, so it is closed when dropped. On ``s3://`` the
    filesystem gets this process's `s3_session` unless the options name a session or a profile."""
    import fsspec

    options = {**(storage_options or {}), **({"skip_instance_cache": True} if private else {})}
    if is_s3(url) and not {"session", "profile"} & options.keys():
        session = s3_session()
        if session is not None:
            options["session"] = session
    fs, path = fsspec.core.url_to_fs(url, **options)
    return fs, path.rstrip("/")


_s3_session: tuple[int, object] | None = None  # (process id, its aiobotocore session)
_s3_models = None  # botocore's data loader, holding the service models it has parsed


def s3_session():
    """This process's aiobotocore session for s3fs, whose botocore data loader is shared with the process it was
    forked from.

    A new S3 client parses botocore's JSON service models (S3's API, endpoint rules, partitions) unless its
    session's loader has them already, and s3fs makes a new session in every process. A DataLoader worker is
    forked anew each epoch and makes its own filesystem, so each worker parsed them again: its filesystem and
    first request took 0.21–0.29 s of CPU, 0.11 s with the parent's models (a 2-core VM). The loader here is made
    once, filled by the first client (in the parent, by the catalogue's load), and every session made later, in
    this process or a forked one, is given it; only the parsed models are shared. Each process still makes its
    own session and client, and its own connections and event loop (s3fs refuses an inherited instance). The
    loader's caches are plain dictionaries that botocore only adds to. None without s3fs's aiobotocore (fsspec
    then says what to install)."""
    try:
        from aiobotocore.session import AioSession
    except ImportError:
        return None

    global _s3_session, _s3_models
    if _s3_session is None or _s3_session[0] != os.getpid():  # a forked process makes its own
        session = AioSession()
        if _s3_models is None:
            _s3_models = session.get_component("data_loader")
        else:
            session.register_component("data_loader", _s3_models)
        _s3_session = (os.getpid(), session)
    return _s3_session[1]


# ------------------------------------------------------------------------------------------------- writing


def write_catalogue(run_dir: str, markers: list[dict]) -> str:
    """Write ``RUN/catalogue.parquet`` from the manifests and shards that the run's ``_done`` markers list."""
    fs, root = filesystem(run_dir)
    names = sorted(m["manifest"] for m in markers)
    shards = sorted((s for m in markers for s in m["shards"]), key=lambda s: s["name"])
    table = pa.concat_tables([_conform(pa.table({c: pa.array([], pa.string()) for c in ("key", "shard")})),
                              *_kept_rows(fs, root, names)], promote_options="permissive")
    codes, _ = _sorted_codes(table["shard"])
    table = table.take(pa.array(np.lexsort((table["offset"].to_numpy(zero_copy_only=False), codes))))
    meta = {"format": FORMAT, "manifests": names, "rows": table.num_rows,
            "shards": [{"name": s["name"], "bytes": s["bytes"], "sha256": s.get("sha256", "")} for s in shards]}
    table = table.replace_schema_metadata({"curate": json.dumps(meta)})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd", row_group_size=1 << 20)
    path = f"{root}/{CATALOGUE}"
    data = sink.getvalue().to_pybytes()
    if _is_local(fs):
        with open(path + ".tmp", "wb") as f:
            f.write(data)
        os.replace(path + ".tmp", path)
    else:
        fs.pipe_file(path, data)
    return path


def _kept_rows(fs, root: str, manifests: list[str]) -> Iterator[pa.Table]:
    """The kept, stored rows of each listed manifest in turn, with the catalogue's columns (crc32 null if absent)."""
    for name in manifests:
        path = f"{root}/manifests/{name}"
        try:
            with fs.open(path, "rb") as f:
                parquet = pq.ParquetFile(f)
                present = [c for c in (*COLUMNS, "status") if c in parquet.schema_arrow.names]
                table = parquet.read(columns=present)
        except FileNotFoundError:
            raise CatalogueError(f"{path}: listed by the run but missing") from None
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise CatalogueError(f"{path}: unreadable manifest: {exc}") from None
        missing = [c for c in ("key", "status", "shard", "offset", "size") if c not in table.column_names]
        if missing:
            raise CatalogueError(f"{path}: not a curate manifest (no column {', '.join(missing)})")
        keep = pc.and_(pc.equal(table["status"], "kept"), pc.is_valid(table["offset"]))
        yield _conform(table.filter(pc.fill_null(keep, False)))


DICTIONARY = pa.dictionary(pa.int32(), pa.string())


def _conform(table: pa.Table) -> pa.Table:
    """The catalogue's columns and types (shard and source dictionary-encoded: a code per row, not a string)."""
    n = table.num_rows
    types = {"key": pa.string(), "source": DICTIONARY, "shard": DICTIONARY, "offset": pa.int64(),
             "size": pa.int64(), "crc32": pa.int64(), "fx_norm": pa.float64()}
    columns = {}
    for name, kind in types.items():
        column = table[name] if name in table.column_names else pa.chunked_array([pa.nulls(n, pa.string())
                                                                                  if kind == DICTIONARY else
                                                                                  pa.nulls(n, kind)])
        if kind == DICTIONARY and not pa.types.is_dictionary(column.type):
            column = pc.dictionary_encode(column.cast(pa.string()))
        elif kind != DICTIONARY and column.type != kind:
            column = column.cast(kind)
        columns[name] = column
    return pa.table(columns)


def _codes(column) -> tuple[np.ndarray, list[str]]:
    """Dictionary codes (int64 per row) and the dictionary of a string column."""
    encoded = pc.dictionary_encode(column)
    if isinstance(encoded, pa.ChunkedArray):
        encoded = encoded.unify_dictionaries().combine_chunks() if encoded.num_chunks else pa.array(
            [], pa.dictionary(pa.int32(), pa.string()))
    codes = encoded.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    return codes, encoded.dictionary.to_pylist()


def _is_local(fs) -> bool:
    from fsspec.implementations.local import LocalFileSystem

    return isinstance(fs, LocalFileSystem)


# ------------------------------------------------------------------------------------------------- reading


def load_catalogue(runs: list[str], storage_options: dict | None = None) -> Catalogue:
    """The kept samples of the runs (local paths or fsspec URLs of run directories or their index.json).

    Read a piece at a time (a row group of the catalogue file, or one manifest), each turned into compact columns
    at once, so memory peaks near the result's size. The filesystems it opens are its own and closed before it
    returns, so a DataLoader that forks afterwards hands its workers no open connection (s3fs would close it
    again from every worker at exit)."""
    import gc

    if not runs:
        raise CatalogueError("no runs given")
    shards: list[tuple[str, int, int, str]] = []  # name, run, bytes, sha256
    columns: dict[str, list] = {}
    keys, sources, requests, fallbacks = [], [], 0, []
    for run_index, run in enumerate(runs):
        fs, path = filesystem(run_root(run), storage_options, private=True)
        pieces, table, reads, from_manifests = _run_pieces(fs, path, run_root(run))
        requests += reads
        if from_manifests:
            fallbacks.append(run)
        part, run_keys, run_sources = _run_columns(pieces, table, len(shards))
        weights = _weights(fs, path, run_keys)
        requests += weights is not None
        part.update(run=np.full(len(part["shard"]), run_index, np.int16), weight=weights)
        shards += [(name, run_index, size, sha) for name, size, sha in table]
        for name, array in part.items():
            columns.setdefault(name, []).append(array)
        keys += run_keys.chunks
        sources += run_sources.chunks
        del fs
    catalogue = _assemble(list(runs), shards, columns, keys, sources, requests, fallbacks)
    gc.collect()  # the private filesystems' finalizers close their connections here, in this process
    return catalogue


def _run_pieces(fs, path: str, root: str):
    """(an iterator of the run's tables of kept rows, its shard table [(name, bytes, sha256)], files read,
    whether they are its manifests rather than its catalogue file)."""
    try:
        parquet = _open_parquet(fs, f"{path}/{CATALOGUE}")
    except FileNotFoundError:
        parquet = None
    if parquet is not None:
        meta = json.loads((parquet.schema_arrow.metadata or {}).get(b"curate", b"{}"))
        if meta.get("format") != FORMAT or meta.get("rows") != parquet.metadata.num_rows:
            raise CatalogueError(f"{root}/{CATALOGUE}: not a complete {FORMAT} file (rewrite it: curate filter RUN)")
        pieces = (_conform(_row_group(parquet, i, root)) for i in range(parquet.num_row_groups))
        return pieces, _shard_table(meta.get("shards"), f"{root}/{CATALOGUE}"), 1, False
    index = _read_json(fs, f"{path}/index.json", root)
    if not isinstance(index, dict):
        raise CatalogueError(f"{root}/index.json: not an object")
    manifests, reads = index.get("manifests"), 2
    if manifests is None:
        manifests, marker_reads = _marker_manifests(fs, path)
        reads += marker_reads
    return (_kept_rows(fs, path, sorted(manifests)), _shard_table(index.get("shards"), f"{root}/index.json"),
            reads + len(manifests), True)


def _row_group(parquet: pq.ParquetFile, i: int, root: str) -> pa.Table:
    try:
        return parquet.read_row_group(i)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise CatalogueError(f"{root}/{CATALOGUE}: unreadable: {exc}") from None


def _shard_table(shards, where: str) -> list[tuple[str, int, str]]:
    if not isinstance(shards, list):
        raise CatalogueError(f"{where}: no shard list")
    try:
        table = sorted((str(s["name"]), int(s["bytes"]), str(s.get("sha256", ""))) for s in shards)
    except (KeyError, TypeError, ValueError) as exc:
        raise CatalogueError(f"{where}: a shard entry without name or bytes ({exc})") from None
    for name, _, _ in table:
        _check_shard_name(name, where)
    return table


def _check_shard_name(name: str, where: str) -> None:
    """A shard is a file directly in the run's ``shards/`` folder: a name that is a path (``/``, ``\\``, ``..``,
    a NUL) would make a reader open something outside the run."""
    if not name or name in (".", "..") or any(c in name for c in "/\\\0"):
        raise CatalogueError(f"{where}: shard name {name!r} is not a file name in the run's shards/ folder")


def _open_parquet(fs, path: str) -> pq.ParquetFile:
    if _is_local(fs):
        source = pa.memory_map(path)  # FileNotFoundError passes through
    else:
        source = pa.BufferReader(fs.cat_file(path))
    try:
        return pq.ParquetFile(source)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise CatalogueError(f"{path}: unreadable: {exc}") from None


def _read_json(fs, path: str, root: str):
    try:
        return json.loads(fs.cat_file(path))
    except FileNotFoundError:
        raise CatalogueError(f"{root}: no {posixpath.basename(path)} and no {CATALOGUE}: not a finished curate run "
                             "(finish it with `curate run`, or check the path)") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise CatalogueError(f"{path}: broken JSON: {exc}") from None


def _marker_manifests(fs, path: str) -> tuple[list[str], int]:
    """The manifests that the ``_done`` markers name (runs finalized before index.json listed them)."""
    try:
        names = sorted(p for p in fs.ls(f"{path}/_done", detail=False) if p.endswith(".json"))
    except FileNotFoundError:
        names = []
    manifests = []
    for name in names:
        marker = _read_json(fs, name, path)
        if not isinstance(marker, dict) or not isinstance(marker.get("manifest"), str):
            raise CatalogueError(f"{name}: a _done marker without its manifest name")
        manifests.append(marker["manifest"])
    return manifests, len(names) + 1


def _run_columns(pieces, table: list[tuple[str, int, str]], first: int):
    """A run's rows as compact numpy columns in canonical order, with its keys and sources (Arrow). Shard ids
    count from ``first`` in name order; a shard that the rows name but the shard table lacks is added."""
    ids_of = {name: first + i for i, (name, _, _) in enumerate(table)}
    parts: dict[str, list] = {}
    keys, sources = [], []
    for piece in pieces:
        codes, names = _codes(piece["shard"])
        for name in names:
            if name not in ids_of:
                _check_shard_name(name, "a manifest row")
                ids_of[name] = first + len(table)
                table.append((name, -1, ""))
        lookup = np.array([ids_of[name] for name in names], np.int32)
        parts.setdefault("shard", []).append(lookup[codes] if len(codes) else codes.astype(np.int32))
        parts.setdefault("offset", []).append(np.asarray(piece["offset"].to_numpy(zero_copy_only=False), np.int64))
        parts.setdefault("size", []).append(np.asarray(piece["size"].to_numpy(zero_copy_only=False), np.int32))
        parts.setdefault("crc32", []).append(
            np.asarray(pc.fill_null(piece["crc32"], NO_CRC).to_numpy(zero_copy_only=False), np.int64))
        parts.setdefault("focal_bin", []).append(
            focal_bin_index(pc.fill_null(piece["fx_norm"], np.nan).to_numpy(zero_copy_only=False)).astype(np.int16))
        keys += piece["key"].chunks
        sources += piece["source"].chunks
    names = {"shard": np.int32, "offset": np.int64, "size": np.int32, "crc32": np.int64, "focal_bin": np.int16}
    part = {name: _concatenate(parts.get(name, []), dtype) for name, dtype in names.items()}
    keys = pa.chunked_array(keys, pa.string())
    sources = pa.chunked_array(sources, DICTIONARY)
    if sorted(table) != table:  # shards the table lacked: back into name order
        order = sorted(range(len(table)), key=lambda i: table[i][0])
        remap = np.empty(len(table), np.int32)
        remap[order] = first + np.arange(len(table), dtype=np.int32)
        part["shard"] = remap[part["shard"] - first]
        table[:] = [table[i] for i in order]
    if not _sorted(part["shard"], part["offset"]):  # a catalogue file is stored sorted: nothing to do
        order = np.lexsort((part["offset"], part["shard"]))
        part = {name: array[order] for name, array in part.items()}
        rows = pa.array(order)
        keys, sources = keys.take(rows), sources.take(rows)
    return part, keys, sources


def _assemble(runs, shards, columns, keys, sources, requests, fallbacks) -> Catalogue:
    merged = {name: _concatenate(arrays, arrays[0].dtype) for name, arrays in columns.items() if name != "weight"}
    n = len(merged["shard"])
    if all(w is None for w in columns["weight"]):
        weight = np.broadcast_to(np.float32(1), (n,))  # no weights.parquet: 1 each, no memory
    else:
        weight = _concatenate([np.ones(len(r), np.float32) if w is None else w
                               for w, r in zip(columns["weight"], columns["run"], strict=True)], np.float32)
    source_codes, source_names = _sorted_codes(pa.chunked_array(sources, DICTIONARY))
    shard_rows = np.searchsorted(merged["shard"], np.arange(len(shards) + 1)).astype(np.int64)
    return Catalogue(
        runs=runs, run_roots=[run_root(r) for r in runs], shard_names=[s[0] for s in shards],
        shard_run=np.array([s[1] for s in shards], np.int16), shard_bytes=np.array([s[2] for s in shards], np.int64),
        shard_sha256=[s[3] for s in shards], shard_rows=shard_rows, shard=merged["shard"], offset=merged["offset"],
        size=merged["size"], crc32=merged["crc32"], key=pa.chunked_array(keys, pa.string()), run=merged["run"],
        source=source_codes.astype(np.int16), source_names=source_names, focal_bin=merged["focal_bin"],
        weight=weight, requests=requests, fallbacks=fallbacks)


def _sorted_codes(column) -> tuple[np.ndarray, list[str]]:
    """Codes (int64 per row) of a string or dictionary column into its distinct values, sorted."""
    codes, values = _codes(column)
    order = np.argsort(np.array(values, dtype=object), kind="stable") if values else np.zeros(0, np.int64)
    rank = np.empty(len(values), np.int64)
    rank[order] = np.arange(len(values))
    return (rank[codes] if len(codes) else codes), [values[i] for i in order]


def _concatenate(arrays: list[np.ndarray], dtype) -> np.ndarray:
    if not arrays:
        return np.zeros(0, dtype)
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)


def _sorted(ids: np.ndarray, offsets: np.ndarray) -> bool:
    step, advance = np.diff(ids), np.diff(offsets)
    return bool(np.all((step > 0) | ((step == 0) & (advance > 0))))


def _weights(fs, path: str, keys: pa.ChunkedArray) -> np.ndarray | None:
    """Per-row sampling weights from ``RUN/weights.parquet`` (written by ``curate focal``), 0 for keys it lacks."""
    try:
        table = _open_parquet(fs, f"{path}/weights.parquet").read()
    except FileNotFoundError:
        return None
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise CatalogueError(f"{path}/weights.parquet: unreadable: {exc}") from None
    index = pc.index_in(keys, value_set=table["key"].combine_chunks())
    found = pc.take(table["weight"], pc.fill_null(index, 0)).to_numpy(zero_copy_only=False).astype(np.float32)
    return np.where(pc.is_valid(index).to_numpy(zero_copy_only=False), found, np.float32(0))
