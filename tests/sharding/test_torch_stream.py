"""`sharding.torch_stream`: a StreamLoader's workers reuse the shared memory of batches the main process no
longer holds, and never a block of one it still holds, through a tensor, a view or an array."""

from __future__ import annotations

import os

import numpy as np
import pytest

from sharding.augment import Augment
from sharding.stream import Stream
from tests.conftest import small_run

torch = pytest.importorskip("torch")

from sharding.torch_stream import TorchStream  # noqa: E402

BATCHES = 40
PREFETCH = 2
KEPT_PER_WORKER = PREFETCH + 3


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("torch-stream") / "RUN"
    small_run(out)
    return str(out)


def stream(run):
    return Stream([run], batch_size=1, seed=3, augment=Augment(32, 24), epoch_size=BATCHES)


def reference(run, epoch):
    """batch index → (rgb, depth, intrinsics) made in this process, one batch at a time."""
    dataset = TorchStream(stream(run))
    dataset.set_epoch(epoch)
    return {b["batch_index"]: (b["rgb"].clone(), b["depth"].clone(), b["intrinsics"].clone())
            for b in torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=0)}


def block_of(batch) -> int:
    """The inode of the shared-memory file that holds a received batch (one block per batch)."""
    fd, _ = batch["rgb"].untyped_storage()._share_fd_cpu_()
    return os.fstat(fd).st_ino


def same(a, b) -> bool:
    return np.array_equal(a.numpy(), b.numpy(), equal_nan=True)


def test_workers_reuse_the_blocks_of_batches_the_main_process_dropped(run):
    loader = TorchStream(stream(run)).loader(num_workers=2, prefetch_factor=PREFETCH)
    blocks, count = set(), 0
    for batch in loader:
        blocks.add(block_of(batch))
        count += 1
        assert "_block" not in batch  # the loader's own bookkeeping never reaches the caller
        del batch
    assert count == BATCHES
    assert len(blocks) <= 2 * KEPT_PER_WORKER < BATCHES  # without reuse: one new block per batch


def test_a_batch_held_through_a_view_or_an_array_is_never_overwritten(run):
    expected = reference(run, epoch=0)
    loader = TorchStream(stream(run)).loader(num_workers=2, prefetch_factor=PREFETCH)
    kept, blocks = {}, set()
    for batch in loader:
        index = batch["batch_index"]
        blocks.add(block_of(batch))
        if index % 4 == 1:
            kept[index] = ("view", batch["depth"][:, 1:])  # the batch dict and its tensors dropped
        elif index % 4 == 2:
            kept[index] = ("array", batch["rgb"].numpy())
        elif index % 4 == 3:
            kept[index] = ("batch", batch)
        del batch  # index % 4 == 0: nothing kept, its block can be reused
    assert len(blocks) < BATCHES  # blocks were reused meanwhile
    for index, (kind, value) in kept.items():
        rgb, depth, intrinsics = expected[index]
        if kind == "view":
            assert same(value, depth[:, 1:]), index
        elif kind == "array":
            assert np.array_equal(value, rgb.numpy()), index
        else:
            assert same(value["rgb"], rgb) and same(value["depth"], depth), index
            assert same(value["intrinsics"], intrinsics), index


def test_epochs_left_early_give_their_undelivered_blocks_back(run):
    dataset = TorchStream(stream(run))
    loader = dataset.loader(num_workers=2, prefetch_factor=PREFETCH)
    blocks = set()
    for epoch in range(4):  # left after 3 batches: the DataLoader drops the batches already on their way
        dataset.set_epoch(epoch)
        for step, batch in enumerate(loader):
            blocks.add(block_of(batch))
            if step == 2:
                break
        del batch
    dataset.set_epoch(4)
    expected = reference(run, epoch=4)
    delivered = 0
    for batch in loader:
        blocks.add(block_of(batch))
        rgb, depth, _ = expected[batch["batch_index"]]
        assert same(batch["rgb"], rgb) and same(batch["depth"], depth)
        delivered += 1
        del batch
    assert delivered == BATCHES
    assert len(blocks) <= 2 * KEPT_PER_WORKER  # none lost to the abandoned epochs


def test_reuse_memory_false_gives_every_batch_a_fresh_block(run):
    loader = TorchStream(stream(run)).loader(num_workers=2, prefetch_factor=PREFETCH, reuse_memory=False)
    blocks = []
    for batch in loader:
        blocks.append(block_of(batch))
        del batch
    assert len(set(blocks)) == len(blocks) == BATCHES


def test_workers_forked_again_each_epoch_never_reuse(run):
    """Without persistent workers each epoch's new workers would start their blocks under the entries of the
    last epoch's, which the main process may still hold: such a loader gives every batch a fresh block."""
    from sharding.torch_stream import StreamLoader

    dataset = TorchStream(stream(run))
    loader = StreamLoader(dataset, batch_size=None, num_workers=2, prefetch_factor=PREFETCH)
    assert not loader.persistent_workers
    held, blocks = [], []
    for epoch in (0, 1):
        dataset.set_epoch(epoch)
        for batch in loader:
            blocks.append(block_of(batch))
            if batch["batch_index"] % 3 == 0:
                held.append((epoch, batch))
            del batch
    assert len(set(blocks)) == len(blocks) == 2 * BATCHES
    expected = {epoch: reference(run, epoch) for epoch in (0, 1)}
    for epoch, batch in held:
        rgb, depth, _ = expected[epoch][batch["batch_index"]]
        assert same(batch["rgb"], rgb) and same(batch["depth"], depth)


def test_batches_held_into_the_next_epoch_keep_their_blocks(run):
    dataset = TorchStream(stream(run))
    loader = dataset.loader(num_workers=2, prefetch_factor=PREFETCH)
    kept = {}
    for batch in loader:  # epoch 0, read to its end: every fifth batch kept, one through a view only
        if batch["batch_index"] % 5 == 0:
            kept[batch["batch_index"]] = batch["depth"][:, 2:] if batch["batch_index"] == 5 else batch
        del batch
    for epoch in (1, 2):  # two more epochs, one of them left early, while those are held
        dataset.set_epoch(epoch)
        for step, _batch in enumerate(loader):
            if epoch == 2 and step == 3:
                break
        del _batch
    expected = reference(run, epoch=0)
    assert kept
    for index, value in kept.items():
        rgb, depth, _ = expected[index]
        if index == 5:
            assert same(value, depth[:, 2:])
        else:
            assert same(value["rgb"], rgb) and same(value["depth"], depth), index
