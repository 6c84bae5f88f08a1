"""Encoders and decoders of every stored field. Nothing here unpickles; every decoder checks what it reads.

- RGB: JPEG (quality given) or PNG, RGB channel order on both sides (OpenCV's BGR is converted here, once).
- Depth: OpenEXR with one channel ``Z``, ZIP compression (deflate level `ZIP_LEVEL` unless told), half float by
  default or float32 on request.
  NaN (unknown) and +inf (sky) are stored as themselves. A finite value that half cannot hold (above 65504)
  is an error, never a silent saturation to +inf (which would read back as sky).
- Meta: JSON, numpy-aware (arrays → nested lists, numpy scalars → numbers), keys sorted, so that the same
  sample always gives the same bytes.
"""

from __future__ import annotations

import io
import json
import math
import struct
from typing import Any

import numpy as np

HALF_MAX = 65504.0
DEPTH_PRECISIONS = ("half", "float32")
RGB_FORMATS = ("jpg", "png")
# The depth EXR's deflate level (libdeflate, 1–12; ``shard.depth_zip_level``). Level 4 is what the OpenEXR library
# writes, byte for byte; level 1 encodes in about 0.7× its time for 2 % more bytes on sensor depth (NYUv2,
# Taskonomy) and 18 % on smooth synthetic renders (bench/depth_codecs.py).
ZIP_LEVEL = 1


class CodecError(ValueError):
    """A field could not be encoded or decoded; the message says which and why."""


# ---------------------------------------------------------------------------------------------------- rgb


def encode_rgb(rgb: np.ndarray, fmt: str = "jpg", quality: int = 95) -> bytes:
    """uint8 H×W×3 RGB → JPEG or PNG bytes."""
    import cv2

    if fmt not in RGB_FORMATS:
        raise CodecError(f"rgb format {fmt!r} is not one of {', '.join(RGB_FORMATS)}")
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise CodecError(f"rgb must be uint8 H×W×3, got {rgb.dtype} {rgb.shape}")
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode("." + fmt, bgr, params)
    if not ok:
        raise CodecError(f"OpenCV could not encode a {rgb.shape} image as {fmt}")
    return buf.tobytes()


def decode_rgb(data: bytes) -> np.ndarray:
    """JPEG or PNG bytes → uint8 H×W×3 RGB. Grey images are expanded; alpha is dropped."""
    import cv2

    rgb_flag = getattr(cv2, "IMREAD_COLOR_RGB", None)  # OpenCV ≥ 4.11 decodes straight to RGB (same pixels)
    arr = _imdecode(data, cv2.IMREAD_COLOR if rgb_flag is None else rgb_flag)
    if arr is None:
        raise CodecError(f"not a decodable JPEG/PNG image ({len(data)} bytes)")
    return arr if rgb_flag is not None else cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def _imdecode(data: bytes, flags: int) -> np.ndarray | None:
    """``cv2.imdecode``, its refusals as `CodecError`: OpenCV raises (rather than returning None) for a header
    that claims more than ``CV_IO_MAX_IMAGE_PIXELS`` (2³⁰) pixels, which a 60-byte PNG can."""
    import cv2

    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:
        raise CodecError(f"not a decodable image ({len(data)} bytes): {str(exc).strip().splitlines()[-1]}") from exc


def read_image_file(path: str) -> np.ndarray:
    """Read an image file as it is stored (any bit depth, channels), without conversion; RGB order if colour."""
    import cv2

    with open(path, "rb") as f:
        data = f.read()
    try:
        arr = _imdecode(data, cv2.IMREAD_UNCHANGED)
    except CodecError as exc:
        raise CodecError(f"{path}: {exc}") from exc
    if arr is None:
        raise CodecError(f"{path}: not a decodable image ({len(data)} bytes)")
    if arr.ndim == 3 and arr.shape[2] >= 3:
        arr = np.ascontiguousarray(arr[..., 2::-1])
    return arr


# -------------------------------------------------------------------------------------------------- depth


def encode_depth_exr(depth: np.ndarray, precision: str = "half", channel: str = "Z",
                     level: int = ZIP_LEVEL, extremes: tuple[float, float] | None = None) -> bytes:
    """H×W depth → single-channel OpenEXR bytes (``Z`` unless told, ZIP at deflate ``level``). NaN and +inf are
    kept exactly. ``extremes``: the map's smallest and largest value, NaN ignored, when the caller has them
    (`curate.sample.DepthCensus` ``low``, ``high``), so the half-range check need not take them again.

    Written by `write_zip_exr`, not by the OpenEXR library's writer (the same libdeflate, at level 4, behind a
    binding that costs about a millisecond a 640×480 frame): any OpenEXR reader reads it, to the same pixel bits.
    At level 4 the file is the library's, byte for byte."""
    if precision not in DEPTH_PRECISIONS:
        raise CodecError(f"depth precision {precision!r} is not one of {', '.join(DEPTH_PRECISIONS)}")
    if depth.ndim != 2 or not depth.size:
        raise CodecError(f"depth must be a non-empty H×W array, got shape {depth.shape}")
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    if precision == "half":
        _check_half_range(depth, extremes)
        return write_zip_exr(to_half(depth), channel, level)
    return write_zip_exr(depth, channel, level)


