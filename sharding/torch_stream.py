"""A thin PyTorch wrapper over `sharding.stream.Stream` (torch is imported here only, when this module is).

`TorchStream` is an ``IterableDataset`` that yields whole collated batches: use it with
``DataLoader(ds, batch_size=None, num_workers=K)``. Worker k yields batches k, k + K, … which is the order in
which the DataLoader hands them out, so after b batches exactly the first b batches of the rank were consumed,
whatever K is. Record ``batch["batch_index"]`` of the last batch trained on and resume with
``ds.load_state_dict(ds.state_after(batch_index))``. Samples must share one size (augment to a fixed output
size): the collate stacks, it never pads.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from sharding.stream import Stream


def collate(samples: list[dict], batch_index: int) -> dict:
    """Stack a batch: rgb uint8 B×3×H×W, depth float32 B×H×W (NaN unknown, +inf sky), K B×3×3, masks, meta."""
    shapes = {s["depth"].shape for s in samples}
    if len(shapes) > 1:
        raise ValueError(f"samples of different sizes {sorted(shapes)} in one batch: augment to a fixed size")
    depth = torch.from_numpy(np.stack([s["depth"] for s in samples]))
    return {
        "rgb": torch.from_numpy(np.stack([s["rgb"] for s in samples])).permute(0, 3, 1, 2).contiguous(),
        "depth": depth,
        "intrinsics": torch.from_numpy(np.stack([s["intrinsics"] for s in samples])),
        "valid_mask": torch.isfinite(depth),
        "sky_mask": torch.isposinf(depth),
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
        for index, samples in self.stream.batches(worker, workers):
            if samples:
                yield collate(samples, index)

    def state_after(self, batch_index: int) -> dict:
        """The state that resumes right after the batch with this index."""
        return {**self.stream.state_dict(), "next_batch": batch_index + 1}

    def state_dict(self) -> dict:
        return self.stream.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.stream.load_state_dict(state)
