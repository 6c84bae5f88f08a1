"""The shard format, both directions. A shard is a plain WebDataset tar: one member per field, grouped by key.

Members of one sample, consecutive and in this order:

- ``KEY.rgb.jpg`` (or ``KEY.rgb.png`` when lossless is configured): RGB image.
- ``KEY.depth.exr``: planar depth, single channel ``Z``, half (default) or float32, ZIP; NaN = unknown,
  +inf = sky.
- ``KEY.meta.json``: every other schema field under its name (``intrinsics`` 3×3 in pixels, ``cam_to_world``
  4×4 or null, ``gravity`` or null, ``label_type``, ``metric``, ``source``, ``scene``, ``domain``, ``lineage``),
  plus ``width``, ``height``, ``key``, and whatever the run adds (filter ``scores``, sampling ``weight``).

Keys contain no dots, so WebDataset's "key = name up to the first dot of the basename" rule recovers them.
Readers decode only through `curate.codecs`: an unknown extension is an error, nothing is unpickled.
"""

from __future__ import annotations

import tarfile
from collections.abc import Iterator
from typing import IO, Any

import deflate
import numpy as np

from curate.codecs import (
    ZIP_LEVEL,
    decode_depth_exr,
    decode_json,
    decode_rgb,
    encode_depth_exr,
    encode_json,
    encode_rgb,
)
from curate.geometry import shrink_area
from curate.sample import Sample, depth_census

EXTENSIONS = ("rgb.jpg", "rgb.png", "depth.exr", "meta.json")
THUMB_EXTENSION = "thumb.jpg"  # the run's thumbnail tars (RUN/thumbs), for reports: one member per sample
THUMB_LONG_SIDE = 160
REQUIRED = ("depth.exr", "meta.json")


class ShardFormatError(ValueError):
    """A shard member or sample that does not follow the format; the message names the shard and key."""


def encode_sample(
    sample: Sample,
    *,
    rgb_format: str = "jpg",
    jpeg_quality: int = 95,
    depth_precision: str = "half",
    depth_zip_level: int = ZIP_LEVEL,
    extra_meta: dict[str, Any] | None = None,
) -> list[tuple[str, bytes]]:
    """(member name, bytes) of one sample, in the format's order."""
    meta = {
        "key": sample.key,
        "width": sample.width,
        "height": sample.height,
        "intrinsics": sample.intrinsics,
        "cam_to_world": sample.cam_to_world,
        "gravity": sample.gravity,
        "label_type": sample.label_type,
        "metric": bool(sample.metric),
        "source": sample.source,
        "scene": sample.scene,
        "domain": sample.domain,
        "lineage": sample.lineage,
        "depth_precision": depth_precision,
        **(extra_meta or {}),
    }
    census = depth_census(sample.depth)  # the spine's own, already taken: the half-range check reuses its extremes
    return [
        (f"{sample.key}.rgb.{rgb_format}", encode_rgb(sample.rgb, rgb_format, jpeg_quality)),
        (f"{sample.key}.depth.exr", encode_depth_exr(sample.depth, depth_precision, level=depth_zip_level,
                                                        extremes=(census.low, census.high))),
        (f"{sample.key}.meta.json", encode_json(meta)),
    ]


def _matrix(value: Any, shape: tuple[int, ...]) -> np.ndarray | None:
    if value is None:
        return None
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"expected shape {shape}, got {array.shape}")
    return array