# OpenEXR's pixel types and the file's fixed numbers (openexr.com/en/latest/OpenEXRFileLayout.html; the values
# are AcademySoftwareFoundation/openexr src/lib/OpenEXRCore/openexr_attr.h, `exr_pixel_type_t` and
# `exr_compression_t`; 16 scanlines per ZIP chunk: compression.c `exr_compression_lines_per_chunk`).
_EXR_MAGIC_AND_VERSION = b"\x76\x2f\x31\x01" + b"\x02\x00\x00\x00"  # 20000630, version 2, single-part scanline
_EXR_PIXEL_TYPES = {np.dtype(np.float16): 1, np.dtype(np.float32): 2}
_EXR_ZIP, _ZIP_LINES = 3, 16


def _attribute(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def _exr_header(width: int, height: int, channel: str, pixel_type: int) -> bytes:
    """The attributes the OpenEXR library writes for a scanline image, in its order (sorted by name)."""
    if not channel.isascii() or not channel.isprintable() or not 0 < len(channel) <= 31:
        raise CodecError(f"EXR channel name {channel!r} must be 1–31 printable ASCII characters")
    window = struct.pack("<4i", 0, 0, width - 1, height - 1)
    channels = channel.encode() + b"\0" + struct.pack("<iB3xii", pixel_type, 0, 1, 1) + b"\0"
    return b"".join((
        _attribute("channels", "chlist", channels),
        _attribute("compression", "compression", bytes([_EXR_ZIP])),
        _attribute("dataWindow", "box2i", window),
        _attribute("displayWindow", "box2i", window),
        _attribute("lineOrder", "lineOrder", b"\0"),  # increasing y
        _attribute("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
        _attribute("screenWindowCenter", "v2f", struct.pack("<2f", 0.0, 0.0)),
        _attribute("screenWindowWidth", "float", struct.pack("<f", 1.0)),
        _attribute("type", "string", b"scanlineimage"),
    )) + b"\0"


def zip_predict(chunks: np.ndarray) -> np.ndarray:
    """OpenEXR's ZIP pre-pass on each row of a (chunks × bytes) uint8 array whose rows have an even length: the
    even bytes, then the odd ones, then each byte minus its predecessor plus 128 (mod 256), the first kept. It is
    ``internal_zip_deconstruct_bytes`` in AcademySoftwareFoundation/openexr src/lib/OpenEXRCore/internal_zip.c.
    The even and odd bytes are the low and high bytes of little-endian 16-bit words (2.4× a strided copy)."""
    half = chunks.shape[1] // 2
    words = chunks.view("<u2")
    reordered = np.empty_like(chunks)
    np.copyto(reordered[:, :half], words, casting="unsafe")  # the low byte
    np.right_shift(words, 8, out=reordered[:, half:], casting="unsafe")
    predicted = np.empty_like(chunks)
    predicted[:, 0] = reordered[:, 0]
    np.subtract(reordered[:, 1:], reordered[:, :-1], out=predicted[:, 1:])
    predicted[:, 1:] += np.uint8(128)
    return predicted


def write_zip_exr(pixels: np.ndarray, channel: str = "Z", level: int = ZIP_LEVEL) -> bytes:
    """A single-channel half or float32 H×W image as a ZIP-compressed scanline OpenEXR file.

    Each chunk of 16 lines is `zip_predict`-ed and deflated into zlib's format; a chunk that deflate would not
    shrink is stored as it is, as the OpenEXR library does (`apply_zip_impl`, internal_zip.c), and its readers
    take a chunk whose size equals the raw size as uncompressed. The offset table points at each chunk (y,
    size, data). Deflate is libdeflate's (the `deflate` package), the library OpenEXR itself links: its output
    is a function of the input and the level alone. (ISA-L, 2.3× faster, was tried and dropped: in about one
    sample in a thousand it deflated the same chunk to other bytes, and shards must be byte-identical.)"""
    import deflate

    pixel_type = _EXR_PIXEL_TYPES.get(pixels.dtype)
    if pixel_type is None or pixels.ndim != 2 or not pixels.size:
        raise CodecError(f"EXR pixels must be a non-empty H×W half or float32 array, got {pixels.dtype} {pixels.shape}")
    height, width = pixels.shape
    lines = np.ascontiguousarray(pixels, dtype=pixels.dtype.newbyteorder("<")).view(np.uint8).reshape(height, -1)
    full = height // _ZIP_LINES
    blocks = [lines[:full * _ZIP_LINES].reshape(full, -1)] if full else []
    if height % _ZIP_LINES:
        blocks.append(lines[full * _ZIP_LINES:].reshape(1, -1))
    header = _EXR_MAGIC_AND_VERSION + _exr_header(width, height, channel, pixel_type)
    position = len(header) + 8 * (full + (height % _ZIP_LINES > 0))
    offsets, parts = [], []
    y = 0
    for block in blocks:
        for raw, predicted in zip(block, zip_predict(block), strict=True):
            data = deflate.zlib_compress(predicted, level)
            data = data if len(data) < len(raw) else raw.tobytes()
            offsets.append(position)
            parts += (struct.pack("<ii", y, len(data)), data)
            position += 8 + len(data)
            y += _ZIP_LINES
    return b"".join((header, np.asarray(offsets, "<u8").tobytes(), *parts))


def to_half(values: np.ndarray) -> np.ndarray:
    """float32 → float16 with IEEE round-to-nearest-even (overflow to ±inf), the same bits as numpy's ``astype``
    for every number, ±0 and ±inf; a NaN stays a NaN (OpenCV quiets a signalling one, numpy keeps its payload's
    top bits). OpenCV converts with the CPU's F16C instructions, one thread: ~10× numpy's loop (0.1 vs 1.1 ms at
    640×480)."""
    import cv2

    values = np.ascontiguousarray(values, dtype=np.float32)
    return _convert_with_opencv(values, cv2.CV_16F, np.float16)


def from_half(values: np.ndarray) -> np.ndarray:
    """float16 → float32, exact (every half is a float32); NaN stays NaN. OpenCV, ~8× numpy's ``astype``."""
    import cv2

    values = np.ascontiguousarray(values, dtype=np.float16)
    return _convert_with_opencv(values, cv2.CV_32F, np.float32)


def _convert_with_opencv(values: np.ndarray, cv_type: int, dtype: type) -> np.ndarray:
    """``values.astype(dtype)`` through OpenCV, as one single-channel 2-D matrix of the same shape. Tiny arrays go
    through numpy: OpenCV takes an array of at most 4 elements beside a scalar for a 4-vector (a 1×1 map came
    back 4×1)."""
    import cv2

    if values.size <= 64:
        return values.astype(dtype)
    matrix = values.reshape(1, -1) if values.ndim != 2 else values
    return cv2.multiply(matrix, 1.0, dtype=cv_type).reshape(values.shape)


def _check_half_range(depth: np.ndarray, extremes: tuple[float, float] | None = None) -> None:
    """`CodecError` if a finite value's magnitude exceeds `HALF_MAX`. The NaN-ignoring extremes (given, or two
    reductions, a fifth of a compare-and-count pass each) settle it for most maps; with sky (+inf) present, or
    beyond the range, it counts."""
    if extremes is None:
        flat = depth.reshape(-1)
        extremes = (np.fmin.reduce(flat), np.fmax.reduce(flat))
    low, high = extremes
    if -HALF_MAX <= low and high <= HALF_MAX:
        return
    outside = np.count_nonzero(depth > HALF_MAX) + (np.count_nonzero(depth < -HALF_MAX) if low < -HALF_MAX else 0)
    if outside and outside > np.count_nonzero(np.isinf(depth)):
        finite = np.isfinite(depth)
        largest = max(np.max(depth, where=finite, initial=0.0), -np.min(depth, where=finite, initial=0.0))
        raise CodecError(
            f"depth value {float(largest):g} exceeds half float's maximum {HALF_MAX:g}; "
            "store it as float32 (--set shard.depth_precision=float32) or clip it to the source's range"
        )


def decode_depth_exr(data: bytes | str, channel: str | None = None) -> np.ndarray:
    """OpenEXR bytes (or a file path) → float32 H×W: ``channel``, else ``Z``, ``Y`` or ``R``, else the only one."""
    import OpenEXR

    try:
        source = data if isinstance(data, str) else io.BytesIO(data)
        channels = OpenEXR.File(source, separate_channels=True).channels()
    except Exception as exc:  # OpenEXR raises bare RuntimeErrors
        raise CodecError(f"not a readable OpenEXR file: {exc}") from exc
    name = channel or next((c for c in ("Z", "Y", "R") if c in channels), None)
    if name is None:
        if len(channels) != 1:
            raise CodecError(f"EXR has channels {sorted(channels)}; say which one holds depth")
        name = next(iter(channels))
    if name not in channels:
        raise CodecError(f"EXR has no channel {name!r} (has {sorted(channels)})")
    pixels = channels[name].pixels
    if pixels.ndim != 2:
        raise CodecError(f"EXR channel {name!r} has shape {pixels.shape}, expected H×W")
    if pixels.dtype == np.float16:
        return from_half(pixels)
    return pixels.astype(np.float32, copy=False)  # a float32 channel is returned as read, not copied


# ---------------------------------------------------------------------------------------- MoGe depth PNGs


def png_text(data: bytes) -> dict[str, str]:
    """The tEXt chunks of a PNG file (keyword → text)."""
    import struct

    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise CodecError("not a PNG file")
    texts, position = {}, 8
    while position + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[position:position + 8])
        body = data[position + 8: position + 8 + length]
        if kind == b"tEXt" and b"\0" in body:
            keyword, _, text = body.partition(b"\0")
            texts[keyword.decode("latin-1")] = text.decode("latin-1")
        if kind == b"IEND":
            break
        position += 12 + length
    return texts


def with_png_text(data: bytes, texts: dict[str, str]) -> bytes:
    """A PNG file with tEXt chunks added right after its header chunk."""
    import struct
    import zlib

    end_of_ihdr = 8 + 12 + struct.unpack(">I", data[8:12])[0]
    chunks = b""
    for keyword, text in texts.items():
        body = keyword.encode("latin-1") + b"\0" + str(text).encode("latin-1")
        chunks += struct.pack(">I", len(body)) + b"tEXt" + body + struct.pack(">I", zlib.crc32(b"tEXt" + body))
    return data[:end_of_ihdr] + chunks + data[end_of_ihdr:]


def encode_depth_moge(depth: np.ndarray) -> bytes:
    """MoGe's 16-bit log depth PNG: 0 = unknown, 65535 = +inf, 1…65534 log-spaced between near and far (tEXt)."""
    import cv2

    finite = depth[np.isfinite(depth) & (depth > 0)]
    near = max(float(finite.min()) if finite.size else 1.0, 1e-5)
    far = max(1.1 * near, min(float(finite.max()) if finite.size else 1.0, near * 1e5))
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.log(np.clip(depth, near, far) / near) / math.log(far / near)
    codes = np.where(np.isfinite(depth) & (depth > 0), 1 + np.round(np.clip(t, 0, 1) * 65533), 0)
    codes = np.where(np.isposinf(depth), 65535, codes).astype(np.uint16)
    ok, buf = cv2.imencode(".png", codes)
    if not ok:
        raise CodecError("could not encode the depth PNG")
    return with_png_text(buf.tobytes(), {"near": repr(near), "far": repr(far)})


def decode_depth_moge(data: bytes) -> np.ndarray:
    """MoGe's log depth PNG → float32 depth (NaN unknown, +inf sky), in the units it was written in."""
    import cv2

    texts = png_text(data)
    if "near" not in texts or "far" not in texts:
        raise CodecError("depth PNG has no near/far text chunks (not MoGe's log encoding)")
    codes = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if codes is None or codes.dtype != np.uint16 or codes.ndim != 2:
        raise CodecError("MoGe depth must be a single-channel 16-bit PNG")
    near, far = float(texts["near"]), float(texts["far"])
    t = (codes.astype(np.float64) - 1) / 65533
    depth = (near ** (1 - t) * far ** t).astype(np.float32)
    depth[codes == 0] = np.nan
    depth[codes == 65535] = np.inf
    return depth


# --------------------------------------------------------------------------------------------------- meta


def _to_json(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def encode_json(obj: Any) -> bytes:
    """A JSON document with sorted keys and numpy arrays/scalars as plain lists/numbers (UTF-8)."""
    return json.dumps(obj, default=_to_json, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()


def decode_json(data: bytes) -> Any:
    """JSON bytes → Python objects (dicts, lists, numbers, strings; NaN/Infinity accepted)."""
    try:
        return json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CodecError(f"not valid JSON: {exc}") from exc
    except RecursionError as exc:  # "[[[[…": the parser recurses per level
        raise CodecError("JSON nested too deeply to read") from exc


def load_npy(path: str) -> np.ndarray:
    """Read a ``.npy`` array without ever unpickling (object arrays are refused)."""
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise CodecError(f"{path}: refused to load (pickled or not a plain .npy array): {exc}") from exc
