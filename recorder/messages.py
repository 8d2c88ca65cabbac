"""Wire messages of the capture side: teleop samples, device info, control requests, paths.

Every message is a msgpack map with ``"v": 1`` and a ``"type"``; arrays go through
:mod:`pathmod.codec` (raw little-endian bytes). Decoders validate everything and raise
:class:`MessageError` with a message that says what is wrong, so a service can count and reject
bad input without crashing. The schemas are written down in docs/recorder.md.
"""

from __future__ import annotations

import math
import struct

import msgpack
import numpy as np

from pathmod.codec import CodecError, decode_array, encode_array

VERSION = 1
#: largest payload a decoder accepts (a sample is ~150 bytes; a path of 100k SE(3) nodes ~6 MB)
MAX_SAMPLE_BYTES = 64 * 1024
MAX_PATH_BYTES = 64 * 1024 * 1024
#: the episode events a device or a control request can raise
EVENTS = ("start", "stop", "mark", "discard", "pause", "resume")


class MessageError(ValueError):
    """A payload that is not a valid message of the expected type."""


def _unpack(blob, limit: int, what: str) -> dict:
    blob = bytes(blob)
    if len(blob) > limit:
        raise MessageError(f"{what} of {len(blob)} bytes exceeds the limit of {limit}")
    try:
        m = msgpack.unpackb(blob, raw=False, strict_map_key=True)
    except Exception as e:
        raise MessageError(f"{what} is not msgpack: {e}") from None
    if not isinstance(m, dict):
        raise MessageError(f"{what} must be a msgpack map, got {type(m).__name__}")
    if m.get("v") != VERSION:
        raise MessageError(f"{what} has unsupported version {m.get('v')!r} (this reads {VERSION})")
    return m


def _int(m: dict, key: str, what: str, lo: int = 0) -> int:
    v = m.get(key)
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise MessageError(f"{what} field {key!r} must be an integer >= {lo}, got {v!r}")
    return v


# --- teleop samples ----------------------------------------------------------------------
def encode_sample(device: str, seq: int, t_mono_ns: int, t_wall_ns: int, q: np.ndarray,
                  buttons: int = 0, events=(), run: int | None = None) -> bytes:
    """One device state. ``events``: list of ``{"event": name, ...}`` raised at this sample
    (carried in the sequenced stream, so they are ordered with the data and recoverable).
    ``run``: the publisher's start time (ns); ``seq`` counts from 0 within a run."""
    m = {"v": VERSION, "type": "sample", "device": device, "seq": int(seq),
         "t_mono": int(t_mono_ns), "t_wall": int(t_wall_ns),
         "q": encode_array(np.asarray(q, dtype=np.float64)), "buttons": int(buttons), "events": list(events)}
    if run is not None:
        m["run"] = int(run)
    return msgpack.packb(m, use_bin_type=True)


def decode_sample(blob, dim: int | None = None) -> dict:
    """A validated sample map; ``"q"`` decoded to a finite float64 vector (read-only).

    The recorder calls this thousands of times a second, so the checks are written out inline
    (about 4x faster than the general ``decode_array``); they accept exactly what it accepts
    for a 1-D float64 array, and nothing else."""
    m = _unpack(blob, MAX_SAMPLE_BYTES, "sample")
    if m.get("type") != "sample":
        raise MessageError(f"expected a sample, got type {m.get('type')!r}")
    dev = m.get("device")
    if type(dev) is not str or not dev:
        raise MessageError("sample field 'device' must be a non-empty string")
    for k in ("seq", "t_mono", "t_wall", "buttons"):
        v = m.get(k)
        if type(v) is not int or v < 0:
            raise MessageError(f"sample field {k!r} must be an integer >= 0, got {v!r}")
    run = m.get("run")
    if run is not None and (type(run) is not int or run < 0):
        raise MessageError(f"sample field 'run' must be an integer >= 0, got {run!r}")
    a = m.get("q")
    if type(a) is not dict or a.get("dtype") != "<f8" or type(a.get("data")) is not bytes:
        raise MessageError("sample configuration must be a float64 array map (dtype '<f8', shape, data)")
    shape, data = a.get("shape"), a["data"]
    if (type(shape) is not list or len(shape) != 1 or type(shape[0]) is not int or not 0 < shape[0] <= 64
            or len(data) != 8 * shape[0]):
        raise MessageError(f"sample configuration must be a 1-D array of 1..64 values matching its data, got shape {shape!r}")
    vals = struct.unpack(f"<{shape[0]}d", data)
    if not all(map(math.isfinite, vals)):
        raise MessageError("sample configuration has NaN or infinite values")
    if dim is not None and shape[0] != dim:
        raise MessageError(f"sample configuration has dimension {shape[0]}, the device's space needs {dim}")
    ev = m.get("events", [])
    if type(ev) is not list or (ev and not all(type(e) is dict and e.get("event") in EVENTS for e in ev)):
        raise MessageError(f"sample events must be a list of maps with 'event' in {EVENTS}")
    m["q"] = np.frombuffer(data, dtype="<f8")
    return m


