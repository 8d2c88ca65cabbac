"""Append-only episode files: framed, checksummed records, flushed on a bounded interval.

Frame (little-endian)::

    magic  2 bytes  b"\\xa5R"
    kind   1 byte   HEADER=1, SAMPLE=2, EVENT=3, GAP=4, RECOVERY=5, FOOTER=6
    length 4 bytes  payload length (uint32)
    crc    4 bytes  CRC-32 of kind byte + payload
    payload         msgpack map (SAMPLE: the sample exactly as it came off the wire)

A reader stops at the first frame that is incomplete, has a wrong magic or a wrong checksum: a
torn last record (the process died inside ``write``) is detected and dropped, never misread.
Recovery truncates the file to its last good frame before appending again, so an episode file
is always a clean sequence of frames.

Durability: records are buffered and written to the file (the kernel's page cache) at least
every ``flush_interval`` seconds, which is what survives ``kill -9``; ``fsync=True`` also forces
them to disk on each flush (survives power loss, costs a disk round trip).
"""

from __future__ import annotations

import os
import struct
import time
import zlib
from dataclasses import dataclass, field

import msgpack

MAGIC = b"\xa5R"
HEADER, SAMPLE, EVENT, GAP, RECOVERY, FOOTER = 1, 2, 3, 4, 5, 6
KIND_NAMES = {HEADER: "header", SAMPLE: "sample", EVENT: "event", GAP: "gap", RECOVERY: "recovery", FOOTER: "footer"}
_HEAD = struct.Struct("<2sBII")
MAX_RECORD = 16 * 1024 * 1024


def frame(kind: int, payload: bytes) -> bytes:
    crc = zlib.crc32(payload, zlib.crc32(bytes([kind])))
    return _HEAD.pack(MAGIC, kind, len(payload), crc) + payload


class EpisodeWriter:
    """Buffered append-only writer. Not thread safe: one owner thread calls append and flush."""

    def __init__(self, filename: str, flush_interval: float = 0.005, fsync: bool = False):
        self.filename = filename
        self.fd = os.open(filename, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self.flush_interval = flush_interval
        self.fsync = fsync
        self._buf = bytearray()
        self._stamps: list[int] = []  # publish times (monotonic ns) of the samples in the buffer
        self.last_flush = time.monotonic()
        self.records = 0

    def append(self, kind: int, payload: bytes, stamp_ns: int | None = None) -> None:
        self._buf += frame(kind, payload)
        if stamp_ns is not None:
            self._stamps.append(stamp_ns)
        self.records += 1

    def append_map(self, kind: int, m: dict) -> None:
        self.append(kind, msgpack.packb(m, use_bin_type=True))

    @property
    def pending(self) -> bool:
        return bool(self._buf)

    def due(self, now: float) -> bool:
        return bool(self._buf) and now - self.last_flush >= self.flush_interval

    def flush(self) -> list[int]:
        """Write the buffer out; returns the publish stamps of the samples made durable."""
        if self._buf:
            view = memoryview(self._buf)
            written = 0
            try:
                while written < len(view):
                    written += os.write(self.fd, view[written:])
            finally:
                view.release()
                del self._buf[:written]  # on an error (disk full) the rest is kept for the next flush
            if self.fsync:
                os.fsync(self.fd)
        self.last_flush = time.monotonic()
        stamps, self._stamps = self._stamps, []
        return stamps

    def close(self, sync: bool = True) -> None:
        if self.fd is not None:
            self.flush()
            if sync:
                os.fsync(self.fd)
            os.close(self.fd)
            self.fd = None


@dataclass
class ReadResult:
    records: list = field(default_factory=list)  # [(kind, payload bytes)]
    good_bytes: int = 0  # length of the clean prefix
    torn_bytes: int = 0  # bytes after it (a torn or corrupt tail)
    problem: str = ""  # why reading stopped early, if it did


def read_records(filename: str) -> ReadResult:
    with open(filename, "rb") as f:
        return parse_records(f.read())


def parse_records(data: bytes) -> ReadResult:
    """The frames of an episode file's bytes, up to the first bad one."""
    res = ReadResult()
    off, n = 0, len(data)
    while off < n:
        if n - off < _HEAD.size:
            res.problem = f"incomplete frame header at byte {off}"
            break
        magic, kind, length, crc = _HEAD.unpack_from(data, off)
        if magic != MAGIC or kind not in KIND_NAMES or length > MAX_RECORD:
            res.problem = f"bad frame at byte {off}"
            break
        end = off + _HEAD.size + length
        if end > n:
            res.problem = f"incomplete record at byte {off} ({n - off} of {end - off} bytes)"
            break
        payload = data[off + _HEAD.size:end]
        if zlib.crc32(payload, zlib.crc32(bytes([kind]))) != crc:
            res.problem = f"checksum mismatch at byte {off}"
            break
        res.records.append((kind, payload))
        off = end
    res.good_bytes = off
    res.torn_bytes = n - off
    return res


def truncate_to(filename: str, good_bytes: int) -> None:
    with open(filename, "r+b") as f:
        f.truncate(good_bytes)
        f.flush()
        os.fsync(f.fileno())


def unpack(payload: bytes) -> dict:
    return msgpack.unpackb(payload, raw=False)
