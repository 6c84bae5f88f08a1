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


def filesystem(url: str, storage_options: dict | None = None, private: bool = False):
    """(fsspec filesystem, path on it) of a URL: call it in the process that will use the filesystem.
    ``private``: a new instance, not fsspec's shared one, so it is closed when dropped."""
    import fsspec

    options = {**(storage_options or {}), **({"skip_instance_cache": True} if private else {})}
    fs, path = fsspec.core.url_to_fs(url, **options)
    return fs, path.rstrip("/")


# ------------------------------------------------------------------------------------------------- writing


def write_catalogue(run_dir: str, markers: list[dict]) -> str:
    """Write ``RUN/catalogue.parquet`` from the manifests and shards that the run's ``_done`` markers list."""
    fs, root = filesystem(run_dir)
    names = sorted(m["manifest"] for m in markers)
    shards = sorted((s for m in markers for s in m["shards"]), key=lambda s: s["name"])
    table = _kept_rows(fs, root, names)
    table = table.take(pa.array(_canonical_order(table["shard"], table["offset"])))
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


def _kept_rows(fs, root: str, manifests: list[str]) -> pa.Table:
    """The kept, stored rows of the listed manifests, with the catalogue's columns (crc32 null if absent)."""
    parts = []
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
        table = table.filter(pc.fill_null(keep, False))
        parts.append(_conform(table))
    if not parts:
        return _conform(pa.table({c: pa.array([], pa.string()) for c in ("key", "shard")}))
    return pa.concat_tables(parts)


def _conform(table: pa.Table) -> pa.Table:
    n = table.num_rows
    types = {"key": pa.string(), "source": pa.string(), "shard": pa.string(), "offset": pa.int64(),
             "size": pa.int64(), "crc32": pa.int64(), "fx_norm": pa.float64()}
    columns = {}
    for name, kind in types.items():
        column = table[name] if name in table.column_names else pa.nulls(n, kind)
        columns[name] = column.cast(kind) if column.type != kind else column
    return pa.table(columns)


