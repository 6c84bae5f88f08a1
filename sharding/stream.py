"""Streaming runs into training: exact weighted mixing, a deterministic order, exact resume, safe decoding.

The sample table comes from the runs' manifests (kept rows only, so keys dropped by a later ``curate filter``
are skipped), each row locating its sample in a shard by byte offset: any sample can be read alone, so every
rank and DataLoader worker reads only its own samples.

**Mixing.** Samples are grouped (by run, source, or focal bin) and each group g gets a target share w_g. The
j-th draw from group g is due at time ``(j + φ_g) / w_g`` (φ_g a seeded phase in [0, 1)); the stream takes draws
in order of due time. Group g's count over the first n positions is then within ``1 + G·w_g`` of ``n·w_g``, so
over any window of n positions realised counts differ from the target by at most ``2 + 2·G·w_g`` (asserted in
tests; ≤ 2 in practice). A group smaller than its share repeats, reshuffled each time it is used up.

**Order.** Draw j of group g is sample ``perm[j mod n_g]`` of a permutation seeded by (seed, epoch, g, j div
n_g). Positions are cut into global batches of ``world × batch_size``; rank r takes its slice of each, and
DataLoader worker k takes batches k, k + K, …, which is the order in which a DataLoader hands them out. The
samples consumed after b batches are therefore always positions [0, b·world·batch) whatever the worker count
(after a resume at batch b, worker k takes b + k, b + k + K, …),
and ``state_dict()`` is just (epoch, next batch): resuming recomputes nothing but a bisection.

**Decoding** goes through `sharding.format` only; a sample that cannot be read (truncated or corrupt shard,
unknown member) is reported in ``errors`` and skipped, and the rest of its shard is skipped without reading;
``on_error="raise"`` raises instead.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from curate.geometry import focal_bin_index
from sharding.format import ShardFormatError, decode_sample, parse_members, split_member_name

GROUPINGS = ("run", "source", "focal")
_DRAW_BLOCK = 4096
ON_ERROR = ("skip", "raise")


class StreamError(ValueError):
    pass


# ------------------------------------------------------------------------------------------------ catalogue


def _filesystem(url: str):
    import fsspec

    return fsspec.core.url_to_fs(url)


@dataclass
class Catalogue:
    runs: list[str]
    shard_paths: list[str]
    shard: np.ndarray
    offset: np.ndarray
    size: np.ndarray
    key: np.ndarray
    run: np.ndarray
    source: np.ndarray
    focal_bin: np.ndarray
    weight: np.ndarray
    filesystems: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.key)


def _run_root(run: str) -> str:
    return run[: -len("/index.json")] if run.endswith("index.json") else run.rstrip("/")


def _read_run(run: str):
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    fs, root = _filesystem(_run_root(run))
    paths = sorted(fs.glob(f"{root}/manifests/*.parquet"))
    if not paths:
        raise StreamError(f"{run}: no manifests (is it a curate run directory?)")
    columns = ["key", "source", "status", "shard", "offset", "size", "fx_norm"]
    table = pa.concat_tables([pq.read_table(p, columns=columns, filesystem=fs) for p in paths])
    keep = pc.and_(pc.equal(table["status"], "kept"), pc.is_valid(table["offset"]))
    table = table.filter(keep).sort_by("key")
    weights = None
    if fs.exists(f"{root}/weights.parquet"):
        w = pq.read_table(f"{root}/weights.parquet", filesystem=fs)
        lookup = dict(zip(w["key"].to_pylist(), w["weight"].to_pylist(), strict=True))
        weights = np.array([lookup.get(k, 0.0) for k in table["key"].to_pylist()], np.float64)
    return fs, root, table, weights


def load_catalogue(runs: list[str]) -> Catalogue:
    """The kept samples of the runs (local paths or fsspec URLs of run directories or their index.json)."""
    parts, shard_paths, shard_ids, shard_fs = [], [], {}, []
    for run_index, run in enumerate(runs):
        fs, root, table, weights = _read_run(run)
        names = table["shard"].to_pylist()
        ids = np.empty(len(names), np.int32)
        for i, name in enumerate(names):
            path = f"{root}/shards/{name}"
            if path not in shard_ids:
                shard_ids[path] = len(shard_paths)
                shard_paths.append(path)
                shard_fs.append(fs)
            ids[i] = shard_ids[path]
        fx_norm = table["fx_norm"].to_numpy(zero_copy_only=False).astype(np.float64)
        parts.append(dict(
            shard=ids, offset=table["offset"].to_numpy().astype(np.int64),
            size=table["size"].to_numpy().astype(np.int64),
            key=np.array(table["key"].to_pylist(), object), run=np.full(len(ids), run_index, np.int16),
            source=np.array(table["source"].to_pylist(), object), focal_bin=focal_bin_index(fx_norm).astype(np.int16),
            weight=weights if weights is not None else np.ones(len(ids))))
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return Catalogue(list(runs), shard_paths, filesystems=shard_fs, **merged)


# ------------------------------------------------------------------------------------------------- schedule


class Schedule:
    """Low-discrepancy interleaving of groups with target shares (see the module docstring)."""

    def __init__(self, shares: np.ndarray, phases: np.ndarray) -> None:
        self.w = np.asarray(shares, np.float64) / np.sum(shares)
        self.phi = np.asarray(phases, np.float64)
        self.active = self.w > 0

    def count_before(self, t: float) -> int:
        """How many draws are due strictly before time t."""
        w, phi = self.w[self.active], self.phi[self.active]
        return int(np.maximum(0, np.ceil(t * w - phi)).sum())

    def draws(self, start: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Groups and per-group draw numbers of positions [start, start + n)."""
        lo, hi = 0.0, float(start + len(self.w) + 2)
        for _ in range(80):  # largest t with count_before(t) <= start
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.count_before(mid) <= start else (lo, mid)
        skip = start - self.count_before(lo)
        groups, numbers, times = [], [], []
        for g in np.nonzero(self.active)[0]:
            first = max(0, math.ceil(lo * self.w[g] - self.phi[g]))
            j = first + np.arange(math.ceil((n + skip + len(self.w)) * self.w[g]) + 2)
            groups.append(np.full(len(j), g))
            numbers.append(j)
            times.append((j + self.phi[g]) / self.w[g])
        groups, numbers, times = np.concatenate(groups), np.concatenate(numbers), np.concatenate(times)
        order = np.lexsort((groups, times))[skip: skip + n]
        return groups[order], numbers[order]


