"""Wire messages of the capture side: teleop samples, device info, control requests, paths.

Every message is a msgpack map with ``"v": 1`` and a ``"type"``; arrays go through
:mod:`pathmod.codec` (raw little-endian bytes). Decoders validate everything and raise
:class:`ProtocolError` with a message that says what is wrong, so a service can count and reject
bad input without crashing. The schemas are written down in docs/recorder.md.
"""

from __future__ import annotations

import math
import struct
from typing import Annotated, Any, Literal, TypedDict

import msgpack
import msgspec
import numpy as np
from msgspec import Meta

from pathmod.codec import CodecError, check_depth, encode_array, unpack_limited
from pathmod.space import space_from_description

from .errors import ProtocolError
from .schema import as_bytes, conform, decode_with

VERSION = 1
#: largest payload a decoder accepts (a sample is ~150 bytes; a path of 100k SE(3) nodes ~6 MB)
MAX_SAMPLE_BYTES = 64 * 1024
MAX_PATH_BYTES = 64 * 1024 * 1024
#: the episode events a device or a control request can raise
EVENTS = ("start", "stop", "mark", "discard", "pause", "resume")


def _unpack(blob, limit: int, what: str) -> dict:
    blob = as_bytes(blob, what)
    if len(blob) > limit:
        raise ProtocolError("too_large", f"{what} of {len(blob)} bytes exceeds the limit of {limit}")
    try:
        m = unpack_limited(blob, raw=False, strict_map_key=True)
    except CodecError as e:
        raise ProtocolError("invalid_field", f"{what}: {e}") from None
    except Exception as e:
        raise ProtocolError("bad_message", f"{what} is not msgpack: {e}") from None
    if not isinstance(m, dict):
        raise ProtocolError("bad_message", f"{what} must be a msgpack map, got {type(m).__name__}")
    try:  # before anything recurses into it (the episode header packs a device's info)
        check_depth(m, what=what)
    except CodecError as e:
        raise ProtocolError("invalid_field", str(e)) from None
    if m.get("v") != VERSION:
        raise ProtocolError("unsupported_version", f"{what} has unsupported version {m.get('v')!r} (this reads {VERSION})")
    return m


def _int(m: dict, key: str, what: str, lo: int = 0) -> int:
    v = m.get(key)
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise ProtocolError("invalid_field", f"{what} field {key!r} must be an integer >= {lo}, got {v!r}")
    return v


# --- teleop samples ----------------------------------------------------------------------
def encode_sample(device: str, seq: int, t_mono_ns: int, t_wall_ns: int, q: np.ndarray,
                  buttons: int = 0, events=(), run: int | None = None, proxy: np.ndarray | None = None) -> bytes:
    """One device state. ``events``: list of ``{"event": name, ...}`` raised at this sample
    (carried in the sequenced stream, so they are ordered with the data and recoverable).
    ``run``: the publisher's start time (ns); ``seq`` counts from 0 within a run. ``proxy``: the
    feedback's proxy configuration at this sample (pathmod.feedback), when feedback is on: the
    raw and the proxy stream share the sequence numbers."""
    m = {"v": VERSION, "type": "sample", "device": device, "seq": int(seq),
         "t_mono": int(t_mono_ns), "t_wall": int(t_wall_ns),
         "q": encode_array(np.asarray(q, dtype=np.float64)), "buttons": int(buttons), "events": list(events)}
    if run is not None:
        m["run"] = int(run)
    if proxy is not None:
        m["proxy"] = encode_array(np.asarray(proxy, dtype=np.float64))
    return msgpack.packb(m, use_bin_type=True)


# below 2**63: sequence numbers and clocks are stored in int64 arrays when an episode is finalised
_NonNeg = Annotated[int, Meta(ge=0, le=2 ** 63 - 1)]


class _Array(TypedDict):
    dtype: Literal["<f8"]
    shape: Annotated[list[Annotated[int, Meta(gt=0, le=64)]], Meta(min_length=1, max_length=1)]
    data: bytes


class _SampleOptional(TypedDict, total=False):
    run: _NonNeg | None
    events: list[dict[str, Any]]
    proxy: _Array


class _Sample(_SampleOptional):
    v: Literal[1]
    type: Literal["sample"]
    device: Annotated[str, Meta(min_length=1)]
    seq: _NonNeg
    t_mono: _NonNeg
    t_wall: _NonNeg
    q: _Array
    buttons: _NonNeg


