"""A thin PyTorch wrapper over `sharding.stream.Stream` (torch is imported here only, when this module is).

`TorchStream` is an ``IterableDataset`` that yields whole collated batches: use it with
``DataLoader(ds, batch_size=None, num_workers=K)``. Worker k yields batches k, k + K, … which is the order in
which the DataLoader hands them out, so after b batches exactly the first b batches of the rank were consumed,
whatever K is. Record ``batch["batch_index"]`` of the last batch trained on and resume with
``ds.load_state_dict(ds.state_after(batch_index))``. Samples must share one size (augment to a fixed output
size): the collate stacks, it never pads.

Each worker makes its own filesystems, prefetch threads and file handles (`sharding.shard_io`) after the
DataLoader forks it, so ``s3://`` and ``gs://`` runs work with any number of workers. In a worker the collate
writes each stacked tensor straight into shared memory, as torch's own ``default_collate`` does, so handing a
batch to the main process copies nothing more.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from sharding.stream import Stream


def _empty(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised tensor, in shared memory when in a DataLoader worker (as ``default_collate`` makes it), so
    that handing it to the main process copies nothing."""
    if get_worker_info() is None:
        return torch.empty(shape, dtype=dtype)
    like = torch.empty(0, dtype=dtype)
    storage = like._typed_storage()._new_shared(int(np.prod(shape)), device=like.device)
    return like.new(storage).resize_(*shape)


def _stacked(arrays: list[np.ndarray], dtype: torch.dtype, channels_first: bool = False) -> torch.Tensor:
    """One B×… tensor of equally shaped arrays (H×W×C → C×H×W when ``channels_first``), each copied once."""
    shape = arrays[0].shape[2:] + arrays[0].shape[:2] if channels_first else arrays[0].shape
    out = _empty((len(arrays), *shape), dtype)
    target = out.numpy()
    for i, array in enumerate(arrays):
        target[i] = np.moveaxis(array, 2, 0) if channels_first else array
    return out


def collate(samples: list[dict], batch_index: int) -> dict:
    """Stack a batch: rgb uint8 B×3×H×W, depth float32 B×H×W (NaN unknown, +inf sky), K B×3×3, masks, meta."""
    shapes = {s["depth"].shape for s in samples}
    if len(shapes) > 1:
        raise ValueError(f"samples of different sizes {sorted(shapes)} in one batch: augment to a fixed size")
    depth = _stacked([s["depth"] for s in samples], torch.float32)
    valid, sky = _empty(depth.shape, torch.bool), _empty(depth.shape, torch.bool)
    np.isfinite(depth.numpy(), out=valid.numpy())
    np.isposinf(depth.numpy(), out=sky.numpy())
    return {
        "rgb": _stacked([s["rgb"] for s in samples], torch.uint8, channels_first=True),
        "depth": depth,
        "intrinsics": torch.from_numpy(np.stack([s["intrinsics"] for s in samples])),
        "valid_mask": valid,
        "sky_mask": sky,
        "metric": torch.tensor([bool(s["metric"]) for s in samples]),
        "label_type": [s["label_type"] for s in samples],
        "key": [s["key"] for s in samples],
        "source": [s["source"] for s in samples],
        "position": torch.tensor([s["position"] for s in samples]),
        "batch_index": batch_index,
    }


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
