"""Losses: exact zeros for perfect predictions, positive otherwise, analytic planes, and the Stage-2 algebra."""

import math

import pytest

torch = pytest.importorskip("torch")

from train import losses as L  # noqa: E402
from train.model import apply_delta_to_ray  # noqa: E402
from train.ops import depth_to_points, focal_normalised, smooth_l1  # noqa: E402

H, W = 48, 64
DEG = math.pi / 180


def _scene(b=2, sky_rows=0):
    """GT points of a bumpy surface seen by a 60 px camera, a few unknown pixels, optional sky on top."""
    k = torch.tensor([[60.0, 0, W / 2 - 0.5], [0, 60.0, H / 2 - 0.5], [0, 0, 1]]).expand(b, 3, 3).clone()
    v, u = torch.meshgrid(torch.arange(H).float(), torch.arange(W).float(), indexing="ij")
    depth = torch.stack([2 + 0.5 * torch.sin(u / 7 + i) + 0.02 * v for i in range(b)])
    depth[:, 5, 7] = torch.nan
    depth[:, :sky_rows] = torch.inf
    valid = torch.isfinite(depth)
    points = depth_to_points(torch.where(valid, depth, torch.nan), k)
    return points, valid, torch.isposinf(depth), k


def test_global_loss_zero_for_an_affine_copy_and_returns_its_scale():
    gt, valid, _, _ = _scene()
    s, tz = torch.tensor([2.0, 0.5]), torch.tensor([0.3, -0.7])
    shift = torch.stack([0 * tz, 0 * tz, tz], -1)[:, None, None]
    pred = (torch.nan_to_num(gt, nan=1.0) - shift) / s[:, None, None, None]
    loss, scale, shift = L.global_loss(pred, gt, valid, 16)
    assert loss.max() < 1e-6
    assert scale.tolist() == pytest.approx(s.tolist(), rel=1e-5)
    assert shift[:, 2].tolist() == pytest.approx(tz.tolist(), rel=1e-4, abs=1e-5)
    worse, _, _ = L.global_loss(pred + 0.05 * torch.randn_like(pred), gt, valid, 16)
    assert (worse > 1e-3).all()


def test_local_loss_zero_for_a_scaled_copy_positive_for_noise():
    gt, valid, _, k = _scene()
    pred = torch.nan_to_num(gt, nan=1.0) / 3.0
    gen = torch.Generator().manual_seed(0)
    for level, res, patches in ((4, 8, 8), (16, 6, 32)):
        loss = L.local_loss(pred, gt, valid, k, torch.full((2,), 3.0), level, res, patches, min_points=8,
                            generator=gen)
        assert loss.max() < 1e-6
        noisy = L.local_loss(pred * (1 + 0.1 * torch.rand_like(pred)), gt, valid, k, torch.full((2,), 3.0), level,
                             res, patches, min_points=8, generator=gen)
        assert (noisy > 1e-4).all()


def test_local_patches_are_dropped_when_the_scale_disagrees_with_the_global_one():
    gt, valid, _, k = _scene()
    pred = torch.nan_to_num(gt, nan=1.0) * 0.5 + 0.01 * torch.randn_like(gt)
    args = (4, 8, 8)
    gen = torch.Generator().manual_seed(0)
    assert (L.local_loss(pred, gt, valid, k, torch.full((2,), 2.0), *args, min_points=8, generator=gen) > 0).all()
    # global scale 100× the local one: every patch is invalid
    assert L.local_loss(pred, gt, valid, k, torch.full((2,), 200.0), *args, min_points=8).abs().max() == 0


