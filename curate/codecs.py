"""Encoders and decoders of every stored field. Nothing here unpickles; every decoder checks what it reads.

- RGB: JPEG (quality given) or PNG, RGB channel order on both sides (OpenCV's BGR is converted here, once).
- Depth: OpenEXR with one channel ``Z``, ZIP compression, half float by default or float32 on request.
  NaN (unknown) and +inf (sky) are stored as themselves. A finite value that half cannot hold (above 65504)
  is an error, never a silent saturation to +inf (which would read back as sky).
- Meta: JSON, numpy-aware (arrays → nested lists, numpy scalars → numbers), keys sorted, so that the same
  sample always gives the same bytes.
"""

from __future__ import annotations

import io
import json
import math
from typing import Any

import numpy as np

HALF_MAX = 65504.0
DEPTH_PRECISIONS = ("half", "float32")
RGB_FORMATS = ("jpg", "png")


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
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR if rgb_flag is None else rgb_flag)
    if arr is None:
        raise CodecError(f"not a decodable JPEG/PNG image ({len(data)} bytes)")
    return arr if rgb_flag is not None else cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def read_image_file(path: str) -> np.ndarray:
    """Read an image file as it is stored (any bit depth, channels), without conversion; RGB order if colour."""
    import cv2

    with open(path, "rb") as f:
        data = f.read()
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise CodecError(f"{path}: not a decodable image ({len(data)} bytes)")
    if arr.ndim == 3 and arr.shape[2] >= 3:
        arr = np.ascontiguousarray(arr[..., 2::-1])
    return arr


# -------------------------------------------------------------------------------------------------- depth


def encode_depth_exr(depth: np.ndarray, precision: str = "half", channel: str = "Z") -> bytes:
    """H×W depth → single-channel OpenEXR bytes (``Z`` unless told, ZIP). NaN and +inf are kept exactly."""
    import OpenEXR

    if precision not in DEPTH_PRECISIONS:
        raise CodecError(f"depth precision {precision!r} is not one of {', '.join(DEPTH_PRECISIONS)}")
    if depth.ndim != 2:
        raise CodecError(f"depth must be H×W, got shape {depth.shape}")
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    if precision == "half":
        _check_half_range(depth)
        pixels = to_half(depth)
    else:
        pixels = depth
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    buf = io.BytesIO()
    OpenEXR.File(header, {channel: np.ascontiguousarray(pixels)}).write(buf)
    return buf.getvalue()


def to_half(values: np.ndarray) -> np.ndarray:
    """float32 → float16 with IEEE round-to-nearest-even (overflow to ±inf), the same bits as numpy's ``astype``
    for every number, ±0 and ±inf; a NaN stays a NaN (OpenCV quiets a signalling one, numpy keeps its payload's
    top bits). OpenCV converts with the CPU's F16C instructions, one thread: ~10× numpy's loop (0.1 vs 1.1 ms at
    640×480)."""
    import cv2

    values = np.ascontiguousarray(values, dtype=np.float32)
    return cv2.multiply(values, 1.0, dtype=cv2.CV_16F) if values.size else values.astype(np.float16)


def from_half(values: np.ndarray) -> np.ndarray:
    """float16 → float32, exact (every half is a float32); NaN stays NaN. OpenCV, ~8× numpy's ``astype``."""
    import cv2

    values = np.ascontiguousarray(values, dtype=np.float16)
    return cv2.multiply(values, 1.0, dtype=cv2.CV_32F) if values.size else values.astype(np.float32)


def _check_half_range(depth: np.ndarray) -> None:
    """`CodecError` if a finite value's magnitude exceeds `HALF_MAX` (three compare passes)."""
    outside = np.count_nonzero(depth > HALF_MAX) + np.count_nonzero(depth < -HALF_MAX)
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


def load_npy(path: str) -> np.ndarray:
    """Read a ``.npy`` array without ever unpickling (object arrays are refused)."""
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise CodecError(f"{path}: refused to load (pickled or not a plain .npy array): {exc}") from exc
