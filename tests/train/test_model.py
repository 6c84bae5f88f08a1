"""The model: MoGe's token grid and uv map, the float32 output path under bf16 autocast, MoGe-1's decoder
(nearest-neighbour transposed convs, 2× hidden width), output contracts, and Stage 2 starting as the identity
on the shift-recovered map."""

import math

import pytest

torch = pytest.importorskip("torch")
from torch import nn  # noqa: E402

from train.model import GeometryModel, ResidualBlock, UpStage, token_grid  # noqa: E402
from train.ops import depth_to_points, uv_map  # noqa: E402
from train.vit import evenly_spaced_layers  # noqa: E402


@pytest.mark.parametrize("tokens, aspect, grid", [(3600, 4 / 3, (52, 69)), (1200, 1.0, (35, 35)),
                                                  (2500, 16 / 9, (38, 67)), (1200, 2.0, (24, 49))])
def test_token_grid_doc_oracles(tokens, aspect, grid):
    assert token_grid(tokens, 900, round(900 * aspect)) == grid


def test_uv_map_doc_oracle():
    uv = uv_map(3, 4)
    assert uv[0, 0].tolist() == pytest.approx([-0.6, -0.2, 0.2, 0.6])
    assert uv[1, :, 0].tolist() == pytest.approx([-0.4, 0.0, 0.4])


def test_layers_are_evenly_spaced():
    assert evenly_spaced_layers(24) == [5, 11, 17, 23]
    assert evenly_spaced_layers(12) == [2, 5, 8, 11]


class _Features(nn.Module):
    """Stands in for the decoder: emits fixed last-stage features in the decoder's dtype (bf16 under autocast)."""

    def __init__(self, features):
        super().__init__()
        self.features = features

    def forward(self, x):
        return self.features.to(x.dtype) + 0 * x.mean()


def _bf16_parts(x: torch.Tensor) -> list[torch.Tensor]:
    """Three bf16-representable maps summing to x within float32 precision (8 + 8 + 8 mantissa bits)."""
    parts = []
    for _ in range(3):
        part = x.bfloat16().float()
        parts.append(part)
        x = x - part
    return parts


def _pass_through(head: nn.Module, channels: list[list[int]]) -> None:
    """Make a head output k the sum of its input channels ``channels[k]``: 3×3 conv centre taps ±1 into channels
    2k, 2k + 1, ReLU, 1×1 conv +1 / −1 (relu(a) − relu(−a) = a; every weight is 0 or ±1)."""
    with torch.no_grad():
        head.conv.weight.zero_(), head.conv.bias.zero_(), head.out.weight.zero_(), head.out.bias.zero_()
        for k, group in enumerate(channels):
            for c in group:
                head.conv.weight[2 * k, c, 1, 1] = 1.0
                head.conv.weight[2 * k + 1, c, 1, 1] = -1.0
            head.out.weight[k, 2 * k] = 1.0
            head.out.weight[k, 2 * k + 1] = -1.0