def _canonical_order(shard: pa.ChunkedArray | pa.Array, offset) -> np.ndarray:
    """Row order by (shard name, offset): stable, vectorised (the names are ranked once, not per row)."""
    codes, names = _codes(shard)
    rank = np.argsort(np.argsort(np.array(names, dtype=object), kind="stable"), kind="stable")
    offsets = np.asarray(offset.to_numpy(zero_copy_only=False) if hasattr(offset, "to_numpy") else offset)
    return np.lexsort((offsets, rank[codes] if len(codes) else codes))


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

    The filesystems it opens are its own and closed before it returns, so a DataLoader that forks afterwards
    hands its workers no open connection (s3fs would close it again from every worker at exit)."""
    import gc

    if not runs:
        raise CatalogueError("no runs given")
    parts, requests, fallbacks = [], 0, []
    for run in runs:
        table, shard_table, reads, from_manifests = _read_run(run_root(run), storage_options)
        requests += reads
        if from_manifests:
            fallbacks.append(run)
        parts.append((table, shard_table))
    catalogue = _assemble(list(runs), parts, requests, fallbacks, storage_options)
    gc.collect()  # the private filesystems' finalizers close their connections here, in this process
    return catalogue


def _read_run(root: str, storage_options: dict | None) -> tuple[pa.Table, list[dict], int, bool]:
    """(kept rows, the shard table, files read, whether it was read from the manifests)."""
    fs, path = filesystem(root, storage_options, private=True)
    try:
        table = _read_parquet(fs, f"{path}/{CATALOGUE}")
    except FileNotFoundError:
        table = None
    if table is not None:
        meta = json.loads((table.schema.metadata or {}).get(b"curate", b"{}"))
        if meta.get("format") != FORMAT or meta.get("rows") != table.num_rows:
            raise CatalogueError(f"{root}/{CATALOGUE}: not a complete {FORMAT} file (rewrite it: curate filter RUN)")
        return _conform(table), meta["shards"], 1, False
    index = _read_json(fs, f"{path}/index.json", root)
    manifests, reads = index.get("manifests"), 2
    if manifests is None:
        manifests, marker_reads = _marker_manifests(fs, path)
        reads += marker_reads
    rows = _kept_rows(fs, path, sorted(manifests))
    shards = index.get("shards")
    if not isinstance(shards, list):
        raise CatalogueError(f"{root}/index.json: no shard list")
    return rows, _shard_table_from_index(shards, root), reads + len(manifests), True


def _shard_table_from_index(shards: list, root: str) -> list[dict]:
    try:
        return [{"name": s["name"], "bytes": int(s["bytes"]), "sha256": s.get("sha256", "")} for s in shards]
    except (KeyError, TypeError, ValueError) as exc:
        raise CatalogueError(f"{root}/index.json: a shard entry without name or bytes ({exc})") from None


def _read_parquet(fs, path: str) -> pa.Table:
    if _is_local(fs):
        source = pa.memory_map(path)  # FileNotFoundError passes through
    else:
        source = pa.BufferReader(fs.cat_file(path))
    try:
        return pq.read_table(source)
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


def _assemble(runs, parts, requests, fallbacks, storage_options) -> Catalogue:
    shard_names, shard_run, shard_bytes, shard_sha = [], [], [], []
    columns = {name: [] for name in ("shard", "offset", "size", "crc32", "run", "fx_norm")}
    keys, sources = [], []
    for run_index, (table, shards) in enumerate(parts):
        codes, names = _codes(table["shard"])
        known = {s["name"]: s for s in shards or []}
        order = np.argsort(np.array(names, dtype=object), kind="stable") if names else np.zeros(0, np.int64)
        rank = np.empty(len(names), np.int64)
        rank[order] = np.arange(len(names))
        first = len(shard_names)
        for i in order:
            record = known.get(names[i], {})
            shard_names.append(names[i])
            shard_run.append(run_index)
            shard_bytes.append(int(record.get("bytes", -1)))
            shard_sha.append(str(record.get("sha256", "")))
        ids = first + rank[codes] if len(codes) else codes
        offsets = table["offset"].to_numpy(zero_copy_only=False).astype(np.int64)
        if not _sorted(ids, offsets):  # a catalogue file is stored sorted: nothing to do
            order_rows = np.lexsort((offsets, ids))
            table, ids, offsets = table.take(pa.array(order_rows)), ids[order_rows], offsets[order_rows]
        columns["shard"].append(ids.astype(np.int32))
        columns["offset"].append(offsets)
        columns["size"].append(table["size"].to_numpy(zero_copy_only=False).astype(np.int64))
        columns["crc32"].append(pc.fill_null(table["crc32"], NO_CRC).to_numpy(zero_copy_only=False).astype(np.int64))
        columns["run"].append(np.full(table.num_rows, run_index, np.int16))
        columns["fx_norm"].append(pc.fill_null(table["fx_norm"], np.nan).to_numpy(zero_copy_only=False))
        keys.append(table["key"])
        sources.append(table["source"])
        weights = _weights(runs[run_index], table["key"], storage_options)
        requests += weights is not None
        columns.setdefault("weight", []).append(np.ones(table.num_rows) if weights is None else weights)
    merged = {k: np.concatenate(v) for k, v in columns.items()}
    key = pa.concat_arrays([c for chunked in keys for c in chunked.chunks]) if any(
        chunked.num_chunks for chunked in keys) else pa.array([], pa.string())
    source_codes, source_names = _codes(pa.chunked_array([c for s in sources for c in s.chunks], pa.string()))
    order = np.argsort(np.array(source_names, dtype=object), kind="stable") if source_names else np.zeros(0, int)
    rank = np.empty(len(source_names), np.int64)
    rank[order] = np.arange(len(source_names))
    shard_rows = np.searchsorted(merged["shard"], np.arange(len(shard_names) + 1)).astype(np.int64)
    return Catalogue(
        runs=runs, run_roots=[run_root(r) for r in runs], shard_names=shard_names,
        shard_run=np.array(shard_run, np.int16), shard_bytes=np.array(shard_bytes, np.int64), shard_sha256=shard_sha,
        shard_rows=shard_rows, shard=merged["shard"], offset=merged["offset"], size=merged["size"],
        crc32=merged["crc32"], key=key, run=merged["run"],
        source=(rank[source_codes] if len(source_codes) else source_codes).astype(np.int16),
        source_names=[source_names[i] for i in order], focal_bin=focal_bin_index(merged["fx_norm"]).astype(np.int16),
        weight=merged["weight"], requests=requests, fallbacks=fallbacks)


def _sorted(ids: np.ndarray, offsets: np.ndarray) -> bool:
    step, advance = np.diff(ids), np.diff(offsets)
    return bool(np.all((step > 0) | ((step == 0) & (advance > 0))))


def _weights(run: str, keys: pa.ChunkedArray, storage_options: dict | None) -> np.ndarray | None:
    """Per-row sampling weights from ``RUN/weights.parquet`` (written by ``curate focal``), 0 for keys it lacks."""
    fs, path = filesystem(run_root(run), storage_options, private=True)
    try:
        table = _read_parquet(fs, f"{path}/weights.parquet")
    except FileNotFoundError:
        return None
    index = pc.index_in(keys, value_set=table["key"].combine_chunks())
    found = pc.take(table["weight"], pc.fill_null(index, 0)).to_numpy(zero_copy_only=False).astype(np.float64)
    return np.where(pc.is_valid(index).to_numpy(zero_copy_only=False), found, 0.0)