# --------------------------------------------------------------------------------------------------- stream


class Stream:
    """Decoded samples of one or several runs for one rank, batch by batch (no torch needed)."""

    def __init__(self, runs: list[str], *, by: str = "run", weights: list[float] | dict | None = None,
                 seed: int = 0, batch_size: int = 1, rank: int = 0, world: int = 1, epoch_size: int | None = None,
                 on_error: str = "skip", augment: Callable | None = None, decode: bool = True) -> None:
        if by not in GROUPINGS:
            raise StreamError(f"by={by!r}: choose one of {', '.join(GROUPINGS)}")
        if on_error not in ON_ERROR:
            raise StreamError(f"on_error={on_error!r}: choose one of {', '.join(ON_ERROR)}")
        if not 0 <= rank < world or batch_size < 1:
            raise StreamError(f"need 0 ≤ rank < world and batch_size ≥ 1 (rank {rank}, world {world})")
        self.catalogue = load_catalogue(runs)
        if not len(self.catalogue):
            raise StreamError(f"no kept samples in {', '.join(runs)}")
        self.by, self.seed, self.batch_size, self.rank, self.world = by, seed, batch_size, rank, world
        self.on_error, self.augment, self.decode = on_error, augment, decode
        self.group_names, self.members, self.shares = self._groups(weights)
        self.epoch_size = epoch_size or len(self.catalogue)
        self.epoch, self.next_batch = 0, 0
        self.errors: list[dict] = []
        self._bad_shards: set[int] = set()
        self._files: dict[int, object] = {}
        self._perms: dict[tuple[int, int], np.ndarray] = {}
        self._draw_blocks: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    # ---------------------------------------------------------------------------------------------- groups

    def _groups(self, weights):
        cat = self.catalogue
        if self.by == "run":
            labels, names = cat.run.astype(np.int64), list(cat.runs)
        elif self.by == "source":
            names = sorted(set(cat.source.tolist()))
            labels = np.searchsorted(np.array(names, object), cat.source)
        else:
            names = sorted(set(cat.focal_bin.tolist()))
            labels = np.searchsorted(np.array(names), cat.focal_bin)
        members = [np.nonzero(labels == g)[0] for g in range(len(names))]
        if weights is None:  # natural shares; per-sample weights (weights.parquet) when grouping by focal bin
            shares = np.array([cat.weight[m].sum() if self.by == "focal" else len(m) for m in members], np.float64)
        elif isinstance(weights, dict):
            unknown = sorted(set(weights) - {str(n) for n in names})
            if unknown:
                raise StreamError(f"weights for unknown {self.by} {unknown}; known: {[str(n) for n in names]}")
            shares = np.array([float(weights.get(str(n), 0.0)) for n in names])
        else:
            if len(weights) != len(names):
                raise StreamError(f"{len(weights)} weights for {len(names)} groups by {self.by}: {names}")
            shares = np.asarray(weights, np.float64)
        if (shares < 0).any() or shares.sum() <= 0:
            raise StreamError("weights must be ≥ 0 with a positive sum")
        return [str(n) for n in names], members, shares / shares.sum()

    def schedule(self) -> Schedule:
        phases = np.random.default_rng([self.seed, self.epoch, 7]).random(len(self.shares))
        return Schedule(self.shares, phases)

    def rows_at(self, positions: np.ndarray, schedule: Schedule | None = None) -> np.ndarray:
        """Catalogue rows at consecutive global positions."""
        groups, numbers = self._draws(int(positions[0]), len(positions), schedule or self.schedule())
        rows = np.empty(len(groups), np.int64)
        for i, (g, j) in enumerate(zip(groups, numbers, strict=True)):
            n = len(self.members[g])
            rows[i] = self.members[g][self._perm(int(g), int(j // n))[j % n]]
        return rows

    def _draws(self, start: int, n: int, schedule: Schedule) -> tuple[np.ndarray, np.ndarray]:
        """Draws of [start, start + n), computed a block of positions at a time."""
        block = _DRAW_BLOCK
        first, last = start // block, (start + n - 1) // block
        parts = []
        for b in range(first, last + 1):
            cached = self._draw_blocks.get((self.epoch, b))
            if cached is None:
                if len(self._draw_blocks) > 8:
                    self._draw_blocks.clear()
                cached = self._draw_blocks[(self.epoch, b)] = schedule.draws(b * block, block)
            parts.append(cached)
        groups = np.concatenate([p[0] for p in parts])
        numbers = np.concatenate([p[1] for p in parts])
        offset = start - first * block
        return groups[offset:offset + n], numbers[offset:offset + n]

    def _perm(self, group: int, cycle: int) -> np.ndarray:
        key = (group, cycle)
        if key not in self._perms:
            if len(self._perms) > 64:
                self._perms.clear()
            rng = np.random.default_rng([self.seed, self.epoch, group, cycle])
            self._perms[key] = rng.permutation(len(self.members[group]))
        return self._perms[key]

    # ---------------------------------------------------------------------------------------------- batches

    def __len__(self) -> int:
        """Batches per epoch for this rank (the last incomplete global batch is dropped)."""
        return self.epoch_size // (self.world * self.batch_size)

    def positions(self, batch: int) -> np.ndarray:
        start = batch * self.world * self.batch_size + self.rank * self.batch_size
        return np.arange(start, start + self.batch_size)

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.next_batch = epoch, 0
        self._perms.clear()

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "next_batch": self.next_batch, "seed": self.seed, "by": self.by,
                "groups": self.group_names, "shares": self.shares.tolist()}

    def load_state_dict(self, state: dict) -> None:
        for name in ("seed", "by"):
            if state[name] != getattr(self, name):
                raise StreamError(f"state was saved with {name}={state[name]!r}, "
                                  f"this stream has {getattr(self, name)!r}")
        self.epoch, self.next_batch = state["epoch"], state["next_batch"]
        self._perms.clear()

    def batches(self, worker: int = 0, num_workers: int = 1) -> Iterator[tuple[int, list[dict]]]:
        """(batch index, samples) of this rank from ``next_batch`` on, for one of ``num_workers`` workers."""
        schedule = self.schedule()
        first = self.next_batch
        for batch in range(first + worker, len(self), num_workers):  # the DataLoader asks worker 0 first
            rows = self.rows_at(self.positions(batch), schedule)
            samples = [s for s in (self._sample(row, pos) for row, pos in zip(rows, self.positions(batch),
                                                                              strict=True)) if s is not None]
            if num_workers == 1:
                self.next_batch = batch + 1
            yield batch, samples

    def __iter__(self) -> Iterator[dict]:
        for _, samples in self.batches():
            yield from samples

    # --------------------------------------------------------------------------------------------- reading

    def read_row(self, row: int) -> dict | None:
        """The decoded (and augmented, if set) sample at one catalogue row, outside the mixing order: for
        evaluation, which visits every sample once. None if its shard cannot be read (see ``errors``)."""
        return self._sample(row, row)

    def describe(self, row: int, position: int) -> dict:
        cat = self.catalogue
        return {"key": cat.key[row], "run": cat.runs[cat.run[row]], "source": cat.source[row],
                "focal_bin": int(cat.focal_bin[row]), "position": int(position)}

    def _sample(self, row: int, position: int) -> dict | None:
        info = self.describe(row, position)
        if not self.decode:
            return info
        shard = int(self.catalogue.shard[row])
        if shard in self._bad_shards:
            return None
        try:
            sample, meta = self._read(row, shard)
        except (ShardFormatError, OSError, ValueError) as exc:
            if self.on_error == "raise":
                raise
            self._bad_shards.add(shard)
            report = {"shard": self.catalogue.shard_paths[shard], "key": info["key"], "error": str(exc)}
            self.errors.append(report)
            warnings.warn(f"skipping shard {report['shard']} from key {report['key']}: {exc}", stacklevel=2)
            return None
        out = {**info, "rgb": sample.rgb, "depth": sample.depth, "intrinsics": sample.intrinsics,
               "cam_to_world": sample.cam_to_world, "gravity": sample.gravity, "label_type": sample.label_type,
               "metric": sample.metric, "domain": sample.domain, "meta": meta}
        if self.augment is not None:
            out = self.augment(out, np.random.default_rng([self.seed, self.epoch, position, 1]))
        return out  # masks are the depth's own codes: valid = finite, sky = +inf (the collate stacks them)

    def _read(self, row: int, shard: int):
        cat = self.catalogue
        handle = self._files.get(shard)
        if handle is None:
            from fsspec.implementations.local import LocalFileSystem

            opener = open if isinstance(cat.filesystems[shard], LocalFileSystem) else cat.filesystems[shard].open
            handle = self._files[shard] = opener(cat.shard_paths[shard], "rb")
        handle.seek(int(cat.offset[row]))
        data = handle.read(int(cat.size[row]))
        if len(data) != cat.size[row]:
            raise ShardFormatError(f"{cat.shard_paths[shard]}: truncated: {cat.key[row]} needs {cat.size[row]} "
                                   f"bytes at {cat.offset[row]}, got {len(data)}")
        members = {}
        for name, payload in parse_members(data, shard=cat.shard_paths[shard]):
            key, ext = split_member_name(name)
            if key != cat.key[row]:
                raise ShardFormatError(f"{cat.shard_paths[shard]}: member {name} at the offset of {cat.key[row]}")
            members[ext] = bytes(payload)
        return decode_sample(members, shard=os.path.basename(cat.shard_paths[shard]), key=cat.key[row])

    def close(self) -> None:
        for handle in self._files.values():
            handle.close()
        self._files.clear()
