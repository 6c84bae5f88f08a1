import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from curate import codecs


def test_png_round_trip_is_exact_and_keeps_rgb_order():
    rgb = np.random.default_rng(0).integers(0, 256, (17, 23, 3), dtype=np.uint8)
    assert np.array_equal(codecs.decode_rgb(codecs.encode_rgb(rgb, "png")), rgb)


def test_jpeg_keeps_rgb_order():
    red = np.zeros((32, 32, 3), np.uint8)
    red[..., 0] = 250
    back = codecs.decode_rgb(codecs.encode_rgb(red, "jpg", 95)).astype(int)
    assert back[..., 0].min() > 240 and back[..., 1:].max() < 10
    import cv2  # an independent reader: OpenCV gives BGR, so red must be in its last channel

    bgr = cv2.imdecode(np.frombuffer(codecs.encode_rgb(red, "jpg"), np.uint8), cv2.IMREAD_COLOR)
    assert bgr[..., 2].min() > 240


def test_jpeg_is_deterministic():
    rgb = np.random.default_rng(0).integers(0, 256, (40, 30, 3), dtype=np.uint8)
    assert codecs.encode_rgb(rgb, "jpg", 95) == codecs.encode_rgb(rgb.copy(), "jpg", 95)


finite_depth = hnp.arrays(np.float32, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=24),
                          elements=st.floats(0, 3.0000000054977558e38, width=32))


@settings(max_examples=50)
@given(finite_depth)
def test_float32_exr_round_trip_is_exact(depth):
    back = codecs.decode_depth_exr(codecs.encode_depth_exr(depth, "float32"))
    assert back.dtype == np.float32 and np.array_equal(back, depth)


@pytest.mark.parametrize("precision", ["half", "float32"])
def test_nan_and_inf_survive_exactly(precision):
    depth = np.array([[np.nan, np.inf, 1.5], [0.0, np.nan, np.inf]], np.float32)
    back = codecs.decode_depth_exr(codecs.encode_depth_exr(depth, precision))
    assert np.array_equal(np.isnan(back), np.isnan(depth))
    assert np.array_equal(np.isposinf(back), np.isposinf(depth))
    assert back[0, 2] == 1.5 and back[1, 0] == 0.0


def test_half_relative_error_is_within_2_to_the_minus_11_from_1mm_to_60km():
    depth = np.geomspace(1e-3, 6e4, 200_000).astype(np.float32).reshape(400, 500)
    back = codecs.decode_depth_exr(codecs.encode_depth_exr(depth, "half"))
    relative = np.abs(back.astype(np.float64) - depth) / depth
    assert relative.max() <= 2.0**-11


def test_half_refuses_values_it_cannot_hold():
    depth = np.array([[1.0, 70000.0]], np.float32)
    with pytest.raises(codecs.CodecError, match="65504"):
        codecs.encode_depth_exr(depth, "half")
    assert codecs.decode_depth_exr(codecs.encode_depth_exr(depth, "float32"))[0, 1] == 70000.0


def test_exr_is_one_z_channel_zip_compressed():
    import io

    import OpenEXR

    data = codecs.encode_depth_exr(np.ones((3, 4), np.float32))
    f = OpenEXR.File(io.BytesIO(data), separate_channels=True)
    assert list(f.channels()) == ["Z"]
    assert f.header()["compression"] == OpenEXR.ZIP_COMPRESSION


def test_garbage_is_a_clear_error():
    with pytest.raises(codecs.CodecError, match="OpenEXR"):
        codecs.decode_depth_exr(b"not an exr")
    with pytest.raises(codecs.CodecError, match="JPEG/PNG"):
        codecs.decode_rgb(b"not an image")
    with pytest.raises(codecs.CodecError, match="precision"):
        codecs.encode_depth_exr(np.ones((2, 2), np.float32), "float16")


def test_json_is_numpy_aware_sorted_and_deterministic():
    obj = {"b": np.eye(2), "a": np.float32(1.5), "c": [np.int64(3)], "d": None}
    data = codecs.encode_json(obj)
    assert data == b'{"a":1.5,"b":[[1.0,0.0],[0.0,1.0]],"c":[3],"d":null}'
    assert codecs.decode_json(data)["b"] == [[1.0, 0.0], [0.0, 1.0]]


def test_npy_with_objects_is_refused_not_unpickled(tmp_path):
    path = tmp_path / "evil.npy"
    np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(codecs.CodecError, match="refused"):
        codecs.load_npy(str(path))
    np.save(tmp_path / "ok.npy", np.ones(3))
    assert codecs.load_npy(str(tmp_path / "ok.npy")).sum() == 3


def test_half_conversion_gives_numpys_bits_for_every_number_and_reads_back_every_half_exactly():
    """`to_half` (OpenCV) must store what ``astype(np.float16)`` stored before it, bit for bit: random float32 over
    the whole half range and beyond (subnormals, overflow to ±inf, rounding ties), ±0, ±inf; NaN stays NaN."""
    rng = np.random.default_rng(7)
    values = (rng.standard_normal(1 << 20) * 10.0 ** rng.integers(-9, 6, 1 << 20)).astype(np.float32)
    halves = np.arange(0x7C00, dtype=np.uint16).view(np.float16).astype(np.float64)  # every finite half ≥ 0
    midpoints = ((halves[:-1] + halves[1:]) / 2).astype(np.float32)  # exact: the ties, rounded to even
    ties = np.concatenate([midpoints, np.nextafter(midpoints, np.float32(0)), np.nextafter(midpoints, np.inf)])
    ties = np.concatenate([ties, -ties])
    specials = np.array([0.0, -0.0, np.inf, -np.inf, 65504, 65519.99, 65520, -65520, 2.0 ** -24, 2.0 ** -25,
                         2.0 ** -25 * 1.0001, 6.1e-5], np.float32)
    numbers = np.concatenate([values, ties, specials]).astype(np.float32).reshape(1, -1)
    with np.errstate(over="ignore"):
        assert np.array_equal(codecs.to_half(numbers).view(np.uint16), numbers.astype(np.float16).view(np.uint16))
    assert np.isnan(codecs.to_half(np.full((2, 3), np.nan, np.float32))).all()
    every_half = np.arange(1 << 16, dtype=np.uint16).view(np.float16).reshape(256, 256)
    back = codecs.from_half(every_half)
    assert back.dtype == np.float32
    assert np.array_equal(back, every_half.astype(np.float32), equal_nan=True)
