"""Torch geometry against its sources: MoGe's masked nearest resize as utils3d computes it."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from train.ops import masked_nearest_pick  # noqa: E402


def _utils3d_masked_nearest_resize(mask: np.ndarray, size: int):
    """EasternJournalist/utils3d@3fab839f utils3d/torch/maps.py ``masked_nearest_resize`` (the commit MoGe pins),
    transcribed in numpy for one H×W mask and a size×size target: pad by ⌈f⌉//2 + 1, slide a ⌈f⌉-window,
    take each target cell's window at round(centre − f/2) + padding, the nearest valid pixel centre
    ('integer-corner' pixel coordinates), argmin's first on ties. Returns (flat index, valid) per cell."""
    height, width = mask.shape
    fh, fw = max(1, height / size), max(1, width / size)
    fh_i, fw_i = math.ceil(fh), math.ceil(fw)
    ph, pw = fh_i // 2 + 1, fw_i // 2 + 1
    cols, rows = np.meshgrid(np.arange(width, dtype=np.float32) + 0.5, np.arange(height, dtype=np.float32) + 0.5)
    pixels = np.pad(np.stack([cols, rows], -1), ((ph, ph), (pw, pw), (0, 0)))
    indices = np.pad(np.arange(height * width).reshape(height, width), ((ph, ph), (pw, pw)))
    padded = np.pad(mask, ((ph, ph), (pw, pw)))
    u = torch.linspace(0.5 / size, 1 - 0.5 / size, size, dtype=torch.float32).numpy()  # uv_map's float32 linspace
    centres = np.stack(np.meshgrid(u * width, u * height), -1).astype(np.float32)  # (size, size, 2) as (x, y)
    lefttop = centres - np.array([fw / 2, fh / 2], dtype=np.float32)
    start = np.round(lefttop).astype(np.int64) + np.array([pw, ph])
    index, valid = [], []
    for i in range(size):
        for j in range(size):
            x0, y0 = start[i, j]
            win_m = padded[y0:y0 + fh_i, x0:x0 + fw_i].reshape(-1)
            win_p = pixels[y0:y0 + fh_i, x0:x0 + fw_i].reshape(-1, 2)
            win_i = indices[y0:y0 + fh_i, x0:x0 + fw_i].reshape(-1)
            d = np.square(win_p - centres[i, j])
            d = np.where(win_m, d[:, 0] + d[:, 1], np.inf)
            index.append(win_i[int(np.argmin(d))])
            valid.append(bool(win_m.any()))
    return np.array(index), np.array(valid)


@pytest.mark.parametrize("h, w, n, density", [(41, 41, 24, 0.5), (48, 64, 16, 0.3), (10, 13, 16, 0.7),
                                              (96, 128, 64, 0.05), (37, 29, 6, 0.9)])
def test_masked_nearest_pick_is_utils3d_masked_nearest_resize(h, w, n, density):
    rng = np.random.default_rng(h * w + n)
    mask = rng.random((h, w)) < density
    index, valid = masked_nearest_pick(torch.from_numpy(mask)[None], n)
    want_index, want_valid = _utils3d_masked_nearest_resize(mask, n)
    assert np.array_equal(valid[0].numpy(), want_valid)
    assert np.array_equal(index[0].numpy()[want_valid], want_index[want_valid])
    assert not index[0].numpy()[~want_valid].any()


def test_sparse_masks_keep_utils3ds_sample_count():
    """The issue's case: a 50 % random 41×41 mask resized to 24×24 keeps ~538 of 576 cells with utils3d's
    fixed ⌈h/n⌉ window (cells of a partition by (row·n)//h, some 1 px wide, keep ~472)."""
    counts = []
    for seed in range(4):
        mask = torch.from_numpy(np.random.default_rng(seed).random((41, 41)) < 0.5)
        counts.append(int(masked_nearest_pick(mask, 24)[1].sum()))
    assert 525 < np.mean(counts) < 550, counts


@pytest.mark.parametrize("scale", [1.0, 1e-8, 1e-15, 1e-23, 0.0])
def test_angles_and_their_gradients_at_any_magnitude(scale):
    """Triangle normals of a collapsing point map are tiny (1e-15 … 1e-23): the angle stays right and its
    gradient finite (a plain atan2's squares underflow there: inf · 0 = NaN, and every step is skipped)."""
    from train.ops import angle_between

    a = torch.tensor([[1.0, 2.0, 3.0], [1.0, 0, 0], [0, 1.0, 0], [1.0, 1.0, 0], [1.0, 0, 3.0]]) * scale
    b = torch.tensor([[1.0, 2.0, 3.0], [0, 1.0, 0], [0, -1.0, 0], [1.0, 0, 0], [1.0, 0, 3.0001]]) * scale
    a.requires_grad_()
    angle = angle_between(a, b)
    want = [0.0, math.pi / 2, math.pi, math.pi / 4, 0.0] if scale else [0.0] * 5
    assert angle.detach().tolist() == pytest.approx(want, abs=1e-4)
    (angle * torch.tensor([1.0, 1.0, 0.0, 1.0, 0.0])).sum().backward()  # masked terms too, as the losses do
    assert torch.isfinite(a.grad).all()
