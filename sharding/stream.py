"""Streaming runs into training: exact weighted mixing, a deterministic shard-local order, exact resume, checked
decoding, from a local disk or object storage.

The sample table is the runs' catalogue (`sharding.catalogue`: kept rows only, so keys dropped by a later
``curate filter`` are skipped), each row locating its sample in a shard by byte offset, size and crc32.

**Mixing.** Samples are grouped (by run, source, or focal bin) and each group g gets a target share w_g. The
j-th draw from group g is due at time ``(j + φ_g) / w_g`` (φ_g a seeded phase in [0, 1)); the stream takes draws
in order of due time. Group g's count over the first n positions is then within ``1 + G·w_g`` of ``n·w_g``, so
over any window of n positions realised counts differ from the target by at most ``2 + 2·G·w_g`` (asserted in
tests; ≤ 2 in practice). A group smaller than its share repeats, reshuffled each time it is used up.

**Order: shard-local.** Draw j of group g is sample ``j mod n_g`` of the group's cycle ``j div n_g``. A cycle
takes a seeded permutation of all shards (seeded by (seed, epoch, cycle), so shared by the groups), keeps the
group's shards in that order, cuts them into shuffle blocks of about ``block_bytes`` of shards (a block starts
each time the shards before it reach another multiple of ``block_bytes``; a larger shard is a block alone), and
visits the blocks one after another, the group's samples within a block in a seeded random order (Mosaic's
``py1b``/``py1e`` and LitData's chunk-wise shuffles are the same idea). With natural shares every group moves
through the permuted shard list at the same pace, so the whole stream reads from about one block of shards at a
time: whole-shard fetches, each shard read once per epoch. *Trade-off*: a stretch of the stream mixes the samples
of one block's shards rather than of all of them, so what is correlated within a shard (a scene, a log) stays
correlated within a block; larger blocks mix more but need more cache (this block and the next one, whole) and
more open shards (``max_open``). The default, 4 GiB, is 8 shards of the default 512 MB; a corpus that fits in one
block (any small one) is fully shuffled, and ``block_bytes=0`` is the full shuffle always.
``bench/loader_throughput.py`` measures both (neighbouring samples from one scene, per block size).

**Ranks and workers.** Positions are cut into global batches of ``world × batch_size``; rank r takes its slice of
each, and DataLoader worker k takes batches k, k + K, …, which is the order in which a DataLoader hands them out.
The samples consumed after b batches are therefore always positions [0, b·world·batch) whatever the worker count
(after a resume at batch b, worker k takes b + k, b + k + K, …), and ``state_dict()`` is just (epoch, next
batch): resuming recomputes nothing but a bisection.

**Reading** (`sharding.shard_io`, made in each process after a fork): local shards in place; remote shards whole,
prefetched in the order this worker will need them into a shared, byte-limited cache (``cache_dir``,
``cache_bytes``), through at most ``max_open`` open shards per worker. Memory per worker does not grow with the
corpus beyond the catalogue, which forked workers share. Each node's cache fetches the shards its ranks read; as
every rank reads its slice of every batch, a job on N nodes fetches the epoch's bytes N times in all (a
shard-to-node split, as Mosaic's canonical nodes do, would fetch them once; not done here).

**Checking and decoding.** Each sample's bytes are checked against the manifest's ``crc32`` (runs made before it
existed have none and are read unchecked), then decoded through `sharding.format` only. A damaged sample (flipped
bytes, a truncated or deleted shard, an unknown member) is reported in ``errors`` by key and shard and skipped,
its neighbours unaffected (a shard that cannot be opened at all is not asked for again); ``on_error="raise"``
raises instead. With ``decode=False`` (listing only) a sample is still checked to lie within its shard as stored.
"""

from __future__ import annotations

import copy
import math
import os
import tempfile
import warnings
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields

import numpy as np

from sharding.catalogue import NO_CRC, Catalogue, CatalogueError, load_catalogue
from sharding.format import ShardFormatError, decode_sample, parse_members, sample_crc32, split_member_name
from sharding.shard_io import ShardReader