def test_an_exact_point_map_survives_the_output_path_under_bf16_autocast():
    """At a GPU training resolution (384×512), with the decoder's features in bf16 (as under autocast) carrying an
    exact GT map as three bf16 parts per coordinate, the model's points equal the GT to float32 precision: the
    heads and the remap run in float32 (in bf16 the head's output alone would leave |Δz|/z up to ~8e-3). And the
    uv map the heads see is the exact float32 one (in bf16, adjacent columns collide)."""
    h, w = 384, 512
    k = torch.tensor([[[300.0, 0, w / 2 - 0.5], [0, 300.0, h / 2 - 0.5], [0, 0, 1]]])
    v, u = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    depth = (3 + 0.8 * torch.sin(u / 37) + 0.004 * v)[None]
    gt = depth_to_points(depth, k)
    raw = torch.cat([gt[..., :2] / gt[..., 2:], torch.log(gt[..., 2:])], -1).permute(0, 3, 1, 2)
    model = GeometryModel("tiny").eval()
    width = model.heads["points"].conv.in_channels - 2
    parts = [p for coord in range(3) for p in _bf16_parts(raw[:, coord:coord + 1])]
    features = torch.cat([*parts, torch.zeros(1, width - 9, h, w)], 1)
    model.stages = nn.ModuleList([_Features(features)])
    _pass_through(model.heads["points"], [[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    _pass_through(model.heads["delta"], [[width], [width + 1]])  # the uv channels, appended after the features
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(torch.zeros(1, 3, h, w, dtype=torch.uint8), 12)
    assert out["points"].dtype == torch.float32
    rel_z = ((out["points"][..., 2] - gt[..., 2]).abs() / gt[..., 2]).max().item()
    assert rel_z < 1e-6, rel_z
    assert torch.allclose(out["points"], gt, rtol=1e-6, atol=1e-6)
    uv = out["delta"][0].permute(2, 0, 1)
    assert torch.equal(uv, uv_map(h, w))
    assert (uv[0, :, 1:] != uv[0, :, :-1]).all()


def test_transposed_convs_start_as_nearest_neighbour_upsampling():
    """MoGe's ``_make_upsampler`` ties the 2×2 taps, so the first up-sampling repeats each input pixel (no
    checkerboard at initialisation)."""
    torch.manual_seed(0)
    stage = UpStage(16, 8)
    x = torch.randn(1, 18, 5, 7)
    y = stage.up(x)
    blocks = y.reshape(1, 8, 5, 2, 7, 2)
    assert torch.allclose(blocks, blocks[:, :, :, :1, :, :1].expand_as(blocks), atol=1e-6)


def test_residual_blocks_are_moge1s_with_twice_the_width_inside():
    block = ResidualBlock(64)
    convs = [m for m in block.body if isinstance(m, nn.Conv2d)]
    norms = [m for m in block.body if isinstance(m, nn.GroupNorm)]
    assert [(c.in_channels, c.out_channels) for c in convs] == [(64, 128), (128, 64)]
    assert [(n.num_groups, n.num_channels) for n in norms] == [(1, 64), (4, 128)]


@pytest.mark.parametrize("encoder", ["dinov3", "dinov2"])
def test_outputs_at_the_input_size_with_their_ranges(encoder):
    torch.manual_seed(0)
    model = GeometryModel("tiny", encoder=encoder).eval()
    rgb = torch.randint(0, 256, (2, 3, 45, 61), dtype=torch.uint8)
    with torch.no_grad():
        out = model(rgb, 40)
        relative = model(rgb, 40, metric=False)
    assert set(relative) == {"points", "mask"} and torch.equal(relative["points"], out["points"])
    assert out["points"].shape == (2, 45, 61, 3) and out["delta"].shape == (2, 45, 61, 2)
    assert (out["points"][..., 2] > 0).all()
    assert ((out["mask"] >= 0) & (out["mask"] <= 1)).all()
    # Stage 2 starts as the identity on the shift-recovered map: ŝ = 1, Δ = 0
    assert torch.equal(out["scale"], torch.ones_like(out["scale"]))
    camera = out["points"] + torch.stack([0 * out["shift"], 0 * out["shift"], out["shift"]], -1)[:, None, None]
    assert torch.allclose(out["metric_points"], camera, rtol=1e-5, atol=1e-5)


def test_the_global_scale_ablation_has_one_scale_per_image():
    torch.manual_seed(0)
    model = GeometryModel("tiny", scale="global", recover_shift=False).eval()
    assert "scale" not in model.heads
    with torch.no_grad():
        nn.init.normal_(model.scale_mlp[-1].weight)
        out = model(torch.randint(0, 256, (2, 3, 48, 64), dtype=torch.uint8), 12)
    scale = out["scale"]
    assert torch.equal(scale, scale[:, :1, :1].expand_as(scale)) and not torch.equal(scale[0], scale[1])
    assert torch.equal(out["shift"], torch.zeros(2))


def test_the_recovered_shift_puts_a_shifted_pinhole_map_back_in_the_camera_frame():
    h, w = 48, 64
    k = torch.tensor([[[50.0, 0, w / 2 - 0.5], [0, 50.0, h / 2 - 0.5], [0, 0, 1]]])
    v, u = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    gt = depth_to_points((2 + 0.5 * torch.sin(u / 7) + 0.03 * v)[None], k)
    from train.ops import recover_focal_shift

    for shift in (1.4, 0.0, -3.0):
        relative = (gt - torch.tensor([0, 0, shift])) / 3
        focal, t = recover_focal_shift(relative, torch.ones(1, h, w, dtype=torch.bool))
        assert t.item() * 3 == pytest.approx(shift, abs=1e-5)
        assert focal.item() == pytest.approx(50 / (math.hypot(w, h) / 2), rel=1e-5)  # f over the half diagonal


def test_no_stage2_loss_reaches_the_relative_maps_scale_through_the_recovered_shift():
    """The model's own composition, with a recovered z-shift t ≠ 0: P̂ → kP̂ moves t → kt (MoGe's recovery is
    scale-equivariant), so the camera map P̂ + t only scales and no metric or ray loss may see k. t is not
    differentiated, so a gauge taken on P̂ + t rather than on P̂ leaks a gradient along k: measured before the fix,
    ∂/∂log k = −0.07 (metric) and −0.06 (ray) here, and the relative map's depth grew 90× to e^21-fold in 600 CPU
    steps of the global-scale ablation until ŝ hit its clamp (metric AbsRel 1.000)."""
    from train.losses import metric_losses

    torch.manual_seed(0)
    model = GeometryModel("tiny")
    with torch.no_grad():
        for last in model._stage2_outputs():
            nn.init.normal_(last.weight, std=0.1)
    log_k = torch.zeros((), requires_grad=True)  # adds log k to the head's log z: P̂ → k·P̂ (x = u′·z, y = v′·z)
    model.heads["points"].register_forward_hook(
        lambda module, inputs, raw: raw + torch.stack([0 * log_k, 0 * log_k, log_k])[None, :, None, None])
    out = model(torch.randint(0, 256, (2, 3, 48, 64), dtype=torch.uint8), 12)
    assert out["shift"].abs().min() > 0.1 * out["points"][..., 2].mean()  # a real shift in both samples
    gt = out["points"].detach() * torch.tensor([3.0, 3.3, 3.0]) + torch.tensor([0.0, 0.0, 1.2])
    batch = {"points": gt, "valid": torch.ones(gt.shape[:3], dtype=torch.bool), "metric": torch.ones(2, dtype=bool)}
    losses = metric_losses(out, batch)
    weights = list(model.heads["points"].parameters())
    for name in ("metric", "ray"):
        along_k, *shape = torch.autograd.grad(losses[name].sum(), [log_k, *weights], retain_graph=True)
        assert abs(float(along_k)) < 1e-6, name
        assert sum(float(g.abs().sum()) for g in shape) > 1e-3, name  # P̂'s shape and directions still learn


def test_the_metric_losses_cannot_trade_the_relative_maps_scale_against_the_scale_field():
    """ŝ·P̂ is unchanged by P̂ → λP̂, ŝ → ŝ/λ, and no relative loss sees λ: left free, P̂ and ŝ drift along it. The
    metric path passes P̂ through `fixed_gauge`: the same values, no gradient along P̂'s global scale."""
    from train.model import fixed_gauge

    torch.manual_seed(0)
    points = (torch.rand(2, 6, 8, 3) + torch.tensor([0.0, 0.0, 1.0])).requires_grad_()
    gauged = fixed_gauge(points)
    assert torch.allclose(gauged, points, rtol=1e-6)
    target = torch.rand(2, 6, 8, 3) * 5
    ((3.0 * gauged - target).abs().sum()).backward()
    along_scale = (points.grad * points).sum((1, 2, 3))  # d/dλ of the loss at P̂ → λP̂
    assert along_scale.abs().max() < 1e-4 * points.grad.abs().sum()
    assert points.grad.abs().sum() > 1  # shape and directions still learn
