import hashlib
import io
import tarfile
import zlib

import numpy as np
import pytest

from adapters import synthetic
from sharding.format import (
    ShardFormatError,
    decode_sample,
    encode_sample,
    iter_shard,
    sample_crc32,
    split_member_name,
)
from sharding.writer import ShardWriter

OPTIONS = {**synthetic.OPTIONS, "resolutions": ["64x48"], "frames_per_scene": 3}


def some_samples(n_units=2):
    out = []
    for unit in synthetic.list_units("", OPTIONS)[:n_units]:
        out.extend(synthetic.read_unit("", unit, OPTIONS))
    return out


def as_fields(members):
    return {split_member_name(name)[1]: data for name, data in members}


def test_encode_decode_round_trip_float32_png_is_exact():
    s = some_samples(1)[0]
    back, meta = decode_sample(as_fields(encode_sample(s, rgb_format="png", depth_precision="float32")))
    assert np.array_equal(back.rgb, s.rgb) and np.array_equal(back.depth, s.depth, equal_nan=True)
    assert np.array_equal(back.intrinsics, s.intrinsics) and np.array_equal(back.cam_to_world, s.cam_to_world)
    assert np.array_equal(back.gravity, s.gravity)
    assert (back.key, back.label_type, back.metric, back.scene, back.domain) == (
        s.key, s.label_type, s.metric, s.scene, s.domain)
    assert meta["width"] == 64 and meta["height"] == 48 and meta["lineage"] == s.lineage


def test_decode_sample_takes_views_of_a_buffer_as_it_takes_bytes():
    s = some_samples(1)[0]
    fields = as_fields(encode_sample(s))
    views = {ext: memoryview(b"pad" + data + b"pad")[3:-3] for ext, data in fields.items()}
    (from_bytes, meta), (from_views, meta_of_views) = decode_sample(fields), decode_sample(views)
    assert np.array_equal(from_views.rgb, from_bytes.rgb) and meta_of_views == meta
    assert np.array_equal(from_views.depth, from_bytes.depth, equal_nan=True)


def test_sample_crc32_is_zlibs_crc32():
    # the CRC-32 of zlib (ISO-HDLC) has the check value 0xCBF43926 for b"123456789" (the CRC catalogue's "check")
    assert sample_crc32(b"123456789") == 0xCBF43926
    data = np.random.default_rng(0).bytes(300_001)
    for piece in (b"", data, memoryview(data)[7:200_003]):
        assert sample_crc32(piece) == zlib.crc32(piece)


def test_member_names_split_into_key_and_extension():
    assert split_member_name("synthetic/room_0000/cam0/000001.depth.exr") == (
        "synthetic/room_0000/cam0/000001", "depth.exr")


def test_unknown_extension_is_an_error_naming_shard_and_key():
    s = some_samples(1)[0]
    fields = as_fields(encode_sample(s))
    fields["depth.pyd"] = b"\x80\x04"
    with pytest.raises(ShardFormatError, match=r"x\.tar: k/1: unknown member extension.*depth\.pyd"):
        decode_sample(fields, shard="x.tar", key="k/1")


def test_writer_splits_by_byte_target_and_is_deterministic(tmp_path):
    samples = some_samples(2)
    sizes = [sum(len(d) for _, d in encode_sample(s)) for s in samples]
    digests = []
    for attempt in ("a", "b"):
        directory = tmp_path / attempt
        directory.mkdir()
        writer = ShardWriter(str(directory), "synthetic", 3, max_bytes=int(sum(sizes[:2]) + 4000))
        for s in samples:
            writer.write(encode_sample(s), source=s.source, hfov_deg=60.0)
        records = writer.close()
        digests.append([(r.name, r.sha256) for r in records])
        assert len(records) >= 3 and sum(r.count for r in records) == len(samples)
        assert sorted(p.name for p in directory.iterdir()) == [r.name for r in records]  # nothing .tmp left
        for r in records:
            import hashlib

            data = (directory / r.name).read_bytes()
            assert hashlib.sha256(data).hexdigest() == r.sha256 and len(data) == r.bytes
            assert r.name.startswith("synthetic-00003-")
        keys = [x.key for r in records for x, _ in iter_shard(str(directory / r.name))]
        assert keys == [s.key for s in samples]
    assert digests[0] == digests[1]


