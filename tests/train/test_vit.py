"""The encoders against their sources: the official DINOv2 / DINOv3 parameter names and shapes (listed here from
the official model code, not from ours), strict loading with a full report, DINOv3's RoPE against an independent
re-implementation, and DINOv2's position-embedding interpolation as DINOv2 computes it."""

import math

import pytest

torch = pytest.importorskip("torch")
import torch.nn.functional as F  # noqa: E402

from train import vit  # noqa: E402
from train.vit import VisionTransformer  # noqa: E402

# facebookresearch/dinov3 dinov3/hub/backbones.py dinov3_vit{s,b,l}16 and dinov2 dinov2/models/vision_transformer.py
# vit_{small,base,large}: (embed dim, depth, heads)
OFFICIAL = {"small": (384, 12, 6), "base": (768, 12, 12), "large": (1024, 24, 16)}


def official_dinov3_shapes(dim: int, depth: int, heads: int) -> dict:
    """The state dict of dinov3 ``DinoVisionTransformer`` as the hub builds ViT-S/B/L/16 (patch 16,
    n_storage_tokens=4, mask_k_bias=True, layerscale, ffn_ratio 4, qkv/proj/ffn biases, no untied norms), from
    dinov3/models/vision_transformer.py (__init__: patch_embed, cls_token, storage_tokens, rope_embed, blocks,
    norm, mask_token), dinov3/layers/rope_position_encoding.py (buffer ``periods`` of D_head // 4, persistent),
    dinov3/layers/attention.py (LinearKMaskedBias: buffer ``bias_mask``), dinov3/layers/block.py (norm1, attn,
    ls1, norm2, mlp, ls2), dinov3/layers/ffn_layers.py (Mlp fc1, fc2), dinov3/layers/layer_scale.py (gamma)."""
    shapes = {"cls_token": (1, 1, dim), "storage_tokens": (1, 4, dim), "mask_token": (1, dim),
              "rope_embed.periods": (dim // heads // 4,), "patch_embed.proj.weight": (dim, 3, 16, 16),
              "patch_embed.proj.bias": (dim,), "norm.weight": (dim,), "norm.bias": (dim,)}
    for i in range(depth):
        b = f"blocks.{i}."
        shapes.update({b + "norm1.weight": (dim,), b + "norm1.bias": (dim,), b + "attn.qkv.weight": (3 * dim, dim),
                       b + "attn.qkv.bias": (3 * dim,), b + "attn.qkv.bias_mask": (3 * dim,),
                       b + "attn.proj.weight": (dim, dim), b + "attn.proj.bias": (dim,), b + "ls1.gamma": (dim,),
                       b + "norm2.weight": (dim,), b + "norm2.bias": (dim,), b + "mlp.fc1.weight": (4 * dim, dim),
                       b + "mlp.fc1.bias": (4 * dim,), b + "mlp.fc2.weight": (dim, 4 * dim), b + "mlp.fc2.bias": (dim,),
                       b + "ls2.gamma": (dim,)})
    return shapes


def official_dinov2_shapes(dim: int, depth: int, registers: int = 0) -> dict:
    """dinov2 ``DinoVisionTransformer`` as the hub builds vit_*14 (img_size 518 → 37² patches, block_chunks=0,
    init_values=1.0): cls_token, pos_embed (1, 1 + 37², D), register_tokens for the _reg models, mask_token,
    blocks.N.{norm1, attn.qkv, attn.proj, ls1, norm2, mlp.fc1, mlp.fc2, ls2}, norm."""
    shapes = {"cls_token": (1, 1, dim), "pos_embed": (1, 1 + 37 * 37, dim), "mask_token": (1, dim),
              "patch_embed.proj.weight": (dim, 3, 14, 14), "patch_embed.proj.bias": (dim,), "norm.weight": (dim,),
              "norm.bias": (dim,)}
    if registers:
        shapes["register_tokens"] = (1, registers, dim)
    for name, shape in official_dinov3_shapes(dim, depth, 1).items():
        if name.startswith("blocks.") and not name.endswith("bias_mask"):
            shapes[name] = shape
    return shapes


def _official_state(shapes: dict, seed: int = 0) -> dict:
    """Random tensors of the official shapes; the buffers as the official code initialises them."""
    gen = torch.Generator().manual_seed(seed)
    state = {name: 0.05 * torch.randn(shape, generator=gen) for name, shape in shapes.items()}
    for name, shape in shapes.items():
        if name.endswith("bias_mask"):  # dinov3 init_weights_vit: ones, the key third zero
            state[name] = torch.ones(shape)
            state[name][shape[0] // 3: 2 * shape[0] // 3] = 0
        elif name == "rope_embed.periods":  # base 100: 100 ** (2 i / (D_head / 2))
            quarter = shape[0]
            state[name] = 100.0 ** (2 * torch.arange(quarter, dtype=torch.float32) / (2 * quarter))
        elif name.endswith(("norm1.weight", "norm2.weight", "norm.weight")):
            state[name] = 1 + state[name]
    return state


@pytest.mark.parametrize("family", ["dinov3", "dinov2"])
def test_official_names_and_shapes_for_s_b_l(family):
    for size, (dim, depth, heads) in OFFICIAL.items():
        with torch.device("meta"):
            encoder = VisionTransformer(size, family)
        expected = official_dinov3_shapes(dim, depth, heads) if family == "dinov3" else \
            official_dinov2_shapes(dim, depth)
        del expected["mask_token"]  # a checkpoint tensor we do not use (train.vit.IGNORED)
        got = {k: tuple(v.shape) for k, v in encoder.state_dict().items()}
        assert got == expected, (size, set(got) ^ set(expected))


def _layer_norm(x, weight, bias, eps):
    mean = x.mean(-1, keepdim=True)
    var = ((x - mean) ** 2).mean(-1, keepdim=True)
    return (x - mean) / torch.sqrt(var + eps) * weight + bias


def _rope_rotate(x, rows, cols, periods):
    """Independent RoPE: each channel pair (m, m + D_h/2) of a patch token is a complex number turned by the
    angle 2π·y/P_m (m < D_h/4) or 2π·x/P_(m − D_h/4) (the rest), y, x the patch centre in [−1, 1] per axis."""
    half = x.shape[-1] // 2
    quarter = half // 2
    ys = [(2 * (i + 0.5) / rows - 1) for i in range(rows) for _ in range(cols)]
    xs = [(2 * (j + 0.5) / cols - 1) for _ in range(rows) for j in range(cols)]
    angle = torch.zeros(len(ys), half, dtype=torch.float64)
    for t, (y, xx) in enumerate(zip(ys, xs, strict=True)):
        for m in range(half):
            coord, period = (y, periods[m]) if m < quarter else (xx, periods[m - quarter])
            angle[t, m] = 2 * math.pi * coord / float(period)
    z = torch.complex(x[..., :half], x[..., half:]) * torch.polar(torch.ones_like(angle), angle)
    return torch.cat([z.real, z.imag], dim=-1)


def _reference_dinov3(state, image, heads, layers, eps=1e-5):
    s = {k: v.double() for k, v in state.items()}
    b = image.shape[0]
    x = F.conv2d(image.double(), s["patch_embed.proj.weight"], s["patch_embed.proj.bias"], stride=16)
    rows, cols = x.shape[-2:]
    x = x.flatten(2).transpose(1, 2)
    x = torch.cat([s["cls_token"].expand(b, -1, -1), s["storage_tokens"].expand(b, -1, -1), x], dim=1)
    dim = x.shape[-1]
    head_dim = dim // heads
    outs = []
    for i in range(max(layers) + 1):
        p = f"blocks.{i}."
        y = _layer_norm(x, s[p + "norm1.weight"], s[p + "norm1.bias"], eps)
        qkv = y @ s[p + "attn.qkv.weight"].T + s[p + "attn.qkv.bias"] * s[p + "attn.qkv.bias_mask"]
        q, k, v = qkv.reshape(b, -1, 3, heads, head_dim).permute(2, 0, 3, 1, 4)
        q = torch.cat([q[..., :5, :], _rope_rotate(q[..., 5:, :], rows, cols, s["rope_embed.periods"])], dim=-2)
        k = torch.cat([k[..., :5, :], _rope_rotate(k[..., 5:, :], rows, cols, s["rope_embed.periods"])], dim=-2)
        attn = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(head_dim), dim=-1)
        y = (attn @ v).transpose(1, 2).reshape(b, -1, dim) @ s[p + "attn.proj.weight"].T + s[p + "attn.proj.bias"]
        x = x + y * s[p + "ls1.gamma"]
        y = _layer_norm(x, s[p + "norm2.weight"], s[p + "norm2.bias"], eps)
        y = F.gelu(y @ s[p + "mlp.fc1.weight"].T + s[p + "mlp.fc1.bias"]) @ s[p + "mlp.fc2.weight"].T
        x = x + (y + s[p + "mlp.fc2.bias"]) * s[p + "ls2.gamma"]
        if i in layers:
            outs.append(_layer_norm(x, s["norm.weight"], s["norm.bias"], eps))
    return outs


def test_dinov3_official_state_dict_loads_strictly_and_matches_an_independent_forward(tmp_path, capsys):
    dim, depth, heads = OFFICIAL["small"]
    state = _official_state(official_dinov3_shapes(dim, depth, heads))
    path = tmp_path / "dinov3_vits16_pretrain_lvd1689m-08c60483.pth"
    torch.save(state, path)
    encoder = VisionTransformer("small", "dinov3")
    result = encoder.load_pretrained(str(path))
    assert result["missing"] == result["unexpected"] == result["mismatched"] == []
    assert result["ignored"] == ["mask_token"]
    assert "block 11" in capsys.readouterr().err
    image = torch.randn(1, 3, 32, 48, generator=torch.Generator().manual_seed(3))  # 2×3 patches + 5 prefix tokens
    with torch.no_grad():
        maps, cls = encoder.double().forward_features(image.double(), [5, 11])
    ref = _reference_dinov3(state, image, heads, [5, 11])
    for ours, theirs in zip(maps, ref, strict=True):
        assert torch.allclose(ours.flatten(2).transpose(1, 2), theirs[:, 5:], atol=1e-5, rtol=1e-5)
    assert torch.allclose(cls, ref[-1][:, 0], atol=1e-5, rtol=1e-5)


def test_loading_refuses_an_incomplete_or_foreign_checkpoint_with_a_full_report(tmp_path, capsys):
    dim, depth, _ = 192, 12, 3
    state = _official_state(official_dinov2_shapes(dim, depth))
    good = tmp_path / "good.pth"
    torch.save({f"module.{k}": v for k, v in state.items()}, good)
    encoder = VisionTransformer("tiny")  # DINOv2 by default
    encoder.load_pretrained(str(good))  # complete: loads
    cases = {
        "a block missing": {k: v for k, v in state.items() if not k.startswith("blocks.7.")},
        "no patch embedding": {k: v for k, v in state.items() if not k.startswith("patch_embed.")},
        "a patch embedding of another size": {**state, "patch_embed.proj.weight": torch.zeros(dim, 3, 16, 16)},
        "registers the encoder lacks": {**state, "register_tokens": torch.zeros(1, 4, dim)},
        "a DINOv3 file": _official_state(official_dinov3_shapes(dim, depth, 3)),
    }
    for case, broken in cases.items():
        path = tmp_path / "broken.pth"
        torch.save(broken, path)
        capsys.readouterr()
        with pytest.raises(ValueError, match="does not fit") as raised:
            encoder.load_pretrained(str(path))
        assert isinstance(raised.value, vit.PretrainedError)
        report = capsys.readouterr().err
        assert "INCOMPLETE" in report or "unexpected:" in report, case
    # the last (DINOv3) report names everything: the learned positions it lacks, its 16-px patches, and its
    # storage tokens, RoPE periods and 12 key-bias masks that a DINOv2 encoder has no place for
    assert "missing: pos_embed" in report and "mismatched: patch_embed.proj.weight" in report
    assert report.count("unexpected:") == 14


def _dinov2_interpolate_pos_encoding(pos_embed, rows, cols, offset=0.1, antialias=False):
    """dinov2/models/vision_transformer.py ``interpolate_pos_encoding`` (w0, h0 = token rows, cols), transcribed."""
    n = pos_embed.shape[1] - 1
    m = int(math.sqrt(n))
    if rows * cols == n and rows == cols:
        return pos_embed
    patch = pos_embed.float()[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
    kwargs = {"scale_factor": (float(rows + offset) / m, float(cols + offset) / m)} if offset else \
        {"size": (rows, cols)}
    patch = F.interpolate(patch, mode="bicubic", antialias=antialias, **kwargs)
    patch = patch.permute(0, 2, 3, 1).view(1, -1, pos_embed.shape[-1])
    return torch.cat((pos_embed[:, :1].float(), patch), dim=1)


@pytest.mark.parametrize("registers", [0, 4])
def test_dinov2_position_embedding_is_interpolated_as_dinov2_does(registers):
    torch.manual_seed(0)
    encoder = VisionTransformer("tiny", "dinov2", registers=registers) if registers else VisionTransformer("tiny")
    offset, antialias = (0.0, True) if registers else (0.1, False)  # dinov2/hub/backbones.py *_reg vs plain
    for rows, cols in ((37, 37), (30, 40), (24, 49), (52, 69), (3, 4)):
        got = encoder.interpolate_pos(rows, cols)
        want = _dinov2_interpolate_pos_encoding(encoder.pos_embed.detach(), rows, cols, offset, antialias)
        assert torch.allclose(got, want, atol=1e-7), (rows, cols)


def test_dinov2_registers_follow_the_cls_token():
    torch.manual_seed(0)
    encoder = VisionTransformer("tiny", "dinov2", registers=4)
    tokens, _ = encoder.tokens(torch.randn(1, 3, 28, 42))
    assert tokens.shape == (1, 1 + 4 + 6, 192)
    assert torch.equal(tokens[0, 1:5], encoder.register_tokens[0])


def test_unknown_size_or_family_names_the_choices():
    with pytest.raises(ValueError, match="tiny, small, base, large"):
        VisionTransformer("huge")
    with pytest.raises(ValueError, match="dinov2, dinov3"):
        VisionTransformer("tiny", "dinov1")
