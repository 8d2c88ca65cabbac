"""Arrays as msgpack-friendly maps: dtype, shape and raw little-endian bytes.

Raw bytes rather than nested lists: a 1000 x 7 float64 path packs in microseconds instead of
hundreds of microseconds. Shared by the path file format and the wire protocol.
"""

from __future__ import annotations

import numpy as np

ALLOWED_DTYPES = {"<f8": np.float64, "<f4": np.float32, "<i8": np.int64, "<u8": np.uint64, "<i4": np.int32}


class CodecError(ValueError):
    """A payload that does not decode to what it claims."""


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
    if dtype not in ALLOWED_DTYPES:
        raise CodecError(f"unsupported dtype {dtype!r} (allowed: {', '.join(ALLOWED_DTYPES)})")
    if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise CodecError(f"shape must be a list of non-negative integers, got {shape!r}")
    if ndim is not None and len(shape) != ndim:
        raise CodecError(f"expected a {ndim}-D array, got shape {list(shape)}")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError("array data must be raw bytes")
    itemsize = np.dtype(ALLOWED_DTYPES[dtype]).itemsize
    n = 1
    for s in shape:
        n *= s
    if max_bytes is not None and n * itemsize > max_bytes:
        raise CodecError(f"array of {n * itemsize} bytes exceeds the limit of {max_bytes}")
    if len(data) != n * itemsize:
        raise CodecError(f"array data has {len(data)} bytes, shape {list(shape)} of {dtype} needs {n * itemsize}")
    return np.frombuffer(bytes(data), dtype=ALLOWED_DTYPES[dtype]).reshape(shape).copy()
