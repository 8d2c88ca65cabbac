"""The wire protocol: msgpack maps with a protocol version; arrays as dtype, shape and raw bytes.

(Over 400 lines on purpose: every message of the network, its validation and the one
decode entry point are read together, as docs/protocol.md is.)

Five message types, each a dataclass with ``to_map``/``from_map`` registered by its ``type`` name:
``path`` (a recorded or repaired path), ``repair_request``, ``repair_reply``, ``error`` and
``status``. ``encode(msg) -> bytes`` and ``decode(data, limits) -> message`` are the only entry
points; ``decode`` validates everything and raises ``ProtocolError`` (with an error code from
``ERROR_CODES`` and the request id when it could be read), never anything else, so a service
turns any bad input into an ``ErrorReply``. Schema and examples: docs/protocol.md.

Quaternions (SE(3) paths): a norm within ``Limits.quat_tolerance`` of 1 is normalised (device
rounding, float32 round trips); anything further from 1 is rejected, since silently rescaling a
(0, 0, 0, 2) or a near-zero quaternion would turn a corrupt input into an arbitrary rotation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import msgpack
import numpy as np

from pathmod.codec import (MAX_CONTAINERS, MAX_DEPTH, MAX_ITEMS, CodecError, check_depth, decode_array, encode_array, to_plain,
                           unpack_limited)
from pathmod.summary import RepairSummary

VERSION = 1

#: every error code a service replies with, and what it means (docs/protocol.md repeats these)
ERROR_CODES = {
    "bad_message": "not a msgpack map (garbage bytes, truncated, or not a map)",
    "unsupported_version": "the message's protocol version is not one this service speaks",
    "invalid_field": "a field is missing, has the wrong type, or an out-of-range value",
    "bad_path": "the path does not fit the scene (dimension, NaN/inf, unnormalised quaternion)",
    "too_large": "more bytes or nodes than the service's configured limit",
    "unknown_scene": "the scene name is not in the service's registry (or is not a safe name)",
    "bad_settings": "unknown strategy, post-processing stage or parameter",
    "busy": "the service's queue is full; retry later or on another service",
    "timeout": "the repair exceeded its time budget; the worker was stopped",
    "worker_crashed": "the worker process died while repairing this request",
    "resource": "the repair needed more memory than a worker may use (the service's --worker-memory)",
    "conflict": "this request id was already used for a different request",
    "not_found": "no such device or episode (recorder control)",
    "invalid_state": "the device or episode is not in a state that allows this (recorder control: already "
                     "recording, not paused...)",
    "shutting_down": "the service is stopping and did not run this request",
    "internal": "an unexpected error in the service (a bug: please report it)",
}

#: codes after which a client may retry the same request on another service
RETRYABLE = frozenset({"busy", "shutting_down"})


class ProtocolError(ValueError):
    """A message that cannot be accepted; ``code`` is a key of ``ERROR_CODES``."""

    def __init__(self, code: str, message: str, request_id: str | None = None):
        assert code in ERROR_CODES, code
        super().__init__(message)
        self.code, self.message, self.request_id = code, message, request_id
        self.retry_after: float | None = None  # busy: seconds the service suggests waiting


@dataclass(frozen=True)
class Limits:
    """What a decoder accepts. The defaults suit paths up to 100k nodes of a 7-D space."""

    max_bytes: int = 16 * 1024 * 1024  # whole message
    max_nodes: int = 100_000
    max_dim: int = 64
    quat_tolerance: float = 1e-3  # |norm - 1| up to this is normalised, beyond it rejected
    max_metadata_bytes: int = 64 * 1024
    max_depth: int = MAX_DEPTH  # maps and lists nested deeper are rejected at decode (metadata, params)
    max_containers: int = MAX_CONTAINERS  # maps and lists in one message
    max_items: int = MAX_ITEMS  # entries of maps and lists in one message


DEFAULT_LIMITS = Limits()


# --- field helpers -----------------------------------------------------------------------
_MISSING = object()


def _field(m: dict, key: str, types, what: str, *, required: bool = True, default=None, rid=None):
    v = m.get(key, _MISSING)
    if v is _MISSING or (v is None and not required):
        if required:
            raise ProtocolError("invalid_field", f"{what} is missing '{key}'", rid)
        return default
    if isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise ProtocolError("invalid_field", f"{what}: '{key}' must be {_names(types)}, got a bool", rid)
    if not isinstance(v, types):
        raise ProtocolError("invalid_field", f"{what}: '{key}' must be {_names(types)}, got {type(v).__name__}", rid)
    return v


def _names(types) -> str:
    types = types if isinstance(types, tuple) else (types,)
    return " or ".join({"str": "a string", "int": "an integer", "float": "a number", "dict": "a map",
                        "list": "a list", "bool": "a boolean", "bytes": "bytes"}.get(t.__name__, t.__name__)
                       for t in types)


def _str_list(m, key, what, rid, max_items=32) -> list[str] | None:
    v = _field(m, key, (list, tuple), what, required=False, rid=rid)
    if v is None:
        return None
    if len(v) > max_items or not all(isinstance(s, str) and 0 < len(s) <= 128 for s in v):
        raise ProtocolError("invalid_field", f"{what}: '{key}' must be a list of at most {max_items} names", rid)
    return list(v)


def _finite(x: float, what: str, rid) -> float:
    if not math.isfinite(x):
        raise ProtocolError("invalid_field", f"{what} must be finite, got {x}", rid)
    return float(x)


# --- messages ----------------------------------------------------------------------------
MESSAGE_TYPES: dict[str, type] = {}


def message(type_name: str):
    def deco(cls):
        cls.TYPE = type_name
        MESSAGE_TYPES[type_name] = cls
        return cls
    return deco


@message("path")
@dataclass
class PathMessage:
    """A path on the wire: N x D float64 states, optional per-node timestamps (seconds,
    non-decreasing), the space description, the scene it was recorded in, free metadata."""

    states: np.ndarray
    path_id: str | None = None
    scene: str | None = None
    space: dict | None = None
    timestamps: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)

    @classmethod
    def from_path(cls, path, path_id=None, scene=None, timestamps=None) -> "PathMessage":
        """From a ``pathmod.path.Path``."""
        return cls(path.states, path_id, scene, path.space.describe(), timestamps, dict(path.metadata))

    def to_path(self, space):
        """A ``pathmod.path.Path`` in ``space`` (the receiver's scene space is authoritative)."""
        from pathmod.path import Path
        return Path(self.states, space, dict(self.metadata))

    def to_map(self) -> dict:
        m = {"states": encode_array(np.asarray(self.states, dtype=np.float64)), "metadata": to_plain(self.metadata)}
        for k in ("path_id", "scene", "space"):
            if getattr(self, k) is not None:
                m[k] = getattr(self, k)
        if self.timestamps is not None:
            m["timestamps"] = encode_array(np.asarray(self.timestamps, dtype=np.float64))
        return m

    @classmethod
    def from_map(cls, m: dict, limits: Limits, rid=None, what: str = "path") -> "PathMessage":
        if not isinstance(m, dict):
            raise ProtocolError("invalid_field", f"{what} must be a map", rid)
        arr = _field(m, "states", dict, what, rid=rid)
        try:
            states = decode_array(arr, max_bytes=limits.max_bytes, ndim=2)
        except CodecError as e:
            code = "too_large" if "exceeds the limit" in str(e) else "bad_path"
            raise ProtocolError(code, f"{what} states: {e}", rid) from None
        n, d = states.shape
        if n > limits.max_nodes:
            raise ProtocolError("too_large", f"{what} has {n} nodes, the limit is {limits.max_nodes}", rid)
        if not 0 < d <= limits.max_dim:
            raise ProtocolError("bad_path", f"{what} states have dimension {d} (1..{limits.max_dim} allowed)", rid)
        if states.dtype != np.float64:
            states = states.astype(np.float64)
        if not np.isfinite(states).all():  # the whole-array test first: a tenth of the per-row one
            bad = ~np.isfinite(states).all(axis=1)
            raise ProtocolError("bad_path", f"{what} has NaN or infinite values (first at node {int(np.argmax(bad))})", rid)
        ts = _field(m, "timestamps", dict, what, required=False, rid=rid)
        if ts is not None:
            try:
                ts = decode_array(ts, max_bytes=limits.max_bytes, ndim=1).astype(np.float64)
            except CodecError as e:
                raise ProtocolError("bad_path", f"{what} timestamps: {e}", rid) from None
            if len(ts) != n:
                raise ProtocolError("bad_path", f"{what} has {n} nodes but {len(ts)} timestamps", rid)
            if not np.isfinite(ts).all() or np.any(np.diff(ts) < 0):
                raise ProtocolError("bad_path", f"{what} timestamps must be finite and non-decreasing", rid)
        path_id = _field(m, "path_id", str, what, required=False, rid=rid)
        if path_id is not None:
            from .keys import KeyExprError, check_id
            try:
                check_id(path_id, "path id")
            except KeyExprError as e:
                raise ProtocolError("invalid_field", f"{what}: {e}", rid) from None
        scene = _field(m, "scene", str, what, required=False, rid=rid)
        space = _field(m, "space", dict, what, required=False, rid=rid)
        meta = _field(m, "metadata", dict, what, required=False, default={}, rid=rid)
        if not all(isinstance(k, str) for k in meta):
            raise ProtocolError("invalid_field", f"{what}: metadata keys must be strings", rid)
        if len(msgpack.packb(meta, use_bin_type=True)) > limits.max_metadata_bytes:
            raise ProtocolError("too_large", f"{what}: metadata exceeds {limits.max_metadata_bytes} bytes", rid)
        return cls(states, path_id, scene, space, ts, dict(meta))


@message("repair_request")
@dataclass
class RepairRequest:
    """Repair ``path`` in the service's scene ``scene``.

    methods/postprocess None: the service's defaults (``pathmod.repair``'s). params: per part name,
    a map of that part's parameters. time_budget None: the service's default budget. query:
    "scene" (repair toward the scene's start and goal) or "path" (keep the path's own ends).
    """

    request_id: str
    scene: str
    path: PathMessage
    methods: list[str] | None = None
    params: dict = field(default_factory=dict)
    postprocess: list[str] | None = None
    path_evaluator: str | None = None
    seed: int = 0
    time_budget: float | None = None
    query: str = "scene"

    def to_map(self) -> dict:
        m = {"request_id": self.request_id, "scene": self.scene, "path": self.path.to_map(),
             "params": to_plain(self.params), "seed": int(self.seed), "query": self.query}
        for k in ("methods", "postprocess", "path_evaluator", "time_budget"):
            v = getattr(self, k)
            if v is not None:
                m[k] = list(v) if isinstance(v, (list, tuple)) else v
        return m

    @classmethod
    def from_map(cls, m: dict, limits: Limits, rid=None) -> "RepairRequest":
        rid = _field(m, "request_id", str, "repair request", rid=None)
        if not 0 < len(rid) <= 128:
            raise ProtocolError("invalid_field", "request_id must be 1-128 characters", None)
        what = "repair request"
        scene = _field(m, "scene", str, what, rid=rid)
        path = PathMessage.from_map(_field(m, "path", dict, what, rid=rid), limits, rid)
        params = _field(m, "params", dict, what, required=False, default={}, rid=rid)
        for name, p in params.items():
            if not isinstance(name, str) or not isinstance(p, dict) or not all(isinstance(k, str) for k in p):
                raise ProtocolError("invalid_field", "params must map part names to maps of parameter values", rid)
        seed = _field(m, "seed", int, what, required=False, default=0, rid=rid)
        if not 0 <= seed < 2 ** 63:
            raise ProtocolError("invalid_field", "seed must be a non-negative 63-bit integer", rid)
        budget = _field(m, "time_budget", (int, float), what, required=False, rid=rid)
        if budget is not None:
            budget = _finite(budget, "time_budget", rid)
            if budget <= 0:
                raise ProtocolError("invalid_field", "time_budget must be positive", rid)
        query = _field(m, "query", str, what, required=False, default="scene", rid=rid)
        if query not in ("scene", "path"):
            raise ProtocolError("invalid_field", f"query must be 'scene' or 'path', got {query!r}", rid)
        return cls(rid, scene, path, _str_list(m, "methods", what, rid), {k: dict(v) for k, v in params.items()},
                   _str_list(m, "postprocess", what, rid),
                   _field(m, "path_evaluator", str, what, required=False, rid=rid), seed, budget, query)


@message("repair_reply")
@dataclass
class RepairReply:
    """The repaired path, what the repair did (``pathmod.summary.RepairSummary``, the one shape
    the result has from the library to the recorder) and timings in seconds (queued, repair,
    service total)."""

    request_id: str
    service: str
    path: PathMessage
    summary: RepairSummary
    timings: dict = field(default_factory=dict)

    @property
    def accepted(self) -> bool:
        return self.summary.accepted

    def to_map(self) -> dict:
        return {"request_id": self.request_id, "service": self.service, "path": self.path.to_map(),
                "summary": self.summary.to_plain(), "timings": to_plain(self.timings)}

    @classmethod
    def from_map(cls, m: dict, limits: Limits, rid=None) -> "RepairReply":
        what = "repair reply"
        rid = _field(m, "request_id", str, what)
        path = PathMessage.from_map(_field(m, "path", dict, what, rid=rid), limits, rid)
        try:
            summary = RepairSummary.from_plain(_field(m, "summary", dict, what, rid=rid))
        except ValueError as e:
            raise ProtocolError("invalid_field", f"{what}: {e}", rid) from None
        return cls(rid, _field(m, "service", str, what, rid=rid), path, summary,
                   _field(m, "timings", dict, what, required=False, default={}, rid=rid))


@message("error")
@dataclass
class ErrorReply:
    code: str
    message: str
    request_id: str | None = None
    service: str | None = None
    retry_after: float | None = None  # busy: seconds until this request's turn, as the service estimates it

    @classmethod
    def from_exception(cls, e: ProtocolError, service: str | None = None) -> "ErrorReply":
        return cls(e.code, e.message, e.request_id, service, getattr(e, "retry_after", None))

    def to_map(self) -> dict:
        m = {"code": self.code, "message": self.message, "request_id": self.request_id, "service": self.service}
        if self.retry_after is not None:
            m["retry_after"] = float(self.retry_after)
        return m

    @classmethod
    def from_map(cls, m: dict, limits: Limits, rid=None) -> "ErrorReply":
        code = _field(m, "code", str, "error")
        if code not in ERROR_CODES:
            raise ProtocolError("invalid_field", f"unknown error code {code!r}")
        wait = _field(m, "retry_after", (int, float), "error", required=False)
        if wait is not None and not (math.isfinite(wait) and 0 <= wait <= 3600):
            raise ProtocolError("invalid_field", f"error: 'retry_after' must be 0-3600 seconds, got {wait!r}")
        return cls(code, _field(m, "message", str, "error"), _field(m, "request_id", str, "error", required=False),
                   _field(m, "service", str, "error", required=False), None if wait is None else float(wait))


@message("status")
@dataclass
class StatusReply:
    """What a service's status queryable answers. Latencies in seconds, counts since start."""

    service: str
    workers: int
    busy_workers: int
    queue_depth: int
    queue_limit: int
    served: int
    failed: int
    rejected_busy: int
    median_latency: float | None
    uptime: float
    scenes: list = field(default_factory=list)
    auto_repair: bool = False
    state: str = "running"  # "starting", "running", "stopping"
    reconnects: int = 0  # zenoh links the service's session regained (services/link_watch.py)

    def to_map(self) -> dict:
        return to_plain(dict(self.__dict__))

    @classmethod
    def from_map(cls, m: dict, limits: Limits, rid=None) -> "StatusReply":
        w = "status"
        ints = {k: _field(m, k, int, w) for k in ("workers", "busy_workers", "queue_depth", "queue_limit", "served",
                                                   "failed", "rejected_busy")}
        return cls(_field(m, "service", str, w), **ints,
                   median_latency=_field(m, "median_latency", (int, float), w, required=False),
                   uptime=float(_field(m, "uptime", (int, float), w)), scenes=_field(m, "scenes", list, w),
                   auto_repair=_field(m, "auto_repair", bool, w), state=_field(m, "state", str, w),
                   reconnects=_field(m, "reconnects", int, w, required=False) or 0)


# --- encode / decode ---------------------------------------------------------------------
def encode(msg) -> bytes:
    """A message as msgpack bytes: ``{"v": VERSION, "type": <name>, ...fields}``."""
    return msgpack.packb({"v": VERSION, "type": msg.TYPE, **msg.to_map()}, use_bin_type=True)


def decode(data, limits: Limits = DEFAULT_LIMITS, expect: tuple[str, ...] | str | None = None):
    """Bytes to a message object, validated; any problem raises ProtocolError."""
    if isinstance(data, memoryview):
        data = data.tobytes()
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError("bad_message", f"payload must be bytes, got {type(data).__name__}")
    if len(data) > limits.max_bytes:
        raise ProtocolError("too_large", f"message of {len(data)} bytes exceeds the limit of {limits.max_bytes}")
    try:
        m = unpack_limited(data, limits.max_items, limits.max_containers, raw=False, strict_map_key=False, max_bin_len=limits.max_bytes,
                           max_str_len=limits.max_bytes, max_array_len=limits.max_nodes, max_map_len=10_000)
    except CodecError as e:
        raise ProtocolError("too_large", str(e)) from None
    except Exception as e:  # msgpack raises several unrelated types (ExtraData, ValueError, StackError...)
        raise ProtocolError("bad_message", f"not a msgpack message: {type(e).__name__}: {e}"[:300]) from None
    if not isinstance(m, dict):
        raise ProtocolError("bad_message", f"a message is a msgpack map, got {type(m).__name__}")
    rid = m.get("request_id") if isinstance(m.get("request_id"), str) else None
    try:  # before anything recurses into it (pickling the task for a worker, packing the reply)
        check_depth(m, limits.max_depth)
    except CodecError as e:
        raise ProtocolError("too_large", str(e), rid) from None
    v = m.get("v")
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError("invalid_field" if "v" in m else "bad_message",
                            "message has no integer protocol version 'v'", rid)
    if v != VERSION:
        raise ProtocolError("unsupported_version", f"protocol version {v} is not supported (this speaks {VERSION})", rid)
    t = m.get("type")
    cls = MESSAGE_TYPES.get(t) if isinstance(t, str) else None
    if cls is None:
        raise ProtocolError("invalid_field", f"unknown message type {t!r} (known: {', '.join(MESSAGE_TYPES)})", rid)
    if expect is not None and t not in ((expect,) if isinstance(expect, str) else expect):
        raise ProtocolError("invalid_field", f"expected a {expect} message, got {t!r}", rid)
    try:
        return cls.from_map(m, limits, rid)
    except ProtocolError:
        raise
    except Exception as e:  # a validation gap must still be an error reply, not a dead service
        raise ProtocolError("invalid_field", f"malformed {t} message: {type(e).__name__}: {e}"[:300], rid) from None


# --- fitting a path to a scene's space ---------------------------------------------------
def fit_states(states: np.ndarray, space, limits: Limits = DEFAULT_LIMITS, rid=None) -> np.ndarray:
    """States checked against ``space`` (a pathmod space): dimension, coordinates at most one
    extent outside the bounds, and for SE(3) quaternions normalised within
    ``limits.quat_tolerance`` or rejected. Returns a new array."""
    n, d = states.shape
    if d != space.dim:
        raise ProtocolError("bad_path", f"configurations have dimension {d}, the scene's {space.kind} space needs "
                            f"{space.dim}", rid)
    out = np.array(states, dtype=np.float64, copy=True)
    if n:
        # a node may stray outside the scene (it is then an invalid node to repair), but at most one
        # extent of the bounds on each axis: an edge 1e77 long would need 1e77 interpolated checks
        lo, hi = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
        k = len(lo)
        span = hi - lo
        far = (out[:, :k] < lo - span) | (out[:, :k] > hi + span)
        if far.any():
            i, j = (int(x) for x in np.argwhere(far)[0])
            raise ProtocolError("bad_path", f"node {i} is far outside the scene: coordinate {j} is {out[i, j]:.6g}, the "
                                f"bounds are {lo[j]:g}..{hi[j]:g} (nodes may stray one extent outside them)", rid)
    if space.kind == "se3" and n:
        q = out[:, 3:7]
        norms = np.sqrt(np.einsum("ij,ij->i", q, q))
        dev = np.abs(norms - 1.0)
        worst = float(dev.max())
        if not worst <= limits.quat_tolerance:
            i = int(np.argmax(dev))
            raise ProtocolError("bad_path", f"quaternion at node {i} has norm {norms[i]:.6g}; norms within "
                                f"{limits.quat_tolerance:g} of 1 are normalised, others rejected", rid)
        if worst > 1e-12:
            # rescale only nodes measurably off, so an already-unit path arrives bit-identical (a
            # networked repair then equals the local one); q and -q are left as given
            fix = dev > 1e-12
            out[fix, 3:7] /= norms[fix, None]
    return out
