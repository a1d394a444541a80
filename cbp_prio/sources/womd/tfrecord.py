"""TFRecord framing, read and written without TensorFlow, every CRC checked.

A TFRecord file is a sequence of records, each::

    uint64  length             (little endian)
    uint32  masked_crc32c(length bytes)
    byte    data[length]
    uint32  masked_crc32c(data)

with ``masked_crc(x) = ((crc >> 15 | crc << 17) + 0xa282ead8) mod 2**32`` of the CRC-32C
(Castagnoli) of ``x`` (`masked_crc32c`; the CRC itself comes from ``google-crc32c``).

`read_records` yields each record's bytes or, for a damaged one, a `RecordError` naming the file
and record index, so that a caller can choose to raise or skip. A damaged *data* CRC leaves the
framing intact and reading goes on at the next record; a damaged *length* (its CRC fails, or it
runs past the end of the file) loses the framing, and reading resynchronises on the next offset
whose 12 header bytes carry a matching length CRC.
"""

from __future__ import annotations

import mmap
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from cbp_prio.io_utils import open_atomic

_MASK_DELTA: Final = 0xA282EAD8
_HEADER: Final = struct.Struct("<QI")
_FOOTER: Final = struct.Struct("<I")
_MAX_RECORD_BYTES: Final = 1 << 31
"""Records larger than this are treated as a corrupt length (WOMD records are a few MB)."""


def masked_crc32c(data: bytes) -> int:
    """The TFRecord checksum of some bytes: CRC-32C, rotated right by 15 bits, plus a constant.

    Args:
        data: the bytes.

    Returns:
        The masked CRC as an unsigned 32-bit int.
    """
    import google_crc32c

    crc = int(google_crc32c.value(data))
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


@dataclass(frozen=True)
class RecordError:
    """A record that could not be read.

    Attributes:
        path: the file.
        index: the record's position in the file (0-based, counting damaged ones).
        offset: byte offset of its header.
        problem: what is wrong.
    """

    path: Path
    index: int
    offset: int
    problem: str

    def message(self) -> str:
        """``"<file>: record <index> (byte <offset>): <problem>"``."""
        return f"{self.path}: record {self.index} (byte {self.offset}): {self.problem}"


_Buffer = bytes | mmap.mmap


def _header_ok(buf: _Buffer, pos: int) -> int | None:
    """The record length at ``pos`` if its header's CRC matches and the record fits, else None."""
    if pos + _HEADER.size > len(buf):
        return None
    length, crc = _HEADER.unpack_from(buf, pos)
    if masked_crc32c(buf[pos : pos + 8]) != crc or length > _MAX_RECORD_BYTES:
        return None
    if pos + _HEADER.size + length + _FOOTER.size > len(buf):
        return None
    return int(length)


def _resync(buf: _Buffer, start: int) -> int:
    """The first offset >= ``start`` that holds a valid record header, or ``len(buf)``."""
    for pos in range(start, len(buf) - _HEADER.size + 1):
        if _header_ok(buf, pos) is not None:
            return pos
    return len(buf)


def read_records(path: str | os.PathLike[str]) -> Iterator[bytes | RecordError]:
    """The records of one TFRecord file, in order, with their CRCs checked.

    Args:
        path: the file (uncompressed TFRecord, as WOMD's ``scenario/`` folders hold).

    Yields:
        Each record's data, or a `RecordError` for a damaged one (then reading continues: at the
        next record for a bad data CRC, at the next valid header for a bad length).

    Raises:
        FileNotFoundError: the file does not exist.
    """
    p = Path(path)
    with open(p, "rb") as fh:
        if os.fstat(fh.fileno()).st_size == 0:
            return
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            yield from _records(p, buf)


def _records(p: Path, buf: _Buffer) -> Iterator[bytes | RecordError]:
    pos = 0
    index = 0
    while pos < len(buf):
        length = _header_ok(buf, pos)
        if length is None:
            if len(buf) - pos < _HEADER.size:
                problem = f"truncated header ({len(buf) - pos} trailing bytes)"
            else:
                declared = _HEADER.unpack_from(buf, pos)[0]
                problem = f"bad length header (declared {declared} bytes; CRC mismatch or past end of file)"
            yield RecordError(p, index, pos, problem)
            index += 1
            pos = _resync(buf, pos + 1)
            continue
        start = pos + _HEADER.size
        data = buf[start : start + length]
        (crc,) = _FOOTER.unpack_from(buf, start + length)
        if masked_crc32c(data) != crc:
            yield RecordError(p, index, pos, "data CRC mismatch")
        else:
            yield data
        index += 1
        pos = start + length + _FOOTER.size


def record_bytes(data: bytes) -> bytes:
    """One record in TFRecord framing.

    Args:
        data: the payload.

    Returns:
        Header, payload and footer.
    """
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", masked_crc32c(header)) + data + _FOOTER.pack(masked_crc32c(data))


def write_records(path: str | os.PathLike[str], records: Iterable[bytes]) -> Path:
    """Write payloads as a TFRecord file, atomically.

    Args:
        path: destination.
        records: the payloads, in order.

    Returns:
        The path written.
    """
    with open_atomic(path) as fh:
        for data in records:
            fh.write(record_bytes(data))
    return Path(path)
