"""Arrays as msgpack-friendly maps: dtype, shape and raw little-endian bytes.

Raw bytes rather than nested lists: a 1000 x 7 float64 path packs in microseconds instead of
hundreds of microseconds. Shared by the path file format and the wire protocol.
"""

from __future__ import annotations

import gc
import math
import reprlib

import msgpack
import numpy as np

ALLOWED_DTYPES = {"<f8": np.float64, "<f4": np.float32, "<i8": np.int64, "<u8": np.uint64, "<i4": np.int32}


#: how deep maps and lists may nest in a decoded message or file (metadata, parameters): deeper
#: input is rejected at decode, before it reaches code that recurses (pickle, msgpack, repr)
MAX_DEPTH = 32
#: most dimensions of a decoded array (numpy's own limit is 64)
MAX_NDIM = 32
#: most maps and lists, and most entries in them, one message may unpack to: a byte of msgpack can
#: be an empty list of 56 bytes or a list entry, so without a count 16 MiB of hostile input cost a
#: gigabyte, or 16 million entries that every later walk over the message (depth, pickling) pays for
MAX_CONTAINERS = 100_000
MAX_ITEMS = 1_000_000


class CodecError(ValueError):
    """A payload that does not decode to what it claims."""


def check_depth(obj, limit: int = MAX_DEPTH, what: str = "message") -> None:
    """Raise CodecError when maps and lists in ``obj`` nest more than ``limit`` levels deep.
    Iterative, so a hostile 1000-level input cannot exhaust the interpreter's stack here."""
    todo = [(obj, 1)] if type(obj) in _NESTED else []
    while todo:
        o, d = todo.pop()
        if d > limit:
            raise CodecError(f"{what} nests maps and lists more than {limit} levels deep")
        if type(o) is dict:
            if tuple in set(map(type, o)):  # msgpack decodes an array used as a key to a tuple
                todo.extend((k, d + 1) for k in o if type(k) is tuple)
            values = o.values()
        else:
            values = o
        if not _NESTED.isdisjoint(map(type, values)):  # (a list of numbers is scanned at C speed)
            todo.extend((x, d + 1) for x in values if type(x) in _NESTED)


_NESTED = frozenset((dict, list, tuple))  # what msgpack decodes maps and arrays (and array keys) to


def unpack_limited(data, max_items: int = MAX_ITEMS, max_containers: int = MAX_CONTAINERS, **kw):
    """``msgpack.unpackb(data, **kw)`` that stops with a CodecError past ``max_containers`` maps and
    lists or ``max_items`` entries in them (counted as each container is built, so the limits hold
    before the rest of the message is spent)."""
    containers, items = max_containers, max_items

    def count(o):
        nonlocal containers, items
        containers -= 1
        items -= len(o)
        if containers < 0 or items < 0:
            raise CodecError(f"more than {max_containers} maps and lists or {max_items} entries in one message")
        return o
    # the cyclic collector would walk the growing heap again and again: 5x the time of the unpack
    enabled = gc.isenabled()
    gc.disable()
    try:
        return msgpack.unpackb(data, list_hook=count, object_hook=count, **kw)
    finally:
        if enabled:
            gc.enable()


def to_plain(o):
    """numpy scalars and arrays, and tuples, as plain Python (for JSON and msgpack report maps)."""
    if isinstance(o, dict):
        return {str(k): to_plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [to_plain(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return o


def encode_array(a: np.ndarray) -> dict:
    a = np.asarray(a)
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    key = dt.str if dt.str in ALLOWED_DTYPES else None
    if key is None:
        raise CodecError(f"unsupported dtype {a.dtype}")
    return {"dtype": key, "shape": list(a.shape), "data": np.ascontiguousarray(a, dtype=dt).tobytes()}


def decode_array(m, *, max_bytes: int | None = None, ndim: int | None = None) -> np.ndarray:
    """Decode and validate; the result is a fresh, writable array."""
    if not isinstance(m, dict):
        raise CodecError("array must be a map with dtype, shape and data")
    for k in ("dtype", "shape", "data"):
        if k not in m:
            raise CodecError(f"array is missing '{k}'")
    dtype, shape, data = m["dtype"], m["shape"], m["data"]
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise CodecError(f"unsupported dtype {reprlib.repr(dtype)} (allowed: {', '.join(ALLOWED_DTYPES)})")
    if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise CodecError(f"shape must be a list of non-negative integers, got {reprlib.repr(shape)}")
    if len(shape) > MAX_NDIM:
        raise CodecError(f"an array has at most {MAX_NDIM} dimensions, got {len(shape)}")
    if ndim is not None and len(shape) != ndim:
        raise CodecError(f"expected a {ndim}-D array, got shape {list(shape)}")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError("array data must be raw bytes")
    itemsize = np.dtype(ALLOWED_DTYPES[dtype]).itemsize
    n = math.prod(shape)
    if math.prod(max(s, 1) for s in shape) * itemsize >= 2 ** 62:  # numpy refuses even an empty one
        raise CodecError(f"array shape {list(shape)} is too big for any array")
    if max_bytes is not None and n * itemsize > max_bytes:
        raise CodecError(f"array of {n * itemsize} bytes exceeds the limit of {max_bytes}")
    if len(data) != n * itemsize:
        raise CodecError(f"array data has {len(data)} bytes, shape {list(shape)} of {dtype} needs {n * itemsize}")
    return np.frombuffer(bytes(data), dtype=ALLOWED_DTYPES[dtype]).reshape(shape).copy()