def test_patch_radii_doc_oracle():
    k = torch.tensor([[[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]])
    focal = focal_normalised(k, 480, 640)
    assert focal.item() == pytest.approx(0.625)
    z = torch.tensor(2.0)
    for level, r2d, r3d in ((4, 100, 0.4), (16, 25, 0.1), (64, 7, 0.025)):
        got2d, got3d = L.patch_radius(480, 640, focal, level, z)
        assert got2d == r2d and got3d.item() == pytest.approx(r3d)
        assert got3d.item() == pytest.approx((1 / level) * 2 * math.hypot(640, 480) / (2 * 500))


def _rotation(axis, angle):
    c, s = math.cos(angle), math.sin(angle)
    if axis == "z":
        return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _plane():
    """GT: the fronto-parallel plane z = 2 (all normals along z, all neighbour differences in the xy plane)."""
    k = torch.tensor([[[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]]])
    depth = torch.full((1, 24, 32), 2.0)
    return depth_to_points(depth, k), torch.ones(1, 24, 32, dtype=torch.bool)


def test_normal_loss_on_analytic_planes():
    gt, valid = _plane()
    assert L.normal_loss(gt.clone(), gt, valid).item() == pytest.approx(0.0, abs=1e-9)
    assert L.normal_loss(3 * gt + 1, gt, valid).item() == pytest.approx(0.0, abs=1e-9)  # scale/shift invariant
    theta = 10 * DEG  # tilting the plane about x turns every triangle normal by exactly θ
    tilted = gt @ _rotation("x", theta).T
    expected = smooth_l1(torch.tensor(theta), 3 * DEG).item() / max(24, 32)  # 4 triangles × θ / (4·max(H, W))
    assert L.normal_loss(tilted, gt, valid).item() == pytest.approx(expected, rel=1e-4)
    # a rotation about the optical axis keeps the normals: no normal loss
    assert L.normal_loss(gt @ _rotation("z", theta).T, gt, valid).item() == pytest.approx(0.0, abs=1e-7)


def test_edge_loss_on_analytic_planes():
    gt, valid = _plane()
    assert L.edge_loss(gt.clone(), gt, valid).item() == pytest.approx(0.0, abs=1e-9)
    assert L.edge_loss(0.5 * gt - 2, gt, valid).item() == pytest.approx(0.0, abs=1e-9)
    theta = 10 * DEG  # rotating about the optical axis turns every in-plane difference by exactly θ
    rotated = gt @ _rotation("z", theta).T
    expected = smooth_l1(torch.tensor(theta), 3 * DEG).item() / max(24, 32)  # (θ-term + θ-term) / (2·max(H, W))
    assert L.edge_loss(rotated, gt, valid).item() == pytest.approx(expected, rel=1e-4)


def test_mask_loss_supervises_finite_pixels_and_sky_but_not_unknown_ones():
    """MoGe's mask_l2_loss with the "only_known" positive target: finite depth → 1, sky → 0, unknown (NaN, e.g. a
    LiDAR gap over real sky) carries no loss. A mask that says "not sky" only where depth is known is perfect."""
    from train.config import DEFAULTS

    gt, valid, sky, k = _scene(sky_rows=6)
    gt[:, 6:12, 40:] = torch.nan  # unknown pixels below the sky
    valid = torch.isfinite(gt).all(-1)
    batch = {"points": gt, "valid": valid, "sky": sky, "intrinsics": k, "label_type": ["lidar", "synthetic"]}
    weights = {t: DEFAULTS["loss"][t] for t in ("synthetic", "sfm", "lidar")}
    out = {"points": torch.nan_to_num(gt, nan=1.0), "mask": valid.float()}
    terms = L.relative_losses(out, batch, weights, DEFAULTS["loss"])
    assert terms["mask"].abs().max() == 0
    half = torch.full_like(valid, 0.5, dtype=torch.float32)
    labelled = (valid | sky).float().mean((1, 2))
    assert torch.allclose(L.mask_loss(half, valid, sky), 0.25 * labelled)  # the mean runs over all pixels
    # MoGe's default target (not sky → 1, unknown included)
    assert torch.allclose(L.mask_loss(half, valid, sky, "not_sky"), torch.full((2,), 0.25))
    assert (L.mask_loss(valid.float(), valid, sky, "not_sky") > 0).all()


def test_closed_form_scale_target_is_the_least_squares_minimiser():
    p_hat = torch.randn(1, 4, 5, 3, dtype=torch.float64)
    p = 2.5 * p_hat + 0.1 * torch.randn_like(p_hat)
    s = L.scale_target(p_hat, p)
    for offset in (-1e-3, 1e-3):  # the residual grows either side
        assert (((s + offset)[..., None] * p_hat - p) ** 2).sum(-1).gt((s[..., None] * p_hat - p).pow(2).sum(-1)).all()
    lstsq = torch.linalg.lstsq(p_hat.reshape(-1, 3, 1), p.reshape(-1, 3, 1)).solution.reshape(1, 4, 5)
    assert torch.allclose(s, lstsq)


def test_stage2_losses_zero_when_perfect_and_positive_otherwise():
    gt, valid, _, _ = _scene()
    filled = torch.nan_to_num(gt, nan=1.0)
    corrected = filled / 4.0
    scale = torch.full(valid.shape, 4.0)
    delta = torch.zeros(*valid.shape, 2)
    assert L.metric_loss(filled, gt, valid).max() < 1e-7
    assert L.scalefield_loss(scale, corrected, gt, valid).max() < 1e-9
    assert L.ray_loss(filled, gt, valid).max() < 1e-9
    assert L.delta_loss(delta, gt, valid).max() == 0
    assert (L.metric_loss(filled * 1.1, gt, valid) > 1e-3).all()
    assert (L.scalefield_loss(scale * 1.5, corrected, gt, valid) > 1e-3).all()
    assert (L.ray_loss(filled @ _rotation("x", 2 * DEG).T, gt, valid) > 1e-4).all()
    assert (L.delta_loss(delta + 0.3, gt, valid) > 0.1).all()


def test_scalefield_target_is_clamped():
    gt, valid, _, _ = _scene(b=1)
    corrected = torch.nan_to_num(gt, nan=1.0) / 100.0  # needs s = 100, clamped to 20
    at_clamp = L.scalefield_loss(torch.full(valid.shape, 20.0), corrected, gt, valid)
    assert at_clamp.item() < 1e-9


def test_weight_table_follows_the_label_type():
    from train.config import DEFAULTS

    weights = {t: DEFAULTS["loss"][t] for t in ("synthetic", "sfm", "lidar")}
    table = L.weight_table(weights, ["synthetic", "sfm", "lidar"], L.TERMS, "cpu")
    column = dict(zip(L.TERMS, table.T.tolist(), strict=True))
    assert column["patch64"] == [1.0, 0.0, 0.0]
    assert column["patch16"] == [1.0, 1.0, 0.0]
    assert column["normal"] == pytest.approx([0.1, 0.1, 0.0])
    assert column["mask"] == pytest.approx([0.1, 0.1, 0.0])
    with pytest.raises(ValueError, match="label_type"):
        L.weight_table(weights, ["radar"], L.TERMS, "cpu")


# ------------------------------------------------------------------------------------------ ray correction


def _angle_deg(a, b):
    cos = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1))
    return torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))