GROUPINGS = ("run", "source", "focal")
ON_ERROR = ("skip", "raise")
_DRAW_BLOCK = 4096
_LOOKAHEAD_SAMPLES = 16384
_PLAN_SAMPLES = 64  # positions whose rows one planning pass finds (see `_Lookahead`)
__all__ = ["Catalogue", "CatalogueError", "Schedule", "Stream", "StreamError", "StreamOptions", "load_catalogue"]


class StreamError(ValueError):
    pass


@dataclass(frozen=True)
class StreamOptions:
    """How a stream reads: the ``stream.*`` keys. Only ``block_bytes`` changes the order.

    - ``block_bytes``: shard bytes per shuffle block (0 = full shuffle); see the module docstring.
    - ``max_open``: shards open at once per process (held cached copies and fetches in flight included); to
      fetch the next block while reading this one it must hold two blocks' shards.
    - ``prefetch``: concurrent whole-shard downloads per process (object storage only).
    - ``cache_dir``: where remote shards are cached; processes naming one directory share it. Default
      ``$CURATE_STREAM_CACHE``, else ``<tmp>/curate-stream-cache-<uid>``.
    - ``cache_bytes``: the cache's byte limit (complete shards and downloads in flight).
    - ``verify``: check each sample's crc32 before decoding.
    """

    block_bytes: int = 4 << 30
    max_open: int = 32
    prefetch: int = 4
    cache_dir: str = ""
    cache_bytes: int = 16 << 30
    verify: bool = True

    def __post_init__(self) -> None:
        least = {"block_bytes": 0, "max_open": 1, "prefetch": 1, "cache_bytes": 1}
        for name, low in least.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise StreamError(f"stream.{name}={value!r}: an integer ≥ {low}")
        if not isinstance(self.verify, bool):
            raise StreamError(f"stream.verify={self.verify!r}: true or false")
        if not isinstance(self.cache_dir, str):
            raise StreamError(f"stream.cache_dir={self.cache_dir!r}: a directory path")

    def cache_directory(self) -> str:
        return (self.cache_dir or os.environ.get("CURATE_STREAM_CACHE")
                or os.path.join(tempfile.gettempdir(), f"curate-stream-cache-{os.getuid()}"))

    @classmethod
    def from_sets(cls, sets: list[str] | tuple[str, ...]) -> StreamOptions:
        """Options from ``stream.KEY=VALUE`` strings (``--set`` on the command line)."""
        defaults = {f.name: f.default for f in fields(cls)}
        values = {}
        for item in sets:
            key, sep, text = item.partition("=")
            name = key.strip().removeprefix("stream.")
            if not sep or not key.strip().startswith("stream.") or name not in defaults:
                raise StreamError(f"--set {item!r}: allowed keys: {', '.join('stream.' + n for n in defaults)}")
            values[name] = _parse(name, text.strip(), defaults[name])
        return cls(**values)


def _parse(name: str, text: str, default):
    if isinstance(default, bool):
        if text.lower() not in ("true", "false", "1", "0"):
            raise StreamError(f"stream.{name}={text!r}: true or false")
        return text.lower() in ("true", "1")
    if isinstance(default, int):  # 17179869184, or 16e9
        try:
            return int(text)
        except ValueError:
            pass
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not value.is_integer():
            raise StreamError(f"stream.{name}={text!r}: an integer")
        return int(value)
    return text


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


# ---------------------------------------------------------------------------------------------------- order


class _LRU(OrderedDict):
    """A small cache that forgets its least recently used entry beyond ``size`` entries."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.size = size

    def get_or_make(self, key, make: Callable):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = self[key] = make()
        while len(self) > self.size:
            self.popitem(last=False)
        return value


@dataclass
class _Group:
    """A group's samples (catalogue rows, ascending, so grouped by shard) and its runs of rows per shard."""

    members: np.ndarray     # rows (int32 below 2³¹ rows)
    shards: np.ndarray      # the shards holding its samples, ascending
    starts: np.ndarray      # index in ``members`` of each shard's first sample
    counts: np.ndarray      # samples in each shard

    @classmethod
    def of(cls, members: np.ndarray, shard_of_row: np.ndarray) -> _Group:
        shards = shard_of_row[members]  # ascending: the catalogue's rows are grouped by shard
        if not len(members):
            return cls(members, shards, np.zeros(0, np.int64), np.zeros(0, np.int64))
        starts = np.concatenate([[0], np.flatnonzero(np.diff(shards)) + 1]).astype(np.int64)
        counts = np.diff(np.concatenate([starts, [len(members)]])).astype(np.int64)
        return cls(members, shards[starts], starts, counts)


