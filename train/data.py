"""Shards → training batches: the weighted `sharding` stream with exact-K augmentation, and GT point maps.

Batches are `sharding.torch_stream.collate`'s: rgb uint8 B×3×H×W, depth B×H×W (planar z, NaN unknown, +inf
sky), intrinsics B×3×3 in pixels, metric and label_type per sample. `to_device` adds the GT ``points``
(B×H×W×3, camera frame, non-finite where depth is), ``valid`` (finite depth) and ``sky`` (+inf).
"""

from __future__ import annotations

import torch
from torch.utils.data import DataLoader

from sharding.augment import Augment
from sharding.stream import Stream
from sharding.torch_stream import TorchStream
from train.ops import depth_to_points


def make_stream(cfg: dict, rank: int = 0, world: int = 1) -> TorchStream:
    """This rank's training stream: the configured runs and mix, augmented to the fixed training size, the crop
    centred on the principal point unless ``data.random_crop_position`` (see `sharding.augment`)."""
    data = cfg["data"]
    augment = Augment(out_width=data["width"], out_height=data["height"], fov_scale=tuple(data["fov_scale"]),
                      aspect_jitter=tuple(data["aspect_jitter"]), colour=data["colour"], blur_prob=data["blur_prob"],
                      jpeg_prob=data["jpeg_prob"], centre_on_principal_point=not data["random_crop_position"])
    stream = Stream(data["runs"], by=data["by"], weights=data["weights"] or None, seed=cfg["seed"],
                    batch_size=data["batch_size"], rank=rank, world=world, augment=augment)
    return TorchStream(stream)


def make_loader(dataset: TorchStream, workers: int, pin_memory: bool) -> DataLoader:
    """One loader for the whole job: its workers persist across epochs (each keeps its filesystems and shard
    cache handles; see `sharding.torch_stream`), iterate it once per epoch."""
    return dataset.loader(workers, pin_memory=pin_memory)


def to_device(batch: dict, device: torch.device) -> dict:
    out = dict(batch)
    for key in ("rgb", "depth", "intrinsics", "metric"):
        out[key] = batch[key].to(device, non_blocking=True)
    depth = out["depth"].float()
    out["valid"] = torch.isfinite(depth)
    out["sky"] = torch.isposinf(depth)
    out["points"] = depth_to_points(torch.where(out["valid"], depth, torch.nan), out["intrinsics"].float())
    return out