# the schema is checked in C while decoding: a third of the time of the checks written out in
# Python, which matters at thousands of samples a second and when the recorder catches up
_SAMPLE = msgspec.msgpack.Decoder(_Sample)


def decode_sample(blob, dim: int | None = None) -> dict:
    """A validated sample map; ``"q"`` decoded to a finite float64 vector (read-only)."""
    m = decode_with(_SAMPLE, blob, "sample", MAX_SAMPLE_BYTES, VERSION)
    m["q"] = _vector(m["q"], "configuration", dim)
    if "proxy" in m:
        m["proxy"] = _vector(m["proxy"], "proxy", len(m["q"]))
    ev = m.setdefault("events", [])
    if ev:
        if not all(e.get("event") in EVENTS for e in ev):
            raise ProtocolError("invalid_field", f"sample events must be maps with 'event' in {EVENTS}")
        try:  # events are packed again into the episode file
            check_depth(ev, what="sample events")
        except CodecError as e:
            raise ProtocolError("invalid_field", str(e)) from None
    return m


def _vector(a: dict, what: str, dim: int | None) -> np.ndarray:
    """A sample's schema-checked array map -> a finite float64 vector (read-only)."""
    n, data = a["shape"][0], a["data"]
    if len(data) != 8 * n:
        raise ProtocolError("invalid_field", f"sample {what} has {len(data)} bytes of data for shape [{n}]")
    if not all(map(math.isfinite, struct.unpack(f"<{n}d", data))):
        raise ProtocolError("invalid_field", f"sample {what} has NaN or infinite values")
    if dim is not None and n != dim:
        raise ProtocolError("invalid_field", f"sample {what} has dimension {n}, the device's space needs {dim}")
    return np.frombuffer(data, dtype="<f8")


# --- feedback (pathmod.feedback), on <prefix>/teleop/<device>/feedback for viewers ---------
def encode_feedback(device: str, seq: int, t_mono_ns: int, result) -> bytes:
    """One sample's feedback (a ``pathmod.feedback.FeedbackResult``); ``distance`` is None when
    no obstacle is within the margin, ``gradient`` when the result has none."""
    grad = getattr(result, "gradient", None)
    return msgpack.packb({
        "v": VERSION, "type": "feedback", "device": device, "seq": int(seq), "t_mono": int(t_mono_ns),
        "depth": float(result.depth), "normal": [float(x) for x in result.normal],
        "distance": None if math.isinf(result.distance) else float(result.distance),
        "in_contact": bool(result.in_contact), "proxy": encode_array(np.asarray(result.proxy, dtype=np.float64)),
        "pull": encode_array(np.asarray(result.pull, dtype=np.float64)), "searches": int(result.searches),
        "checks": int(result.checks), "margin": float(result.margin),
        "gradient": None if grad is None else encode_array(np.asarray(grad, dtype=np.float64))}, use_bin_type=True)


class _Feedback(TypedDict):
    v: Literal[1]
    type: Literal["feedback"]
    device: Annotated[str, Meta(min_length=1)]
    seq: _NonNeg
    t_mono: _NonNeg
    depth: Annotated[float, Meta(ge=0)]
    normal: Annotated[list[float], Meta(min_length=3, max_length=3)]
    distance: Annotated[float, Meta(ge=0)] | None
    in_contact: bool
    proxy: _Array
    pull: _Array
    searches: _NonNeg
    checks: _NonNeg
    margin: Annotated[float, Meta(ge=0)]
    gradient: _Array | None


_FEEDBACK = msgspec.msgpack.Decoder(_Feedback)


def decode_feedback(blob) -> dict:
    """A validated feedback map, ``proxy``, ``pull`` and ``gradient`` (or None) as float64
    vectors; ``gradient`` has ``pull``'s dimension. Raises ProtocolError."""
    m = decode_with(_FEEDBACK, blob, "feedback", MAX_SAMPLE_BYTES, VERSION)
    m["proxy"] = _vector(m["proxy"], "proxy", None)
    m["pull"] = _vector(m["pull"], "pull", None)
    if m["gradient"] is not None:
        m["gradient"] = _vector(m["gradient"], "gradient", None)
        if len(m["gradient"]) != len(m["pull"]):
            raise ProtocolError("invalid_field", f"feedback gradient has dimension {len(m['gradient'])}, its pull {len(m['pull'])}")
    if not all(map(math.isfinite, [m["depth"], *m["normal"]] + ([m["distance"]] if m["distance"] is not None else []))):
        raise ProtocolError("invalid_field", "feedback has NaN or infinite values")
    return m


