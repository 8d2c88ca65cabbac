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
from typing import Annotated, Any, Literal, Required, TypedDict

import msgpack
import numpy as np
from msgspec import Meta

from pathmod.codec import (MAX_CONTAINERS, MAX_DEPTH, MAX_ITEMS, CodecError, check_depth, decode_array, encode_array, to_plain,
                           unpack_limited)
from pathmod.summary import RepairSummary

from .errors import ERROR_CODES, RETRYABLE, ProtocolError  # noqa: F401  (the protocol's vocabulary)
from .schema import conform

VERSION = 1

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


# --- schemas (services/net/schema.py: msgspec, checked in C) -----------------------------
# What a field is; what a schema cannot say (arrays, finite floats, limits) from_map checks after.
_Name = Annotated[str, Meta(min_length=1, max_length=128)]
_Names = Annotated[list[_Name], Meta(max_length=32)]
_Map = dict[str, Any]


class _Path(TypedDict, total=False):
    states: Required[_Map]
    path_id: str | None
    scene: str | None
    space: _Map | None
    timestamps: _Map | None
    metadata: _Map | None


class _Request(TypedDict, total=False):
    request_id: Required[_Name]
    scene: Required[str]
    path: Required[_Map]
    methods: _Names | None
    params: dict[str, _Map] | None
    postprocess: _Names | None
    path_evaluator: str | None
    seed: Annotated[int, Meta(ge=0, le=2 ** 63 - 1)] | None
    time_budget: Annotated[float, Meta(gt=0)] | None
    query: Literal["scene", "path"] | None
    timed: _Map | None


class _Reply(TypedDict, total=False):
    request_id: Required[str]
    service: Required[str]
    path: Required[_Map]
    summary: Required[_Map]
    timings: _Map | None
    trajectory: _Map | None


class _Error(TypedDict, total=False):
    code: Required[Literal[tuple(ERROR_CODES)]]
    message: Required[str]
    request_id: str | None
    service: str | None
    retry_after: Annotated[float, Meta(ge=0, le=3600)] | None


class _Status(TypedDict, total=False):
    service: Required[str]
    workers: Required[int]
    busy_workers: Required[int]
    queue_depth: Required[int]
    queue_limit: Required[int]
    served: Required[int]
    failed: Required[int]
    rejected_busy: Required[int]
    median_latency: float | None
    uptime: Required[float]
    scenes: Required[list]
    auto_repair: Required[bool]
    state: Required[str]
    reconnects: int | None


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
        m = conform(m, _Path, what, rid)
        try:
            states = decode_array(m["states"], max_bytes=limits.max_bytes, ndim=2)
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
        ts = m.get("timestamps")
        if ts is not None:
            try:
                ts = decode_array(ts, max_bytes=limits.max_bytes, ndim=1).astype(np.float64)
            except CodecError as e:
                raise ProtocolError("bad_path", f"{what} timestamps: {e}", rid) from None
            if len(ts) != n:
                raise ProtocolError("bad_path", f"{what} has {n} nodes but {len(ts)} timestamps", rid)
            if not np.isfinite(ts).all() or np.any(np.diff(ts) < 0):
                raise ProtocolError("bad_path", f"{what} timestamps must be finite and non-decreasing", rid)
        path_id = m.get("path_id")
        if path_id is not None:
            from .keys import KeyExprError, check_id
            try:
                check_id(path_id, "path id")
            except KeyExprError as e:
                raise ProtocolError("invalid_field", f"{what}: {e}", rid) from None
        scene, space, meta = m.get("scene"), m.get("space"), m.get("metadata") or {}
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
    #: ask for the timed repair too: ``{}`` (the scene's limits) or ``{"vmax": [...], "amax": [...]}``
    #: (``pathmod.trajectory.limits_for``); the path's ``timestamps``, when sent, are the
    #: recording's times whose timing it keeps. None: the path only
    timed: dict | None = None

    def to_map(self) -> dict:
        m = {"request_id": self.request_id, "scene": self.scene, "path": self.path.to_map(),
             "params": to_plain(self.params), "seed": int(self.seed), "query": self.query}
        for k in ("methods", "postprocess", "path_evaluator", "time_budget", "timed"):
            v = getattr(self, k)
            if v is not None:
                m[k] = list(v) if isinstance(v, (list, tuple)) else v
        return m

    @classmethod
    def from_map(cls, m: dict, limits: Limits, rid=None) -> "RepairRequest":
        what = "repair request"
        rid = m.get("request_id")  # named in the error reply only when it is a valid id
        rid = rid if isinstance(rid, str) and 0 < len(rid) <= 128 else None
        m = conform(m, _Request, what, rid)
        path = PathMessage.from_map(m["path"], limits, rid)
        budget = m.get("time_budget")
        if budget is not None:
            budget = _finite(budget, "time_budget", rid)
        seed, query = m.get("seed"), m.get("query")
        timed = m.get("timed")
        if timed is not None:
            extra = set(timed) - {"vmax", "amax"}
            if extra:
                raise ProtocolError("invalid_field", f"{what}: timed takes vmax and amax only, not {sorted(extra)}", rid)
            for k in ("vmax", "amax"):
                v = timed.get(k)
                if v is not None and (not isinstance(v, list) or not 0 < len(v) <= 64 or not all(
                        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0 for x in v)):
                    raise ProtocolError("invalid_field", f"{what}: timed.{k} must be 1 to 64 positive numbers", rid)
        return cls(m["request_id"], m["scene"], path, m.get("methods"), m.get("params") or {}, m.get("postprocess"),
                   m.get("path_evaluator"), 0 if seed is None else seed, budget, query or "scene", timed)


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
    #: the timed repair (``pathmod.trajectory.Trajectory``) when the request asked for it
    trajectory: object = None

    @property
    def accepted(self) -> bool:
        return self.summary.accepted

    def to_map(self) -> dict:
        m = {"request_id": self.request_id, "service": self.service, "path": self.path.to_map(),
             "summary": self.summary.to_plain(), "timings": to_plain(self.timings)}
        if self.trajectory is not None:
            m["trajectory"] = self.trajectory.to_plain()
        return m

    @classmethod
    def from_map(cls, m: dict, limits: Limits, rid=None) -> "RepairReply":
        what = "repair reply"
        m = conform(m, _Reply, what, rid)
        rid = m["request_id"]
        path = PathMessage.from_map(m["path"], limits, rid)
        try:
            summary = RepairSummary.from_plain(m["summary"])
        except ValueError as e:
            raise ProtocolError("invalid_field", f"{what}: {e}", rid) from None
        traj = m.get("trajectory")
        if traj is not None:
            from pathmod.trajectory import Trajectory, TrajectoryError
            try:
                traj = Trajectory.from_plain(traj)
            except TrajectoryError as e:
                raise ProtocolError("invalid_field", f"{what}: {e}", rid) from None
        return cls(rid, m["service"], path, summary, m.get("timings") or {}, traj)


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
        m = conform(m, _Error, "error")
        return cls(m["code"], m["message"], m.get("request_id"), m.get("service"), m.get("retry_after"))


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
    reconnects: int = 0  # zenoh links the service's session regained (services/net/link_watch.py)

    def to_map(self) -> dict:
        return to_plain(dict(self.__dict__))

    @classmethod
    def from_map(cls, m: dict, limits: Limits, rid=None) -> "StatusReply":
        m = conform(m, _Status, "status")
        m["reconnects"] = m.get("reconnects") or 0
        m.setdefault("median_latency", None)
        return cls(**m)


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
