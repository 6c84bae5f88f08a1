"""A thin PyTorch wrapper over `sharding.stream.Stream` (torch is imported here only, when this module is).

`TorchStream` is an ``IterableDataset`` that yields whole collated batches: use it with
``DataLoader(ds, batch_size=None, num_workers=K)``. Worker k yields batches k, k + K, … which is the order in
which the DataLoader hands them out, so after b batches exactly the first b batches of the rank were consumed,
whatever K is. Record ``batch["batch_index"]`` of the last batch trained on and resume with
``ds.load_state_dict(ds.state_after(batch_index))``. Samples must share one size (augment to a fixed output
size): the collate stacks, it never pads.

Each worker makes its own filesystems, prefetch threads and file handles (`sharding.shard_io`) after the
DataLoader forks it, so ``s3://`` and ``gs://`` runs work with any number of workers. In a worker the collate
writes the whole batch straight into one block of shared memory (torch's own ``default_collate`` makes one per
tensor), so handing it to the main process passes one segment and copies nothing more.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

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

    def __len__(self) -> int:
        return len(self.stream)

    def __iter__(self):
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        reported = len(self.stream.errors)
        for index, samples in self.stream.batches(worker, workers):
            if samples:
                batch = collate(samples, index)
                batch["errors"] = self.stream.errors[reported:]  # damaged samples skipped since the last batch
                reported = len(self.stream.errors)
                yield batch

    def state_after(self, batch_index: int) -> dict:
        """The state that resumes right after the batch with this index."""
        return {**self.stream.state_dict(), "next_batch": batch_index + 1}

    def state_dict(self) -> dict:
        return self.stream.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.stream.load_state_dict(state)