# --- device info (the teleop's info queryable, and the start event's header) -------------
def device_info(device: str, scene: str, space: dict, rate_hz: float, kind: str, operator: str = "",
                **extra) -> dict:
    return {"device": device, "scene": scene, "space": space, "rate_hz": float(rate_hz), "kind": kind,
            "operator": operator, **extra}


class _InfoOptional(TypedDict, total=False):
    run: _NonNeg | None  # compared with the stream's: an integer or nothing
    seq: _NonNeg | None


class _Info(_InfoOptional):
    device: str
    scene: str
    kind: str
    rate_hz: Annotated[float, Meta(gt=0, lt=1e6)]
    space: dict[str, Any]


def check_info(info) -> dict:
    """``info`` if it is a device info map (extra fields kept), else ProtocolError."""
    conform(info, _Info, "device info")
    try:  # the recorder builds the episode's path in this space
        space_from_description(info["space"])
    except ValueError as e:
        raise ProtocolError("invalid_field", f"device info 'space': {e}") from None
    return info


def decode_info(blob) -> dict:
    """A device's info message (its publication and its queryable's answer), checked, without
    ``v`` and ``type``; ``seq`` (the heartbeat's last sequence number) may be present."""
    m = _unpack(blob, MAX_SAMPLE_BYTES, "info")
    m.pop("v", None)
    m.pop("type", None)
    return check_info(m)


class _History(TypedDict, total=False):
    samples: list[bytes]


def decode_history(blob) -> list:
    """A device's history reply ``{"type": "history", "device", "samples": [raw sample, ...]}``:
    the raw samples (each still to be checked by ``decode_sample``)."""
    return conform(_unpack(blob, MAX_PATH_BYTES, "history reply"), _History, "history reply").get("samples", [])


def pack(m: dict) -> bytes:
    return msgpack.packb({"v": VERSION, **m}, use_bin_type=True)


def unpack(blob, what: str = "message", limit: int = MAX_SAMPLE_BYTES) -> dict:
    return _unpack(blob, limit, what)


# --- paths published for repair ----------------------------------------------------------
#: metadata keys sent with a path, and the longest gap list (the services' limit is 64 KB of metadata;
#: the full record stays in the episode's summary.json)
MAX_WIRE_GAPS = 200


def encode_path_message(path_id: str, scene: str, space: dict, states: np.ndarray, timestamps=None,
                        metadata: dict | None = None) -> bytes:
    """The one place a recorded path is put on the wire (``<prefix>/paths/<path id>``): the
    services' ``path`` message (services/net/protocol.py, docs/protocol.md). ``timestamps`` are seconds."""
    from .protocol import PathMessage, encode
    meta = dict(metadata or {})
    if len(meta.get("gaps") or ()) > MAX_WIRE_GAPS:
        meta["gaps"] = meta["gaps"][:MAX_WIRE_GAPS]
        meta["gaps_truncated"] = True
    meta.pop("recoveries", None)
    return encode(PathMessage(np.asarray(states, dtype=np.float64), path_id, scene, space,
                              None if timestamps is None else np.asarray(timestamps, dtype=np.float64), meta))


def encode_live_repaired(path_id: str, scene: str, path, summary, service: str) -> bytes:
    """The recorder's live repair on ``<prefix>/repaired/<path id>``: the repair service's own
    ``repair_reply`` (``summary``: a ``pathmod.summary.RepairSummary``), so every consumer reads
    both alike; ``service`` names the recorder."""
    from .protocol import PathMessage, RepairReply, encode
    msg = PathMessage(np.asarray(path.states, dtype=np.float64), path_id, scene, path.space.describe(), None,
                      dict(path.metadata))
    return encode(RepairReply(path_id, service, msg, summary))


def decode_repaired(blob):
    """What the repair service publishes on ``<prefix>/repaired/<path id>``, as the protocol's
    typed message: a ``RepairReply`` (path and ``RepairSummary``), an ``ErrorReply`` or a bare
    ``PathMessage``. Raises ProtocolError."""
    from .protocol import decode
    return decode(blob, expect=("repair_reply", "error", "path"))
