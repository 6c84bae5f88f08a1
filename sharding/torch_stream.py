"""A thin PyTorch wrapper over `sharding.stream.Stream` (torch is imported here only, when this module is).

`TorchStream` is an ``IterableDataset`` that yields whole collated batches. Use it with
``ds.loader(num_workers=K)``, a `StreamLoader`: ``DataLoader(ds, batch_size=None, num_workers=K,
persistent_workers=True)`` that hands each epoch's start to the workers. Worker k yields batches k, k + K, …,
which is the order in which the DataLoader hands them out, so after b batches exactly the first b batches of the
rank were consumed, whatever K is. Record ``batch["batch_index"]`` of the last batch trained on and resume with
``ds.load_state_dict(ds.state_after(batch_index))``. Samples must share one size (augment to a fixed output
size): the collate stacks, it never pads.

Each worker makes its own filesystems, prefetch threads and file handles (`sharding.shard_io`) after the
DataLoader forks it, so ``s3://`` and ``gs://`` runs work with any number of workers.

**Persistent workers** keep those from one epoch to the next: an S3 client costs a worker 0.1 s of CPU to make,
and its first shards arrive only after a request. A worker's copy of the stream takes its epoch and next batch,
each time an epoch starts, from a small shared-memory tensor that the main process writes
(`TorchStream.set_epoch`, `load_state_dict`, and `StreamLoader` before every epoch). So an epoch changed in the
main process reaches workers forked before it. A `StreamLoader`'s workers also prefetch across the epoch's end:
the next epoch's first shards are in flight while this epoch's last batches decode (`Stream.batches`,
``follow_on``), so an epoch does not start with a wait for the store.

In a worker the collate writes the whole batch straight into one block of shared memory (torch's own
``default_collate`` makes one per tensor), so handing it to the main process passes one segment and copies
nothing more.

**A `StreamLoader`'s persistent workers reuse those blocks** (``reuse_memory=True``, the default). A fresh
block costs the kernel a page fault, a zeroed page and its release for every 4 KiB: 9–10 ms of system time for a
batch of 8 × 512×384 (11 MB) on a 2-core VM, a fifth of a worker's CPU time, against 0.8 ms to write the same
bytes into a block used before. A block goes back to its worker only once the main process holds nothing of the
batch it carried: no tensor, view or array of it is left (a weak reference to the storage, not to the batch
dict, says so), or the DataLoader dropped the batch unread when an epoch was left early. Per worker at most
``prefetch_factor + 3`` blocks are kept; when all are in use a batch gets a fresh block, as without reuse. A
batch sent on to a third process (a logging queue, say) must be copied first (``.clone()``): the main process
cannot see that process's hold. ``reuse_memory=False``, or workers that are not persistent, give each batch a
fresh block.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.multiprocessing.reductions import StorageWeakRef
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from sharding.stream import Stream


def _layout(specs: dict[str, tuple[tuple[int, ...], torch.dtype]]) -> tuple[dict, int]:
    """Where each tensor of these shapes and dtypes lies in one block (every one 64-byte aligned), and the
    block's size in bytes."""
    layout, total = {}, 0
    for name, (shape, dtype) in specs.items():
        size = torch.empty(0, dtype=dtype).element_size()
        total = -(-total // 64) * 64
        layout[name] = (shape, dtype, total // size)
        total += int(np.prod(shape)) * size
    return layout, max(total, 1)


def _allocate(specs: dict[str, tuple[tuple[int, ...], torch.dtype]], storage=None) -> dict[str, torch.Tensor]:
    """Uninitialised tensors of these shapes and dtypes, all views of one block of memory: ``storage(nbytes)``
    if given (a `_WorkerBlocks`' block), else shared memory in a DataLoader worker (as ``default_collate``
    allocates it), so that handing the batch to the main process passes one segment and copies nothing."""
    layout, total = _layout(specs)
    if storage is not None:
        block = storage(total)
    elif get_worker_info() is not None:
        block = torch.UntypedStorage._new_shared(total)
    else:
        block = torch.UntypedStorage(total)
    out = {}
    for name, (shape, dtype, offset) in layout.items():
        strides = tuple(int(np.prod(shape[i + 1:])) for i in range(len(shape)))
        out[name] = torch.empty(0, dtype=dtype).set_(block, offset, shape, strides)
    return out


def collate(samples: list[dict], batch_index: int, storage=None) -> dict:
    """Stack a batch: rgb uint8 B×3×H×W, depth float32 B×H×W (NaN unknown, +inf sky: the masks are the depth's
    own codes, ``isfinite`` and ``isposinf``), K float64 B×3×3 in pixels, metric, position, and the keys.

    ``rgb`` is in ``torch.channels_last`` memory format (a B×3×H×W view of the images' own B×H×W×3 bytes: no
    transpose on the CPU; convolutions take it as it is, ``.contiguous()`` gives NCHW strides if needed). Every
    tensor of the batch is a view of one block of memory (see `_allocate`; ``storage`` as there)."""
    shapes = {s["depth"].shape for s in samples}
    if len(shapes) > 1:
        raise ValueError(f"samples of different sizes {sorted(shapes)} in one batch: augment to a fixed size")
    n, (h, w) = len(samples), samples[0]["depth"].shape
    t = _allocate({"rgb": ((n, h, w, 3), torch.uint8), "depth": ((n, h, w), torch.float32),
                   "intrinsics": ((n, 3, 3), torch.float64), "metric": ((n,), torch.bool),
                   "position": ((n,), torch.int64)}, storage)
    arrays = {name: tensor.numpy() for name, tensor in t.items()}
    for i, s in enumerate(samples):
        arrays["rgb"][i], arrays["depth"][i], arrays["intrinsics"][i] = s["rgb"], s["depth"], s["intrinsics"]
        arrays["metric"][i], arrays["position"][i] = bool(s["metric"]), s["position"]
    return {**t, "rgb": t["rgb"].permute(0, 3, 1, 2), "label_type": [s["label_type"] for s in samples],
            "key": [s["key"] for s in samples], "source": [s["source"] for s in samples], "batch_index": batch_index}


class _WorkerBlocks:
    """(A DataLoader worker of a `StreamLoader`.) The shared-memory blocks this worker reuses for its batches,
    with row ``worker`` of its loader's ``busy`` table: 0 where a block is free, else the publication number of
    the iteration whose batch took it. Set here before the batch leaves; cleared by the main process's
    `_Releases` once nothing there holds the batch."""

    def __init__(self, busy: torch.Tensor, worker: int) -> None:
        self.row = busy[worker]
        self.blocks: list[torch.UntypedStorage] = []
        self.taken = -1  # the block the last batch got (-1: a fresh one, not kept)

    def storage(self, tag: int):
        """A ``storage`` for `collate`: a free kept block of at least the size asked for (a new or bigger one
        while fewer than the row's length are kept), else a fresh block."""

        def take(nbytes: int) -> torch.UntypedStorage:
            self.taken = self._take(nbytes, tag)
            return self.blocks[self.taken] if self.taken >= 0 else torch.UntypedStorage._new_shared(nbytes)

        return take

    def _take(self, nbytes: int, tag: int) -> int:
        busy = self.row.tolist()
        free = [j for j in range(len(self.blocks)) if not busy[j]]
        fitting = [j for j in free if self.blocks[j].nbytes() >= nbytes]
        if fitting:
            j = fitting[0]
        elif len(self.blocks) < len(busy) or free:  # a new block, or a free one too small for this batch
            j = len(self.blocks) if len(self.blocks) < len(busy) else free[0]
            block = torch.UntypedStorage._new_shared(nbytes)
            self.blocks[j:j + 1] = [block]
        else:
            return -1
        self.row[j] = tag
        return j


class _Releases:
    """(The main process of a `StreamLoader`.) The ``busy`` table its workers' `_WorkerBlocks` share, and the
    handed-out batches whose blocks are not free yet: a block is freed when every storage of its batch in this
    process is gone (a weak reference to each, which tensors, views and arrays of it all keep alive)."""

    def __init__(self, workers: int, per_worker: int) -> None:
        self.busy = torch.zeros((workers, per_worker), dtype=torch.int64).share_memory_()
        self.out: list[tuple[list[StorageWeakRef], int, int]] = []

    def handed(self, batch: dict) -> None:
        """A batch the loader is about to hand out (its ``_block`` entry, which says where it lies, removed)."""
        where = batch.pop("_block", None)
        self.sweep()
        if where is not None:
            storages = [t.untyped_storage() for t in batch.values() if isinstance(t, torch.Tensor)]
            distinct = {s.data_ptr(): s for s in storages}.values()  # a batch's tensors share one block
            self.out.append(([StorageWeakRef(s) for s in distinct], *where))

    def sweep(self) -> None:
        kept = []
        for refs, worker, block in self.out:
            if all(ref.expired() for ref in refs):
                self.busy[worker, block] = 0
            else:
                kept.append((refs, worker, block))
        self.out = kept

    def restart(self, number: int) -> None:
        """An iteration numbered ``number`` starts, and the DataLoader has drained the last one: a block taken
        by an earlier iteration's batch that was never handed out (the epoch was left early) is free."""
        self.sweep()
        held = {(worker, block) for _, worker, block in self.out}
        for worker, block in ((self.busy > 0) & (self.busy < number)).nonzero().tolist():
            if (worker, block) not in held:
                self.busy[worker, block] = 0


class TorchStream(IterableDataset):
    def __init__(self, stream: Stream) -> None:
        self.stream = stream
        self.follow_on = False  # iterated epoch after epoch (a StreamLoader sets it; see `Stream.batches`)
        # (epoch, next batch, publication number) for the workers, written by the main process
        self._start = torch.zeros(3, dtype=torch.int64).share_memory_()
        self._busy: torch.Tensor | None = None  # a StreamLoader's table of reused blocks (see `_WorkerBlocks`)
        self._blocks: _WorkerBlocks | None = None  # made in a worker
        self._publish()

    def __len__(self) -> int:
        return len(self.stream)

    def __iter__(self):
        info = get_worker_info()
        epoch, next_batch, number = self._start.tolist()
        if info is not None and number != self._seen:
            # a worker forked before the main process last said where an epoch starts (a persistent one): go
            # there. A worker forked since keeps its copy, which holds that and any later direct change.
            self.stream.epoch, self.stream.next_batch, self._seen = epoch, next_batch, number
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        if info is not None and self._busy is not None and self._blocks is None:
            self._blocks = _WorkerBlocks(self._busy, worker)
        blocks = self._blocks if info is not None else None
        reported = len(self.stream.errors)
        for index, samples in self.stream.batches(worker, workers, follow_on=self.follow_on):
            if samples:
                batch = collate(samples, index, blocks.storage(number) if blocks is not None else None)
                if blocks is not None and blocks.taken >= 0:
                    batch["_block"] = (worker, blocks.taken)  # where it lies, for the loader (which removes it)
                batch["errors"] = self.stream.errors[reported:]  # damaged samples skipped since the last batch
                reported = len(self.stream.errors)
                yield batch

    def _publish(self) -> None:
        self._seen = int(self._start[2]) + 1
        self._start.copy_(torch.tensor([self.stream.epoch, self.stream.next_batch, self._seen]))

    def set_epoch(self, epoch: int) -> None:
        """Start the next iteration at the first batch of ``epoch``, in this process and in every worker."""
        self.stream.set_epoch(epoch)
        self._publish()

    def state_after(self, batch_index: int) -> dict:
        """The state that resumes right after the batch with this index."""
        return {**self.stream.state_dict(), "next_batch": batch_index + 1}

    def state_dict(self) -> dict:
        return self.stream.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.stream.load_state_dict(state)
        self._publish()

    def loader(self, num_workers: int, pin_memory: bool = False, prefetch_factor: int = 4,
               reuse_memory: bool = True) -> StreamLoader:
        """A `StreamLoader` over this stream with persistent workers (none: batches made in this process);
        ``reuse_memory``: see the module docstring."""
        return StreamLoader(self, reuse_memory=reuse_memory, batch_size=None, num_workers=num_workers,
                            pin_memory=pin_memory, prefetch_factor=prefetch_factor if num_workers else None,
                            persistent_workers=num_workers > 0)


class StreamLoader(DataLoader):
    """A ``DataLoader`` of a `TorchStream`, iterated once per epoch: it hands the stream's epoch and next batch
    to its workers each time an epoch starts (so a change made through ``dataset.stream`` directly reaches
    persistent workers too), its workers fetch the next epoch's first shards while this one ends, and (with
    ``reuse_memory``) they reuse the shared memory of batches this process no longer holds (see the module
    docstring)."""

    def __init__(self, dataset: TorchStream, reuse_memory: bool = True, **kwargs) -> None:
        super().__init__(dataset, **kwargs)
        dataset.follow_on = True
        # workers forked again each epoch (not persistent) would start new blocks under the old ones' entries
        self._releases = _Releases(self.num_workers, self.prefetch_factor + 3) if (
            reuse_memory and self.num_workers and self.persistent_workers) else None

    def __iter__(self):
        self.dataset._publish()
        if self._releases is None:
            return super().__iter__()
        self.dataset._busy = self._releases.busy  # for the workers this iteration forks, if it is the first
        batches = super().__iter__()  # persistent workers: returns once the last iteration's batches are drained
        self._releases.restart(int(self.dataset._start[2]))
        return self._handing_out(batches)

    def _handing_out(self, batches):
        for batch in batches:
            self._releases.handed(batch)
            yield batch
