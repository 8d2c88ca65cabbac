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

Descriptors: a writer does not hold its file open. The writers of a process share one
:class:`FilePool` of at most ``FilePool.limit`` descriptors, the least recently written closed
first, so a thousand open episodes (a flood of started ones) cost 32 descriptors, not a thousand
(a recorder at EMFILE also took zenoh down with it: issue 23). Files are opened with
``O_NOFOLLOW``: a symlink planted in the store is refused, never written through.

The episode folder's other file, ``summary.json`` (what the recorder says of the episode), is
read and written here too (``read_summary``, ``write_summary``).
"""

from __future__ import annotations

import errno
import json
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


OPEN_FLAGS = os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)


class FilePool:
    """The descriptors of a process's episode writers: at most ``limit`` open, the least recently
    used closed to make room. One owner thread (the recorder's writer), like the writers."""

    def __init__(self, limit: int = 32):
        import collections
        self.limit = limit
        self._open: collections.OrderedDict = collections.OrderedDict()  # writer -> None, LRU first

    def fd(self, w: "EpisodeWriter") -> int:
        if w.fd is not None:
            self._open.move_to_end(w, last=True) if w in self._open else None
            return w.fd
        while len(self._open) >= self.limit:
            self._evict()
        try:
            fd = os.open(w.filename, OPEN_FLAGS, 0o644)
        except OSError as e:
            if e.errno != errno.EMFILE or not self._open:
                raise
            while self._open:  # the process is out of descriptors: give back all of ours, once
                self._evict()
            fd = os.open(w.filename, OPEN_FLAGS, 0o644)
        w.fd = fd
        self._open[w] = None
        return fd

    def _evict(self) -> None:
        w, _ = self._open.popitem(last=False)
        self.release(w)

    def release(self, w: "EpisodeWriter", sync: bool = False) -> None:
        self._open.pop(w, None)
        if w.fd is not None:
            fd, w.fd = w.fd, None
            try:
                if sync:
                    os.fsync(fd)
            finally:
                os.close(fd)

    def __len__(self) -> int:
        return len(self._open)


#: the pool every writer uses unless given its own
POOL = FilePool()


class EpisodeWriter:
    """Buffered append-only writer. Not thread safe: one owner thread calls append and flush.

    The file is created at once (so a bad store fails here); afterwards it is open only while the
    pool keeps it (``fd`` is None when not)."""

    def __init__(self, filename: str, flush_interval: float = 0.005, fsync: bool = False,
                 pool: FilePool | None = None, dirty: set | None = None):
        self.filename = filename
        # ``dirty``: the owner's set of writers with something buffered, joined on the first
        # append after a flush, so the owner's flush loop visits those only, not every open
        # episode (1,000 held open cost the recorder's writer a fifth of a core: issue 23)
        self._dirty = dirty
        self.pool = POOL if pool is None else pool
        self.fd: int | None = None
        self.closed = False
        self.flush_interval = flush_interval
        self.fsync = fsync
        self._buf = bytearray()
        self._stamps: list[int] = []  # publish times (monotonic ns) of the samples in the buffer
        self.samples_buffered = 0  # SAMPLE records in the buffer (made durable by the next flush)
        self.last_flush = time.monotonic()
        self.records = 0
        self.pool.fd(self)

    def append(self, kind: int, payload: bytes, stamp_ns: int | None = None) -> None:
        if not self._buf and self._dirty is not None:
            self._dirty.add(self)
        self._buf += frame(kind, payload)
        if stamp_ns is not None:
            self._stamps.append(stamp_ns)
        if kind == SAMPLE:
            self.samples_buffered += 1
        self.records += 1

    @property
    def buffered_bytes(self) -> int:
        return len(self._buf)

    def append_map(self, kind: int, m: dict) -> None:
        self.append(kind, msgpack.packb(m, use_bin_type=True))

    @property
    def pending(self) -> bool:
        return bool(self._buf)

    def due(self, now: float) -> bool:
        return bool(self._buf) and now - self.last_flush >= self.flush_interval

    def flush(self) -> list[int]:
        """Write the buffer out; returns the publish stamps of the samples made durable. An
        OSError (a full disk: ENOSPC) leaves what was not written in the buffer, for the next
        flush to continue exactly where this one stopped (a record cut by it is completed then)."""
        if self._buf:
            fd = self.pool.fd(self)
            view = memoryview(self._buf)
            written = 0
            try:
                while written < len(view):
                    written += os.write(fd, view[written:])
            finally:
                view.release()
                del self._buf[:written]  # on an error (disk full) the rest is kept for the next flush
            if self.fsync:
                os.fsync(fd)
        self.last_flush = time.monotonic()
        self.samples_flushed, self.samples_buffered = self.samples_buffered, 0
        stamps, self._stamps = self._stamps, []
        return stamps

    def close(self, sync: bool = True) -> None:
        """Flush and let go of the file; on an OSError nothing is closed (call again later)."""
        if not self.closed:
            self.flush()
            if sync and self.fd is None:
                self.pool.fd(self)
            self.pool.release(self, sync)
            self.closed = True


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


# --- the episode folder's summary.json -------------------------------------------------------
def write_summary(d: str, summary: dict) -> None:
    """``<d>/summary.json``, replaced atomically (a crash leaves the old one or the new one)."""
    tmp = os.path.join(d, "summary.json.tmp")
    with open(tmp, "w") as f:
        json.dump(summary, f, indent=1, default=lambda o: o.item() if hasattr(o, "item") else str(o))
    os.replace(tmp, os.path.join(d, "summary.json"))


def read_summary(d: str) -> dict | None:
    try:
        with open(os.path.join(d, "summary.json")) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None