class ShardLocalOrder:
    """Which catalogue row each group's draw j is (see "Order" in the module docstring); memory O(shards) per
    cycle and O(block) per shuffle block, whatever the corpus size (``block_bytes=0``: O(group) per cycle)."""

    def __init__(self, groups: list[_Group], shard_bytes: np.ndarray, block_bytes: int, seed: int,
                 epoch: int) -> None:
        self.groups, self.shard_bytes, self.block_bytes = groups, shard_bytes, block_bytes
        self.seed, self.epoch = seed, epoch
        self._ranks = _LRU(4)
        self._cycles = _LRU(4 * len(groups) + 8)
        self._blocks = _LRU(4 * len(groups) + 8)

    def rows(self, group: int, draws: np.ndarray) -> np.ndarray:
        """Rows of draws (numbers ≥ 0) of one group."""
        n = len(self.groups[group].members)
        cycles, within = np.divmod(draws, n)
        rows = np.empty(len(draws), np.int64)
        for cycle in np.unique(cycles):
            chosen = cycles == cycle
            rows[chosen] = self._rows_in_cycle(group, int(cycle), within[chosen])
        return rows

    def _shard_rank(self, cycle: int) -> np.ndarray:
        def make():
            count = len(self.shard_bytes)
            order = np.random.default_rng([self.seed, self.epoch, cycle, 11]).permutation(count)
            rank = np.empty(count, np.int64)
            rank[order] = np.arange(count)
            return rank

        return self._ranks.get_or_make(cycle, make)

    def _cycle(self, group: int, cycle: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(the group's shard runs in this cycle's order, their cumulative sample counts from 0, the first run of
        each block, then the number of runs)."""
        def make():
            g = self.groups[group]
            order = np.argsort(self._shard_rank(cycle)[g.shards], kind="stable")
            cumulative = np.concatenate([[0], np.cumsum(g.counts[order])])
            if self.block_bytes:
                before = np.concatenate([[0], np.cumsum(self.shard_bytes[g.shards[order]])[:-1]])
                block = before // self.block_bytes
                firsts = np.flatnonzero(np.diff(block, prepend=-1))
            else:
                firsts = np.zeros(min(1, len(order)), np.int64)
            return order, cumulative, np.append(firsts, len(order))

        return self._cycles.get_or_make((group, cycle), make)

    def _rows_in_cycle(self, group: int, cycle: int, within: np.ndarray) -> np.ndarray:
        g = self.groups[group]
        order, cumulative, firsts = self._cycle(group, cycle)
        run = np.searchsorted(cumulative, within, side="right") - 1
        block_of = np.searchsorted(firsts, run, side="right") - 1
        index = np.empty(len(within), np.int64)
        for block in np.unique(block_of):
            chosen = block_of == block
            lo, hi = cumulative[firsts[block]], cumulative[firsts[block + 1]]
            perm = self._blocks.get_or_make((group, cycle, int(block)), lambda b=int(block), n=int(hi - lo):
                                            np.random.default_rng([self.seed, self.epoch, group, cycle, b, 5])
                                            .permutation(n))
            index[chosen] = lo + perm[within[chosen] - lo]
        run = np.searchsorted(cumulative, index, side="right") - 1
        return g.members[g.starts[order[run]] + (index - cumulative[run])]


class _Lookahead:
    """A worker's next batches with their rows, computed far enough ahead to name the next ``window`` shards it
    will read (in order of first use), so they can be fetched before they are needed."""

    def __init__(self, planned: Iterator[tuple[int, np.ndarray]], rows_of: Callable, shard_of_row: np.ndarray,
                 window: int) -> None:
        self.planned, self.rows_of, self.shard_of_row, self.window = planned, rows_of, shard_of_row, window
        self.queue: deque = deque()
        self.live: OrderedDict[int, int] = OrderedDict()  # shard → samples queued, in order of first appearance
        self.queued = 0

    def __iter__(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        while True:
            self._fill()
            if not self.queue:
                return
            yield self.queue[0]
            _, _, rows = self.queue.popleft()
            self.queued -= len(rows)
            for shard in self.shard_of_row[rows].tolist():
                left = self.live[shard] - 1
                if left:
                    self.live[shard] = left
                else:
                    del self.live[shard]

    def upcoming(self) -> list[int]:
        return list(self.live)[: self.window]

    def first_shards(self) -> list[int]:
        """Before any batch is taken: the first ``window`` shards, in order of first use (a planning pass)."""
        self._fill()
        return self.upcoming()

    def _fill(self) -> None:
        while not self.queue or (len(self.live) < self.window and self.queued < _LOOKAHEAD_SAMPLES):
            items = self._next_items()
            if not items:
                return
            rows = self.rows_of(np.concatenate([positions for _, positions in items]))
            start = 0
            for batch, positions in items:
                mine = rows[start:start + len(positions)]
                start += len(positions)
                self.queue.append((batch, positions, mine))
                self.queued += len(mine)
            for shard in self.shard_of_row[rows].tolist():
                self.live[shard] = self.live.get(shard, 0) + 1

    def _next_items(self) -> list[tuple[int, np.ndarray]]:
        """The next planned batches, at least ``_PLAN_SAMPLES`` positions' worth (fewer at the end): the rows of
        many small batches are found in one vectorised pass instead of one pass per batch."""
        items, count = [], 0
        while count < _PLAN_SAMPLES:
            item = next(self.planned, None)
            if item is None:
                break
            items.append(item)
            count += len(item[1])
        return items


# --------------------------------------------------------------------------------------------------- stream


class Stream:
    """Decoded samples of one or several runs for one rank, batch by batch (no torch needed).

    ``block_bytes``, ``max_open``, ``prefetch``, ``cache_dir``, ``cache_bytes`` and ``verify`` are the
    `StreamOptions` (``options=`` takes them whole); ``storage_options`` go to fsspec (e.g. an S3 endpoint)."""

    def __init__(self, runs: list[str], *, by: str = "run", weights: list[float] | dict | None = None,
                 seed: int = 0, batch_size: int = 1, rank: int = 0, world: int = 1, epoch_size: int | None = None,
                 on_error: str = "skip", augment: Callable | None = None, decode: bool = True,
                 options: StreamOptions | None = None, storage_options: dict | None = None, **option_values) -> None:
        if by not in GROUPINGS:
            raise StreamError(f"by={by!r}: choose one of {', '.join(GROUPINGS)}")
        if on_error not in ON_ERROR:
            raise StreamError(f"on_error={on_error!r}: choose one of {', '.join(ON_ERROR)}")
        if not 0 <= rank < world or batch_size < 1:
            raise StreamError(f"need 0 ≤ rank < world and batch_size ≥ 1 (rank {rank}, world {world})")
        known = {f.name for f in fields(StreamOptions)}
        if set(option_values) - known:
            raise StreamError(f"unknown option(s) {sorted(set(option_values) - known)}; allowed: {sorted(known)}")
        base = options or StreamOptions()
        self.options = StreamOptions(**{**{f.name: getattr(base, f.name) for f in fields(base)}, **option_values})
        self.storage_options = storage_options
        self.catalogue = load_catalogue(list(runs), storage_options)
        if not len(self.catalogue):
            raise StreamError(f"no kept samples in {', '.join(runs)}")
        self.by, self.seed, self.batch_size, self.rank, self.world = by, seed, batch_size, rank, world
        self.on_error, self.augment, self.decode = on_error, augment, decode
        self.group_names, self.members, self.shares = self._groups(weights)
        self._group_shards = [_Group.of(m, self.catalogue.shard) for m in self.members]
        self.epoch_size = epoch_size or len(self.catalogue)
        self.epoch, self.next_batch = 0, 0
        self.errors: list[dict] = []
        self._bad_shards: dict[int, Exception] = {}
        self._warned: set[int] = set()
        self._draw_blocks: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._order: ShardLocalOrder | None = None
        self._io: ShardReader | None = None

    def __getstate__(self) -> dict:  # a spawned DataLoader worker makes its own reader
        return {**self.__dict__, "_io": None}

    # ---------------------------------------------------------------------------------------------- groups

    def _groups(self, weights):
        cat = self.catalogue
        if self.by == "run":
            labels, names = cat.run, list(cat.runs)
        elif self.by == "source":
            labels, names = cat.source, list(cat.source_names)
        else:
            present = np.unique(cat.focal_bin)
            lookup = np.zeros(int(present.max()) + 1 if len(present) else 1, np.int16)
            lookup[present] = np.arange(len(present))
            labels, names = lookup[cat.focal_bin], present.tolist()
        index = np.int32 if len(labels) < 2**31 else np.int64
        members = [np.flatnonzero(labels == g).astype(index) for g in range(len(names))]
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
        empty = [str(n) for n, m, w in zip(names, members, shares, strict=True) if w > 0 and not len(m)]
        if empty:
            raise StreamError(f"no kept samples in {self.by} {', '.join(empty)}, which has a positive weight")
        return [str(n) for n in names], members, shares / shares.sum()

    def schedule(self) -> Schedule:
        phases = np.random.default_rng([self.seed, self.epoch, 7]).random(len(self.shares))
        return Schedule(self.shares, phases)

    def order(self) -> ShardLocalOrder:
        if self._order is None or self._order.epoch != self.epoch:
            self._order = ShardLocalOrder(self._group_shards, self._shard_bytes(), self.options.block_bytes,
                                          self.seed, self.epoch)
        return self._order

    def _shard_bytes(self) -> np.ndarray:
        """Each shard's size from the run's index, or the sum of its samples' where the index has none."""
        cat = self.catalogue
        sizes = np.bincount(cat.shard, weights=cat.size, minlength=cat.num_shards).astype(np.int64)
        return np.where(cat.shard_bytes >= 0, cat.shard_bytes, sizes)

    def rows_at(self, positions: np.ndarray, schedule: Schedule | None = None) -> np.ndarray:
        """Catalogue rows at global positions (any, in any order)."""
        groups, numbers = self._draws(np.asarray(positions, np.int64), schedule or self.schedule())
        rows = np.empty(len(groups), np.int64)
        order = self.order()
        for g in np.unique(groups):
            chosen = groups == g
            rows[chosen] = order.rows(int(g), numbers[chosen])
        return rows

    def _draws(self, positions: np.ndarray, schedule: Schedule) -> tuple[np.ndarray, np.ndarray]:
        """(group, draw number) at each position, computed a block of positions at a time."""
        block = _DRAW_BLOCK
        blocks = positions // block
        groups, numbers = np.empty(len(positions), np.int64), np.empty(len(positions), np.int64)
        for b in np.unique(blocks).tolist():
            chosen = blocks == b
            block_groups, block_numbers = self._draw_block(b, schedule)
            groups[chosen] = block_groups[positions[chosen] - b * block]
            numbers[chosen] = block_numbers[positions[chosen] - b * block]
        return groups, numbers

    def _draw_block(self, b: int, schedule: Schedule) -> tuple[np.ndarray, np.ndarray]:
        cached = self._draw_blocks.get((self.epoch, b))
        if cached is None:
            if len(self._draw_blocks) > 8:
                self._draw_blocks.clear()
            cached = self._draw_blocks[(self.epoch, b)] = schedule.draws(b * _DRAW_BLOCK, _DRAW_BLOCK)
        return cached

    # ---------------------------------------------------------------------------------------------- batches

    def __len__(self) -> int:
        """Batches per epoch for this rank (the last incomplete global batch is dropped)."""
        return self.epoch_size // (self.world * self.batch_size)

    def positions(self, batch: int) -> np.ndarray:
        start = batch * self.world * self.batch_size + self.rank * self.batch_size
        return np.arange(start, start + self.batch_size)

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.next_batch = epoch, 0

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "next_batch": self.next_batch, "seed": self.seed, "by": self.by,
                "block_bytes": self.options.block_bytes, "groups": self.group_names,
                "shares": self.shares.tolist()}

    def load_state_dict(self, state: dict) -> None:
        mine = {"seed": self.seed, "by": self.by, "block_bytes": self.options.block_bytes}
        for name, value in mine.items():
            if name in state and state[name] != value:
                raise StreamError(f"state was saved with {name}={state[name]!r}, this stream has {value!r}")
        self.epoch, self.next_batch = state["epoch"], state["next_batch"]

    def batches(self, worker: int = 0, num_workers: int = 1, follow_on: bool = False
                ) -> Iterator[tuple[int, list[dict]]]:
        """(batch index, samples) of this rank from ``next_batch`` on, for one of ``num_workers`` workers.

        ``follow_on``: this process goes on to the next epoch from its start (a persistent DataLoader worker), so
        the prefetch window does not stop at the epoch's end. Once this epoch's shards leave room among the
        ``max_open``, the shards of the next epoch's first block (about ``block_bytes``) are fetched too, and they
        stay held when this epoch ends (released at the next epoch's first batch if it is another one); the
        next epoch then starts without waiting for the store."""
        schedule = self.schedule()
        reader = self._reader()
        prefetch = self.decode and not all(reader.is_local(int(s)) for s in self._first_shard_per_run())
        planned = ((b, self.positions(b)) for b in range(self.next_batch + worker, len(self), num_workers))
        window = self.options.max_open if prefetch else 0
        ahead = _Lookahead(planned, lambda p: self.rows_at(p, schedule), self.catalogue.shard, window)
        following: list[int] | None = None  # the next epoch's first shards, found once room appears
        ended = False
        try:
            for batch, positions, rows in ahead:  # the DataLoader asks worker 0 first
                if prefetch:
                    upcoming = ahead.upcoming()
                    if follow_on and len(upcoming) < window:
                        following = following if following is not None else self._first_shards(
                            self.epoch + 1, worker, num_workers, window)
                        current = set(upcoming)
                        upcoming += [s for s in following if s not in current]
                    reader.want(upcoming)
                samples = [s for s in (self._sample(int(row), int(pos)) for row, pos in zip(rows, positions,
                                                                                           strict=True))
                           if s is not None]
                if num_workers == 1:
                    self.next_batch = batch + 1
                yield batch, samples
            ended = True
        finally:
            if ended and following:
                reader.hold_only(following)
            else:
                reader.release()

    def _first_shards(self, epoch: int, worker: int, num_workers: int, count: int) -> list[int]:
        """The shards, in order of first use, of this worker's batches of ``epoch`` from its start, until they
        make up a shuffle block (``block_bytes``; ``prefetch`` shards for the full shuffle), at most ``count``:
        a planning pass over at most ``_LOOKAHEAD_SAMPLES`` positions, nothing is read."""
        view = copy.copy(self)  # the same stream at another epoch: its own order and draw caches
        view.epoch, view._order, view._draw_blocks = epoch, None, {}
        schedule = view.schedule()
        planned = ((b, view.positions(b)) for b in range(worker, len(view), num_workers))
        ahead = _Lookahead(planned, lambda p: view.rows_at(p, schedule), self.catalogue.shard, count)
        shards = ahead.first_shards()
        if not self.options.block_bytes:
            return shards[: self.options.prefetch]
        reach = np.cumsum(self._shard_bytes()[np.asarray(shards, np.int64)])
        return shards[: int(np.searchsorted(reach, self.options.block_bytes)) + 1]

    def __iter__(self) -> Iterator[dict]:
        for _, samples in self.batches():
            yield from samples

    def _first_shard_per_run(self) -> list[int]:
        runs = self.catalogue.shard_run
        return [int(np.argmax(runs == r)) for r in np.unique(runs)]

    # --------------------------------------------------------------------------------------------- reading

    def read_row(self, row: int) -> dict | None:
        """The decoded (and augmented, if set) sample at one catalogue row, outside the mixing order: for
        evaluation, which visits every sample once. None if it cannot be read (see ``errors``)."""
        return self._sample(row, row)

    def describe(self, row: int, position: int) -> dict:
        cat = self.catalogue
        return {"key": cat.key_of(row), "run": cat.runs[cat.run[row]], "source": cat.source_names[cat.source[row]],
                "focal_bin": int(cat.focal_bin[row]), "position": int(position)}

    def io_stats(self) -> dict:
        """This process's reads: fetches and bytes of whole shards, ranged requests, open shard handles."""
        reader = self._reader()
        return {**reader.stats, "open_handles": reader.open_handles()}

    def _reader(self) -> ShardReader:
        if self._io is None or self._io.pid != os.getpid():  # a forked worker never uses its parent's
            o = self.options
            self._io = ShardReader(self.catalogue, max_open=o.max_open, prefetch=o.prefetch,
                                   cache_dir=o.cache_directory(), cache_bytes=o.cache_bytes,
                                   storage_options=self.storage_options,
                                   checked=o.verify and not (self.catalogue.crc32 == NO_CRC).any())
        return self._io

    def _sample(self, row: int, position: int) -> dict | None:
        """The decoded (and augmented) sample, or None when it cannot be had: any exception of reading, decoding
        or augmenting one sample costs that sample only (reported in ``errors``), unless ``on_error="raise"``."""
        info = self.describe(row, position)
        shard = int(self.catalogue.shard[row])
        try:
            if shard in self._bad_shards:
                raise self._bad_shards[shard]
            if not self.decode:
                self._check_extent(row, shard)
                return info
            sample, meta = self._read(row, shard, info["key"])
            out = {**info, "rgb": sample.rgb, "depth": sample.depth, "intrinsics": sample.intrinsics,
                   "cam_to_world": sample.cam_to_world, "gravity": sample.gravity, "label_type": sample.label_type,
                   "metric": sample.metric, "domain": sample.domain, "meta": meta}
            if self.augment is not None:
                out = self.augment(out, np.random.default_rng([self.seed, self.epoch, position, 1]))
        except Exception as exc:  # noqa: BLE001 - hostile bytes can raise anything (a nested JSON: RecursionError)
            if isinstance(exc, OSError):  # missing or unreadable: its other samples fail without asking again
                self._bad_shards[shard] = exc
            if self.on_error == "raise":
                raise
            self._report(info["key"], shard, exc)
            return None
        return out  # masks are the depth's own codes: valid = finite, sky = +inf (the collate stacks them)

    def _report(self, key: str, shard: int, exc: Exception) -> None:
        url = self.catalogue.shard_url(shard)
        problem = "the shard is missing" if isinstance(exc, FileNotFoundError) else str(exc).removeprefix(f"{url}: ")
        if not isinstance(exc, (ShardFormatError, OSError, ValueError)):  # not a format error: say what it was
            problem = f"{type(exc).__name__}: {problem}"
        self.errors.append({"shard": url, "key": key, "error": problem})
        if shard not in self._warned:
            self._warned.add(shard)
            warnings.warn(f"skipping damaged sample {key} of shard {url}: {problem} (any more in this shard are only "
                          "listed in Stream.errors)", stacklevel=3)

    def _check_extent(self, row: int, shard: int) -> None:
        cat = self.catalogue
        end = int(cat.offset[row] + cat.size[row])
        stored = self._reader().size(shard)
        if stored < end:
            raise ShardFormatError(f"{cat.shard_url(shard)}: truncated: {cat.key_of(row)} needs bytes up to {end}, "
                                   f"the shard has {stored}")

    def _read(self, row: int, shard: int, key: str):
        cat = self.catalogue
        url, size = cat.shard_url(shard), int(cat.size[row])
        data = self._reader().read(shard, int(cat.offset[row]), size)
        if len(data) != size:
            raise ShardFormatError(f"{url}: truncated: {key} needs {size} bytes at {cat.offset[row]}, "
                                   f"got {len(data)}")
        expected = int(cat.crc32[row])
        if self.options.verify and expected != NO_CRC and sample_crc32(data) != expected:
            self._reader().forget(shard)
            raise ShardFormatError(f"{url}: {key}: crc32 mismatch: its bytes changed since the run wrote them")
        members = {}
        for name, payload in parse_members(data, shard=url):
            member_key, ext = split_member_name(name)
            if member_key != key:
                raise ShardFormatError(f"{url}: member {name} at the offset of {key}")
            members[ext] = payload  # a view of ``data``: decode_sample copies only what it must
        return decode_sample(members, shard=os.path.basename(url), key=key)

    def close(self) -> None:
        if self._io is not None and self._io.pid == os.getpid():
            self._io.close()
        self._io = None
