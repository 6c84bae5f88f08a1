import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from curate import codecs
from tests.conftest import huge_png_header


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


# The OpenEXR library is the judge of the depth files: our writer (`write_zip_exr`) must give the file the library
# writes (openexr.com "OpenEXR File Layout"; AcademySoftwareFoundation/openexr src/lib/OpenEXRCore/internal_zip.c
# `internal_zip_deconstruct_bytes` and `apply_zip_impl`), and the library must read back every bit.
depth_bits = hnp.arrays(np.float32, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=40),
                        elements=st.floats(0, 6e4, width=32) | st.sampled_from([np.nan, np.inf, 0.0]))


def _library_exr(pixels: np.ndarray) -> bytes:
    import io

    import OpenEXR

    buf = io.BytesIO()
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"Z": pixels}).write(buf)
    return buf.getvalue()


def _library_read(data: bytes) -> np.ndarray:
    import io

    import OpenEXR

    f = OpenEXR.File(io.BytesIO(data), separate_channels=True)
    assert f.header()["compression"] == OpenEXR.ZIP_COMPRESSION
    return f.channels()["Z"].pixels


@settings(max_examples=60, deadline=None)
@given(depth_bits, st.sampled_from([np.float16, np.float32]))
def test_our_zip_exr_at_level_4_is_the_openexr_librarys_file_byte_for_byte(depth, dtype):
    pixels = depth.astype(dtype)
    assert codecs.write_zip_exr(pixels, level=4) == _library_exr(pixels)


def test_a_smooth_full_size_map_is_the_librarys_file_at_level_4_and_reads_back_at_every_level():
    rows = np.cumsum(np.random.default_rng(0).uniform(0, 0.05, (480, 640)), axis=1).astype(np.float32)
    rows[:40] = np.inf
    rows[100:110, 200:300] = np.nan
    for dtype in (np.float16, np.float32):
        pixels = rows.astype(dtype)
        assert codecs.write_zip_exr(pixels, level=4) == _library_exr(pixels)
        for level in (1, 6, 12):
            assert np.array_equal(_library_read(codecs.write_zip_exr(pixels, level=level)).view(np.uint8),
                                  pixels.view(np.uint8))


def test_chunks_that_deflate_cannot_shrink_are_stored_raw_and_read_back():
    import struct

    noise = np.random.default_rng(1).integers(0, 0x7BFF, (33, 50), dtype=np.uint16).view(np.float16)  # finite halves
    data = codecs.write_zip_exr(noise)
    start = data.index(b"scanlineimage") + len(b"scanlineimage") + 1  # the header's end, then the offset table
    offsets = struct.unpack("<3Q", data[start:start + 24])
    sizes = [struct.unpack("<ii", data[o:o + 8])[1] for o in offsets]
    assert sizes == [16 * 50 * 2, 16 * 50 * 2, 50 * 2]  # raw: the library takes "as large as raw" as uncompressed
    assert np.array_equal(_library_read(data).view(np.uint16), noise.view(np.uint16))


def test_depth_exr_level_is_a_size_speed_choice_with_the_same_decoded_values():
    depth = np.cumsum(np.random.default_rng(2).uniform(0, 0.05, (64, 96)), axis=1).astype(np.float32)
    blobs = {level: codecs.encode_depth_exr(depth, level=level) for level in (1, 4, 9)}
    assert len(blobs[9]) <= len(blobs[4]) <= len(blobs[1])
    assert all(np.array_equal(codecs.decode_depth_exr(b), codecs.from_half(codecs.to_half(depth)))
               for b in blobs.values())


@pytest.mark.parametrize("shape", [(1, 1), (1, 3), (2, 2), (4,), (3, 1, 1)])
def test_half_conversion_keeps_the_shape_of_tiny_arrays(shape):
    values = np.arange(1, 1 + int(np.prod(shape)), dtype=np.float32).reshape(shape)
    assert codecs.to_half(values).shape == shape and codecs.from_half(values.astype(np.float16)).shape == shape
    assert np.array_equal(codecs.to_half(values), values.astype(np.float16))


def test_json_nested_deeper_than_the_parser_recurses_is_a_codec_error():
    with pytest.raises(codecs.CodecError, match="nested too deeply"):
        codecs.decode_json(b"[" * 100_000)
    value = codecs.decode_json(b"[" * 50 + b"]" * 50)  # nesting a reader meets is read
    for _ in range(49):
        value = value[0]
    assert value == []


def test_an_image_header_claiming_billions_of_pixels_is_a_codec_error(tmp_path):
    data = huge_png_header(60_000, 60_000)  # 3.6e9 pixels: OpenCV raises rather than returning None
    with pytest.raises(codecs.CodecError, match="not a decodable image"):
        codecs.decode_rgb(data)
    path = tmp_path / "huge.png"
    path.write_bytes(data)
    with pytest.raises(codecs.CodecError, match="huge.png"):
        codecs.read_image_file(str(path))