def test_ray_correction_keeps_range_and_turns_by_the_bounded_angle():
    torch.manual_seed(0)
    p = torch.randn(1000, 3, dtype=torch.float64) * 3
    delta = torch.randn(1000, 2, dtype=torch.float64) * 2
    delta_max = 0.1
    out = apply_delta_to_ray(p, delta, delta_max)
    assert torch.allclose(out.norm(dim=-1), p.norm(dim=-1), rtol=1e-12)
    expected = torch.rad2deg(torch.atan(delta_max * torch.tanh(delta).norm(dim=-1)))
    assert torch.allclose(_angle_deg(out, p), expected, atol=1e-6)
    assert _angle_deg(out, p).max() <= math.degrees(math.atan(math.sqrt(2) * delta_max)) + 1e-9
    assert torch.equal(apply_delta_to_ray(p, torch.zeros_like(delta), delta_max), p) or \
        torch.allclose(apply_delta_to_ray(p, torch.zeros_like(delta), delta_max), p, rtol=1e-12)


@pytest.mark.parametrize("ray", [(0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1), (0, 0.96, 0.28), (1, 0, 0)])
def test_ray_correction_is_stable_along_the_reference_axes(ray):
    p = torch.tensor([ray], dtype=torch.float64) * 2.0
    for delta in ([0.5, 0.0], [0.0, 0.5], [0.7, -0.4]):
        d = torch.tensor([delta], dtype=torch.float64)
        out = apply_delta_to_ray(p, d, 0.1)
        assert torch.isfinite(out).all()
        assert out.norm().item() == pytest.approx(2.0)
        expected = math.degrees(math.atan(0.1 * torch.tanh(d).norm().item()))
        assert _angle_deg(out, p).item() == pytest.approx(expected, abs=1e-6)


def test_anchors_favour_sparse_regions_as_moge2():
    """Left half a smooth plane (many 3-D neighbours within r), right half a rough scatter of depths (few): the
    density-weighted draw puts most anchors on the right; the uniform draw about half."""
    k = torch.tensor([[[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]]])
    depth = torch.full((1, 48, 64), 2.0)
    depth[..., 32:] += torch.rand(1, 48, 32, generator=torch.Generator().manual_seed(0)) * 3
    gt = depth_to_points(depth, k)
    valid = torch.ones(1, 48, 64, dtype=torch.bool)
    focal = focal_normalised(k, 48, 64)
    right = {}
    for offsets in (0, 64):
        anchors = L._anchors(gt, valid, focal, 16, 4000, offsets, torch.Generator().manual_seed(1))
        right[offsets] = float(((anchors % 64) >= 32).float().mean())
    assert abs(right[0] - 0.5) < 0.05
    assert right[64] > 0.75
