"""Writing a task's samples into tar shards of bounded size, each published by rename when complete.

Tar members are written deterministically (mtime 0, uid/gid 0, no user names, mode 0644, PAX headers), so the
same samples always give the same bytes: those Python's ``tarfile`` writes in ``PAX_FORMAT`` stream mode,
headers and the closing blocks alike, built here directly (`member_header`, `archive_end`): its stream copied
each shard's bytes over and over (it keeps a 10 KiB window by slicing off what it wrote), and building a
member's header through `TarInfo` cost more than hashing the member. A shard in progress is ``NAME.tar.tmp``;
only a finished shard has the ``.tar`` name, so a crash never leaves a truncated file that looks complete.
"""

from __future__ import annotations

import hashlib
import os
import tarfile
from collections import Counter
from dataclasses import dataclass, field

from sharding.format import sample_crc32, split_member_name
from sharding.index import focal_bin


def shard_name(source: str, task: int, part: int) -> str:
    return f"{source}-{task:05d}-{part:04d}.tar"


@dataclass
class ShardRecord:
    """What the index says of one published shard."""

    name: str
    count: int = 0
    bytes: int = 0
    sha256: str = ""
    sources: Counter = field(default_factory=Counter)
    focal_bins: Counter = field(default_factory=Counter)
    first_key: str = ""
    last_key: str = ""

    def to_dict(self) -> dict:
        return {
            "name": self.name, "count": self.count, "bytes": self.bytes, "sha256": self.sha256,
            "sources": dict(sorted(self.sources.items())), "focal_bins": dict(sorted(self.focal_bins.items())),
            "first_key": self.first_key, "last_key": self.last_key,
        }


class ShardWriter:
    """Appends samples (lists of members) to ``{source}-{task:05d}-{part:04d}.tar`` parts of ≤ ``max_bytes``.

    A part is closed before a sample would push it over the byte target (a single larger sample gets a part of
    its own). ``close()`` publishes the last part; ``records`` lists every published shard.
    """

    def __init__(self, directory: str, source: str, task: int, max_bytes: int) -> None:
        self.directory, self.source, self.task, self.max_bytes = directory, source, task, max_bytes
        self.records: list[ShardRecord] = []
        self._part = 0
        self._file = None
        self._offset = 0
        self._hash = hashlib.sha256()
        self._record: ShardRecord | None = None

    def write(self, members: list[tuple[str, bytes]], *, source: str, hfov_deg: float) -> tuple[str, int, int, int]:
        """Add one sample; returns (shard name, byte offset of its first header, bytes it spans, CRC-32 of those
        bytes).

        The offset and size let a reader fetch one sample without reading the shard from the start; the CRC-32
        (`sample_crc32`: zlib's CRC-32 of exactly the bytes ``[offset, offset + size)``, the sample's tar headers,
        payloads and padding) lets it check what it fetched."""
        blob = self._sample_blocks(members)
        if self._record is not None and self._record.count and self._record.bytes + len(blob) > self.max_bytes:
            self._publish()
        if self._record is None:
            self._open()
        start = self._offset
        self._append(blob)  # the same bytes TarFile.addfile writes, member by member
        record = self._record
        record.count += 1
        record.bytes += len(blob)
        record.sources[source] += 1
        record.focal_bins[focal_bin(hfov_deg)] += 1
        key = split_member_name(members[0][0])[0]
        record.first_key = record.first_key or key
        record.last_key = key
        return record.name, start, len(blob), sample_crc32(blob)

    @staticmethod
    def _sample_blocks(members: list[tuple[str, bytes]]) -> bytes:
        """The tar blocks of one sample's members: a header each (`member_header`), the payload, NUL padding to
        the 512-byte block."""
        parts = []
        for name, data in members:
            parts += [member_header(name, len(data)), data, tarfile.NUL * (-len(data) % tarfile.BLOCKSIZE)]
        return b"".join(parts)

    def _open(self) -> None:
        name = shard_name(self.source, self.task, self._part)
        self._record = ShardRecord(name)
        self._hash = hashlib.sha256()
        self._file = open(os.path.join(self.directory, name + ".tmp"), "wb")
        self._offset = 0

    def _append(self, data: bytes) -> None:
        self._file.write(data)
        self._hash.update(data)
        self._offset += len(data)

    def _publish(self) -> None:
        self._append(archive_end(self._offset))
        self._file.close()
        record = self._record
        final = os.path.join(self.directory, record.name)
        record.bytes = os.path.getsize(final + ".tmp")
        record.sha256 = self._hash.hexdigest()
        os.replace(final + ".tmp", final)
        self.records.append(record)
        self._record, self._file = None, None
        self._part += 1

    def close(self) -> list[ShardRecord]:
        if self._record is not None:
            self._publish()
        return self.records

    def abort(self) -> None:
        """Drop the part in progress (its temporary file), keeping what was published."""
        if self._file is not None:
            self._file.close()
            os.remove(os.path.join(self.directory, self._record.name + ".tmp"))
            self._record, self._file = None, None


# The fields of a ustar header after the name (tarfile.TarInfo._create_header): mode, uid, gid (octal, NUL
# ended), then size and mtime, the checksum, and the rest, for a regular file of mode 0644, uid/gid 0, mtime 0, no
# link, user or group names, device numbers or prefix.
_OWNER = b"0000644\0" + b"0000000\0" * 2
_AFTER_SIZE = b"00000000000\0"
_TAIL = b"0" + b"\0" * 100 + tarfile.POSIX_MAGIC + b"\0" * (32 + 32 + 8 + 8 + 155 + 12)
_FIXED_SUM = sum(_OWNER) + sum(_AFTER_SIZE) + sum(_TAIL) + 8 * ord(" ")  # the checksum counts its field as spaces


def member_header(name: str, size: int) -> bytes:
    """The header block(s) ``tarfile.TarInfo.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")`` gives a
    regular member ``name`` of ``size`` bytes, mode 0644, uid/gid 0, mtime 0, no user or group names: for an
    ASCII name of at most 100 characters and a size below 8 GiB a plain ustar block, packed here (the checksum
    is 256 plus the sum of the other bytes, as six octal digits, NUL, space); anything else (a longer or
    non-ASCII name, a larger size) needs a PAX extended header first, and gets tarfile's own."""
    if name.isascii() and len(name) <= 100 and 0 <= size < 8 ** 11:
        encoded = name.encode("ascii")
        size_field = b"%011o\0" % size
        checksum = _FIXED_SUM + sum(encoded) + sum(size_field)
        return b"".join((encoded, b"\0" * (100 - len(encoded)), _OWNER, size_field, _AFTER_SIZE,
                         b"%06o\0 " % checksum, _TAIL))
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = size, 0, 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")


def archive_end(offset: int) -> bytes:
    """What ``tarfile`` writes when it closes an archive of ``offset`` bytes: two zero blocks, then zeros up to a
    whole 20-block record (as ``tar -b20``)."""
    end = offset + 2 * tarfile.BLOCKSIZE
    return tarfile.NUL * (2 * tarfile.BLOCKSIZE + -end % tarfile.RECORDSIZE)
