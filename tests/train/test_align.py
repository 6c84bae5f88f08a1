"""The robust solvers against hand-computed answers (the doc's oracles) and brute force."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from train.align import (  # noqa: E402
    align_depth_affine,
    align_points_scale_xyz_shift,
    align_points_scale_z_shift,
    solve_1d,
)

t = torch.tensor


@pytest.mark.parametrize("x, y, trunc, a, value", [
    ([1, 1, 1], [1, 2, 10], None, 2.0, 9.0),
    ([1, 1, 1, 1], [1, 1.1, 1.2, 5], 0.5, 1.1, 0.7),
    ([1, 1, 1, 1], [1, 1.1, 1.2, 5], None, 1.1, 4.1),
    ([1, 1], [1, 3], None, 1.0, 2.0),          # the lower median on ties
    ([-2, 1, 4], [-4, 2, 8.4], None, 2.1, 0.3),  # negative x is flipped; weights |x|
])
def test_solve_1d_oracles(x, y, trunc, a, value):
    got_a, got_value, index = solve_1d(t(x, dtype=torch.float64), t(y, dtype=torch.float64),
                                       torch.ones(len(x), dtype=torch.float64), trunc)
    assert got_a.item() == pytest.approx(a, rel=1e-9)
    assert got_value.item() == pytest.approx(value, rel=1e-6)
    assert y[index] / x[index] == pytest.approx(a)


def _objective(a, x, y, w, trunc):
    e = w * np.abs(a * x - y)
    return (np.minimum(e, trunc) if trunc is not None else e).sum()


@pytest.mark.parametrize("trunc", [None, 0.3, 2.0])
def test_solve_1d_is_the_minimum_over_every_vertex(trunc):
    rng = np.random.default_rng(0)
    for _ in range(50):
        n = int(rng.integers(2, 40))
        x, y, w = rng.normal(size=n), rng.normal(size=n) * 3, rng.uniform(0.1, 2, size=n)
        a, value, _ = solve_1d(t(x), t(y), t(w), trunc)
        brute = min(_objective(v, x, y, w, trunc) for v in y / x)
        assert value.item() == pytest.approx(brute, rel=1e-9, abs=1e-12)
        assert _objective(a.item(), x, y, w, trunc) == pytest.approx(brute, rel=1e-9, abs=1e-12)


def _doc_points():
    return t([(0.1, 0.2, 1.0), (-0.3, 0.1, 1.5), (0.4, -0.2, 2.0), (0.0, 0.0, 2.5), (0.2, 0.3, 3.0)],
             dtype=torch.float64)


@pytest.mark.parametrize("trunc", [1.0, None])
def test_scale_z_shift_doc_oracle(trunc):
    p = _doc_points()
    g = 2 * p + t([0, 0, 1.0], dtype=torch.float64)
    g[4] = t([5.0, 5, 5])
    s, shift = align_points_scale_z_shift(p, g, 1 / g[:, 2], trunc)
    assert s.item() == pytest.approx(2.0)
    assert shift.tolist() == pytest.approx([0, 0, 1.0])


def test_scale_xyz_shift_doc_oracle():
    p = _doc_points()
    g = 2 * p + t([0.5, -0.25, 1.0], dtype=torch.float64)
    g[4] = t([5.0, 5, 5])
    s, shift = align_points_scale_xyz_shift(p, g, torch.ones(5, dtype=torch.float64), 1.0)
    assert s.item() == pytest.approx(2.0)
    assert shift.tolist() == pytest.approx([0.5, -0.25, 1.0])


@pytest.mark.parametrize("anchors", [0, 16])
def test_planted_scale_and_shift_survive_outliers(anchors):
    """30 % gross outliers: the truncated fit still returns the planted (s, t_z) exactly, batched; the
    two-round anchor subset finds the same optimum as trying every point."""
    rng = np.random.default_rng(1)
    b, n = 3, 300
    p = torch.from_numpy(rng.uniform([-1, -1, 1], [1, 1, 4], size=(b, n, 3)))
    scale, tz = t([0.5, 3.0, 12.0], dtype=torch.float64), t([0.2, -1.0, 4.0], dtype=torch.float64)
    g = scale[:, None, None] * p + torch.stack([torch.zeros(b), torch.zeros(b), tz], -1)[:, None].double()
    bad = torch.from_numpy(rng.random((b, n)) < 0.3)
    g[bad] = g[bad] * torch.from_numpy(rng.uniform(1.5, 4, size=(int(bad.sum()), 1)))
    s, shift = align_points_scale_z_shift(p, g, 1 / g[..., 2], 1.0, anchors=anchors)
    assert s.tolist() == pytest.approx(scale.tolist(), rel=1e-9)
    assert shift[:, 2].tolist() == pytest.approx(tz.tolist(), rel=1e-9, abs=1e-9)
    assert shift[:, :2].abs().max() == 0


def test_scale_carries_gradient_and_a_negative_fit_is_unusable():
    p = _doc_points().requires_grad_(True)
    g = 2 * p.detach() + t([0, 0, 1.0], dtype=torch.float64)
    s, _ = align_points_scale_z_shift(p, g, torch.ones(5, dtype=torch.float64), 1.0)
    s.backward()
    assert p.grad.abs().sum() > 0
    s, shift = align_points_scale_z_shift(_doc_points(), -g, torch.ones(5, dtype=torch.float64), 1.0)
    assert s.item() == 0 and shift.abs().sum() == 0


def test_depth_affine_alignment():
    s, shift = align_depth_affine(t([1.0, 2, 3, 4]), t([3.0, 5, 7, 100]), torch.ones(4))
    assert (s.item(), shift.item()) == pytest.approx((2.0, 1.0))