def test_writer_returns_each_samples_span_and_its_crc32(tmp_path):
    writer = ShardWriter(str(tmp_path), "synthetic", 0, max_bytes=10**9)
    spans = [writer.write(encode_sample(s), source=s.source, hfov_deg=50.0) for s in some_samples(3)]
    (record,) = writer.close()
    data = (tmp_path / record.name).read_bytes()
    with tarfile.open(tmp_path / record.name) as tar:  # the stdlib reader agrees on where each sample starts
        starts = [i.offset for i in tar.getmembers() if i.name.endswith(".rgb.jpg")]
    assert [offset for _, offset, _, _ in spans] == starts
    for name, offset, size, crc in spans:
        assert name == record.name and zlib.crc32(data[offset:offset + size]) == crc
    assert spans[-1][1] + spans[-1][2] + 1024 <= len(data)  # the end-of-archive blocks follow the last sample


def test_tar_members_are_plain_and_reproducible(tmp_path):
    writer = ShardWriter(str(tmp_path), "synthetic", 0, max_bytes=10**9)
    s = some_samples(1)[0]
    writer.write(encode_sample(s), source=s.source, hfov_deg=50.0)
    (record,) = writer.close()
    with tarfile.open(tmp_path / record.name) as tar:
        infos = tar.getmembers()
    assert [i.name for i in infos] == [f"{s.key}.rgb.jpg", f"{s.key}.depth.exr", f"{s.key}.meta.json"]
    assert all(i.mtime == 0 and i.uid == 0 and i.uname == "" and i.mode == 0o644 for i in infos)


def test_truncated_shard_is_reported_not_hung(tmp_path):
    writer = ShardWriter(str(tmp_path), "synthetic", 0, max_bytes=10**9)
    for s in some_samples(1):
        writer.write(encode_sample(s), source=s.source, hfov_deg=50.0)
    (record,) = writer.close()
    data = (tmp_path / record.name).read_bytes()
    cut = tmp_path / "cut.tar"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ShardFormatError, match="cut.tar"):
        list(iter_shard(str(cut)))


def test_abort_keeps_published_parts_and_removes_the_one_in_progress(tmp_path):
    samples = some_samples(1)
    writer = ShardWriter(str(tmp_path), "synthetic", 0, max_bytes=1)  # one sample per part
    for s in samples:
        writer.write(encode_sample(s), source=s.source, hfov_deg=50.0)
    writer.abort()
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [r.name for r in writer.records] and len(names) == len(samples) - 1
    for name in names:
        assert len(list(iter_shard(str(tmp_path / name)))) == 1


# ------------------------------------------------------------------------------------------------------------------
# The writer builds tar headers and the archive's end itself; the judge is Python's tarfile, which it used to call.

def _tarfile_header(name: str, size: int) -> bytes:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = size, 0, 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")


@pytest.mark.parametrize("name", ["a", "synthetic/room_0000/cam0/000000.rgb.jpg", "x" * 99, "x" * 100, "x" * 101,
                                  "y" * 300, "é/1.rgb.jpg", "bad\udcff.meta.json", "~ !\x7f"])
@pytest.mark.parametrize("size", [0, 1, 511, 512, 513, 123_456_789, 8 ** 11 - 1, 8 ** 11, 2 ** 40])
def test_member_headers_are_tarfiles_own_bytes(name, size):
    from sharding.writer import member_header

    assert member_header(name, size) == _tarfile_header(name, size)


def test_a_shard_is_what_tarfile_writes_for_the_same_members(tmp_path):
    """Whole shards, byte for byte, against tarfile's PAX stream writer, at sizes that end on and around its
    10 KiB records (its closing zeros pad to a whole record)."""
    rng = np.random.default_rng(0)
    for count in (1, 2, 3, 17):
        members = [[(f"k/{i:03d}.{ext}", rng.integers(0, 256, int(rng.integers(0, 3000)), np.uint8).tobytes())
                    for ext in ("rgb.jpg", "depth.exr", "meta.json")] for i in range(count)]
        (tmp_path / str(count)).mkdir()
        writer = ShardWriter(str(tmp_path / str(count)), "s", 0, max_bytes=10**9)
        for sample in members:
            writer.write(sample, source="s", hfov_deg=60.0)
        record = writer.close()[0]
        expected = io.BytesIO()
        with tarfile.open(fileobj=expected, mode="w|", format=tarfile.PAX_FORMAT) as tar:
            for name, data in (member for sample in members for member in sample):
                info = tarfile.TarInfo(name)
                info.size, info.mtime, info.mode, info.uid, info.gid, info.uname, info.gname = (
                    len(data), 0, 0o644, 0, 0, "", "")
                tar.addfile(info, io.BytesIO(data))
        written = (tmp_path / str(count) / record.name).read_bytes()
        assert written == expected.getvalue()
        assert record.bytes == len(written) and len(written) % tarfile.RECORDSIZE == 0
        assert record.sha256 == hashlib.sha256(written).hexdigest()