def decode_sample(members: dict[str, bytes | memoryview], *, shard: str = "?", key: str = "?"
                  ) -> tuple[Sample, dict]:
    """Fields of one sample (extension → bytes, or a memoryview of them: `parse_members`' payloads need no copy)
    → (Sample, the whole meta dict)."""
    unknown = sorted(set(members) - set(EXTENSIONS))
    if unknown:
        raise ShardFormatError(f"{shard}: {key}: unknown member extension(s) {unknown}; allowed {EXTENSIONS}")
    missing = [ext for ext in REQUIRED if ext not in members]
    rgb_ext = "rgb.jpg" if "rgb.jpg" in members else "rgb.png"
    if rgb_ext not in members:
        missing.append("rgb.jpg|rgb.png")
    if missing:
        raise ShardFormatError(f"{shard}: {key}: missing member(s) {missing}")
    try:
        meta = decode_json(bytes(members["meta.json"]))
        sample = Sample(
            key=meta["key"],
            rgb=decode_rgb(members[rgb_ext]),
            depth=decode_depth_exr(members["depth.exr"]),
            intrinsics=_matrix(meta["intrinsics"], (3, 3)),
            label_type=meta["label_type"],
            metric=bool(meta["metric"]),
            source=meta["source"],
            scene=meta["scene"],
            domain=meta["domain"],
            cam_to_world=_matrix(meta.get("cam_to_world"), (4, 4)),
            gravity=_matrix(meta.get("gravity"), (3,)),
            lineage=meta.get("lineage", {}),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ShardFormatError(f"{shard}: {key}: cannot decode: {exc}") from exc
    if sample.key != key and key != "?":
        raise ShardFormatError(f"{shard}: member key {key!r} does not match meta key {sample.key!r}")
    return sample, meta


def sample_crc32(data: bytes | memoryview) -> int:
    """The ``crc32`` of a manifest row: zlib's CRC-32 (the same polynomial and values as ``zlib.crc32``) of a
    sample's bytes ``[offset, offset + size)``, computed by libdeflate (the `deflate` package, which the depth
    EXRs' ZIP chunks use already). Its carry-less-multiply CRC took 6 µs per 96 KB sample on a 2-core VM, against
    46 µs for ``zlib.crc32`` (zlib 1.2.13): the stream checks every sample it reads."""
    return deflate.crc32(data)


def split_member_name(name: str) -> tuple[str, str]:
    """``a/b/c.depth.exr`` → (``a/b/c``, ``depth.exr``): the key ends at the first dot of the basename."""
    directory, _, base = name.rpartition("/")
    stem, dot, ext = base.partition(".")
    if not dot:
        raise ShardFormatError(f"member {name!r} has no extension")
    return (f"{directory}/{stem}" if directory else stem), ext


def iter_shard_members(fileobj: IO[bytes], shard: str = "?") -> Iterator[tuple[str, dict[str, bytes]]]:
    """Stream a tar (never seeking) and yield (key, {extension: bytes}) for each run of members of one key."""
    current_key: str | None = None
    fields: dict[str, bytes] = {}
    try:
        with tarfile.open(fileobj=fileobj, mode="r|") as tar:
            for info in tar:
                if not info.isfile():
                    continue
                key, ext = split_member_name(info.name)
                if key != current_key and current_key is not None:
                    yield current_key, fields
                    fields = {}
                current_key = key
                if ext in fields:
                    raise ShardFormatError(f"{shard}: {key}: member {ext} appears twice")
                data = tar.extractfile(info)
                fields[ext] = data.read() if data is not None else b""
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise ShardFormatError(f"{shard}: truncated or corrupt tar after key {current_key!r}: {exc}") from exc
    if current_key is not None:
        yield current_key, fields


def encode_thumbnail(sample: Sample, long_side: int = THUMB_LONG_SIDE) -> list[tuple[str, bytes]]:
    """A small JPEG of the sample's image (long side ``long_side``, area-averaged), as the one member of a
    thumbnail tar."""
    small = shrink_area(sample.rgb, long_side)
    return [(f"{sample.key}.{THUMB_EXTENSION}", encode_rgb(small, "jpg", 85))]


def iter_thumbnails(path: str) -> Iterator[tuple[str, np.ndarray]]:
    """(key, RGB) of every thumbnail in a thumbnail tar."""
    with open(path, "rb") as f:
        for key, members in iter_shard_members(f, shard=path):
            if set(members) != {THUMB_EXTENSION}:
                raise ShardFormatError(f"{path}: {key}: expected only {THUMB_EXTENSION}, got {sorted(members)}")
            yield key, decode_rgb(members[THUMB_EXTENSION])


def parse_members(data: bytes | memoryview, shard: str = "?") -> Iterator[tuple[str, memoryview]]:
    """(name, payload) of the regular members in a run of raw tar blocks (ustar, with PAX or GNU long names),
    without copying payloads; stops at the end of the data or at an end-of-archive block."""
    view = memoryview(data)
    position, long_name = 0, None
    while position + 512 <= len(view):
        header = bytes(view[position:position + 512])
        if header == b"\0" * 512:
            return
        try:
            size = int(header[124:136].split(b"\0")[0].strip() or b"0", 8)
        except ValueError:
            raise ShardFormatError(f"{shard}: corrupt tar header at byte {position}") from None
        kind = header[156:157]
        body = view[position + 512: position + 512 + size]
        if len(body) != size:
            raise ShardFormatError(f"{shard}: truncated tar member at byte {position}")
        position += 512 + (size + 511) // 512 * 512
        if kind == b"x":  # PAX extended header: "LEN key=value\n" records
            for record in bytes(body).decode("utf-8").splitlines():
                key, _, value = record.partition(" ")[2].partition("=")
                if key == "path":
                    long_name = value
        elif kind == b"L":  # GNU long name
            long_name = bytes(body).rstrip(b"\0").decode("utf-8")
        elif kind in (b"0", b"\0"):
            name = long_name or _ustar_name(header)
            long_name = None
            yield name, body
        else:
            long_name = None


def _ustar_name(header: bytes) -> str:
    name = header[0:100].split(b"\0")[0].decode("utf-8")
    prefix = header[345:500].split(b"\0")[0].decode("utf-8") if header[257:262] == b"ustar" else ""
    return f"{prefix}/{name}" if prefix else name


def iter_shard(path: str) -> Iterator[tuple[Sample, dict]]:
    """Decoded (Sample, meta) of every sample in a shard file, in stored order."""
    with open(path, "rb") as f:
        for key, members in iter_shard_members(f, shard=path):
            yield decode_sample(members, shard=path, key=key)