# --- device info (the teleop's info queryable, and the start event's header) -------------
def device_info(device: str, scene: str, space: dict, rate_hz: float, kind: str, operator: str = "",
                **extra) -> dict:
    return {"device": device, "scene": scene, "space": space, "rate_hz": float(rate_hz), "kind": kind,
            "operator": operator, **extra}


def check_info(info) -> dict:
    if not isinstance(info, dict):
        raise MessageError("device info must be a map")
    for k in ("device", "scene", "kind"):
        if not isinstance(info.get(k), str):
            raise MessageError(f"device info field {k!r} must be a string")
    r = info.get("rate_hz")
    if not isinstance(r, (int, float)) or not (0 < r < 1e6) or not math.isfinite(r):
        raise MessageError(f"device info 'rate_hz' must be a positive number, got {r!r}")
    if not isinstance(info.get("space"), dict):
        raise MessageError("device info 'space' must be a space description map")
    return info


def pack(m: dict) -> bytes:
    return msgpack.packb({"v": VERSION, **m}, use_bin_type=True)


def unpack(blob, what: str = "message", limit: int = MAX_SAMPLE_BYTES) -> dict:
    return _unpack(blob, limit, what)


# --- control requests --------------------------------------------------------------------
CONTROL_OPS = ("start", "stop", "pause", "resume", "mark", "discard", "list", "get", "export")


def decode_control(blob) -> dict:
    """``{"v":1, "op": one of CONTROL_OPS, "device"?: str, "episode"?: str, ...}``."""
    m = _unpack(blob, MAX_SAMPLE_BYTES, "control request")
    op = m.get("op")
    if op not in CONTROL_OPS:
        raise MessageError(f"unknown control op {op!r} (one of {', '.join(CONTROL_OPS)})")
    if op in ("start", "stop", "pause", "resume", "mark", "discard") and not isinstance(m.get("device"), str):
        raise MessageError(f"control op {op!r} needs a 'device' string")
    if op in ("get", "export") and not isinstance(m.get("episode"), str):
        raise MessageError(f"control op {op!r} needs an 'episode' string")
    return m


# --- paths published for repair ----------------------------------------------------------
#: metadata keys sent with a path, and the longest gap list (the services' limit is 64 KB of metadata;
#: the full record stays in the episode's summary.json)
MAX_WIRE_GAPS = 200


def encode_path_message(path_id: str, scene: str, space: dict, states: np.ndarray, timestamps=None,
                        metadata: dict | None = None) -> bytes:
    """The one place a recorded path is put on the wire (``<prefix>/paths/<path id>``): the
    services' ``path`` message (services/protocol.py, docs/protocol.md). ``timestamps`` are seconds."""
    from services.protocol import PathMessage, encode
    meta = dict(metadata or {})
    if len(meta.get("gaps") or ()) > MAX_WIRE_GAPS:
        meta["gaps"] = meta["gaps"][:MAX_WIRE_GAPS]
        meta["gaps_truncated"] = True
    meta.pop("recoveries", None)
    return encode(PathMessage(np.asarray(states, dtype=np.float64), path_id, scene, space,
                              None if timestamps is None else np.asarray(timestamps, dtype=np.float64), meta))


def decode_repaired(blob) -> dict:
    """What the repair service publishes on ``<prefix>/repaired/<path id>``: a ``repair_reply``
    (-> ``{"ok": True, "states", "accepted", "before", "after", "report", "metadata"}``), an
    ``error`` (-> ``{"ok": False, "code", "message"}``) or a bare ``path``. Raises MessageError."""
    from services.protocol import ProtocolError, decode
    try:
        m = decode(bytes(blob), expect=("repair_reply", "error", "path"))
    except ProtocolError as e:
        raise MessageError(f"{e.code}: {e.message}") from None
    kind = type(m).__name__
    if kind == "ErrorReply":
        return {"ok": False, "code": m.code, "message": m.message}
    if kind == "PathMessage":
        return {"ok": True, "states": m.states, "metadata": dict(m.metadata), "accepted": None}
    return {"ok": True, "states": m.path.states, "metadata": dict(m.path.metadata), "accepted": m.accepted,
            "before": m.before, "after": m.after, "report": m.report, "service": m.service}
