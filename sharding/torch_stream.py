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
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from sharding.stream import Stream


def _allocate(specs: dict[str, tuple[tuple[int, ...], torch.dtype]]) -> dict[str, torch.Tensor]:
    """Uninitialised tensors of these shapes and dtypes, all views of one block of memory — shared memory in a
    DataLoader worker (as ``default_collate`` allocates it), so that handing the batch to the main process passes
    one segment and copies nothing."""
    layout, total = {}, 0
    for name, (shape, dtype) in specs.items():
        size = torch.empty(0, dtype=dtype).element_size()
        total = -(-total // 64) * 64  # every tensor 64-byte aligned
        layout[name] = (shape, dtype, total // size)
        total += int(np.prod(shape)) * size
    in_worker = get_worker_info() is not None
    storage = torch.UntypedStorage._new_shared(max(total, 1)) if in_worker else torch.UntypedStorage(max(total, 1))
    out = {}
    for name, (shape, dtype, offset) in layout.items():
        strides = tuple(int(np.prod(shape[i + 1:])) for i in range(len(shape)))
        out[name] = torch.empty(0, dtype=dtype).set_(storage, offset, shape, strides)
    return out


def collate(samples: list[dict], batch_index: int) -> dict:
    """Stack a batch: rgb uint8 B×3×H×W, depth float32 B×H×W (NaN unknown, +inf sky: the masks are the depth's
    own codes, ``isfinite`` and ``isposinf``), K float64 B×3×3 in pixels, metric, position, and the keys.

    ``rgb`` is in ``torch.channels_last`` memory format (a B×3×H×W view of the images' own B×H×W×3 bytes: no
    transpose on the CPU; convolutions take it as it is, ``.contiguous()`` gives NCHW strides if needed). Every
    tensor of the batch is a view of one block of memory (see `_allocate`)."""
    shapes = {s["depth"].shape for s in samples}
    if len(shapes) > 1:
        raise ValueError(f"samples of different sizes {sorted(shapes)} in one batch: augment to a fixed size")
    n, (h, w) = len(samples), samples[0]["depth"].shape
    t = _allocate({"rgb": ((n, h, w, 3), torch.uint8), "depth": ((n, h, w), torch.float32),
                   "intrinsics": ((n, 3, 3), torch.float64), "metric": ((n,), torch.bool),
                   "position": ((n,), torch.int64)})
    arrays = {name: tensor.numpy() for name, tensor in t.items()}
    for i, s in enumerate(samples):
        arrays["rgb"][i], arrays["depth"][i], arrays["intrinsics"][i] = s["rgb"], s["depth"], s["intrinsics"]
        arrays["metric"][i], arrays["position"][i] = bool(s["metric"]), s["position"]
    return {**t, "rgb": t["rgb"].permute(0, 3, 1, 2), "label_type": [s["label_type"] for s in samples],
            "key": [s["key"] for s in samples], "source": [s["source"] for s in samples], "batch_index": batch_index}


class TorchStream(IterableDataset):
    def __init__(self, stream: Stream) -> None:
        self.stream = stream
        self.follow_on = False  # iterated epoch after epoch (a StreamLoader sets it; see `Stream.batches`)
        # (epoch, next batch, publication number) for the workers, written by the main process
        self._start = torch.zeros(3, dtype=torch.int64).share_memory_()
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
        reported = len(self.stream.errors)
        for index, samples in self.stream.batches(worker, workers, follow_on=self.follow_on):
            if samples:
                batch = collate(samples, index)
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

    def loader(self, num_workers: int, pin_memory: bool = False, prefetch_factor: int = 4) -> StreamLoader:
        """A `StreamLoader` over this stream with persistent workers (none: batches made in this process)."""
        return StreamLoader(self, batch_size=None, num_workers=num_workers, pin_memory=pin_memory,
                            prefetch_factor=prefetch_factor if num_workers else None,
                            persistent_workers=num_workers > 0)


class StreamLoader(DataLoader):
    """A ``DataLoader`` of a `TorchStream`, iterated once per epoch: it hands the stream's epoch and next batch
    to its workers each time an epoch starts (so a change made through ``dataset.stream`` directly reaches
    persistent workers too), and its workers fetch the next epoch's first shards while this one ends."""

    def __init__(self, dataset: TorchStream, **kwargs) -> None:
        super().__init__(dataset, **kwargs)
        dataset.follow_on = True

    def __iter__(self):
        self.dataset._publish()
        return super().__iter__()
