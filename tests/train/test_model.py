"""The model: MoGe's token grid and uv map, output contracts, Stage 2 starting as the identity, and loading
timm / DINOv2-named weights by name."""

import pytest

torch = pytest.importorskip("torch")

from train.model import GeometryModel, token_grid  # noqa: E402
from train.ops import uv_map  # noqa: E402
from train.vit import VisionTransformer, evenly_spaced_layers  # noqa: E402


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


def test_outputs_at_the_input_size_with_their_ranges():
    torch.manual_seed(0)
    model = GeometryModel("tiny").eval()
    rgb = torch.randint(0, 256, (2, 3, 45, 61), dtype=torch.uint8)
    with torch.no_grad():
        out = model(rgb, 40)
    assert out["points"].shape == (2, 45, 61, 3) and out["delta"].shape == (2, 45, 61, 2)
    assert (out["points"][..., 2] > 0).all()
    assert ((out["mask"] >= 0) & (out["mask"] <= 1)).all()
    # Stage 2 starts as the identity: ŝ = 1, Δ = 0, metric points = relative points
    assert torch.equal(out["scale"], torch.ones_like(out["scale"]))
    assert torch.allclose(out["metric_points"], out["points"], rtol=1e-6, atol=1e-6)


def test_encoder_loads_timm_and_dinov2_names_from_a_file(tmp_path):
    torch.manual_seed(1)
    source = VisionTransformer("tiny", pos_grid=16)
    state = {f"module.{k}": v for k, v in source.state_dict().items()}
    state["mask_token"] = torch.zeros(1, 192)  # DINOv2 carries one; we don't use it
    path = tmp_path / "dinov2_vitt14.pth"
    torch.save(state, path)
    target = VisionTransformer("tiny")
    report = target.load_pretrained(str(path))
    assert report["missing"] == [] and report["unexpected"] == ["mask_token"]
    for name, value in source.state_dict().items():
        assert torch.equal(target.state_dict()[name], value), name
    image = torch.randn(1, 3, 14 * 5, 14 * 7)
    with torch.no_grad():
        a, _ = source.forward_features(image, [11])
        b, _ = target.forward_features(image, [11])
    assert torch.equal(a[0], b[0])


def test_unknown_size_names_the_choices():
    with pytest.raises(ValueError, match="tiny, small, base, large"):
        VisionTransformer("huge")
