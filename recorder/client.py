"""Talking to a recorder: control requests and status (what the CLI, the demo and tests use)."""

from __future__ import annotations

import msgpack

from services.keys import DEFAULT_PREFIX, Keys

from . import messages


class ControlError(RuntimeError):
    """The recorder refused a request (its message says why) or did not answer."""


def wait_for_recorder(session, prefix: str = DEFAULT_PREFIX, recorder_id: str = "main",
                      timeout: float = 3.0) -> bool:
    """Wait until the recorder's liveliness token is visible (a fresh session learns routes in
    the first moments; the recorder declares its queryables before its token). ``recorder_id``
    "*": any recorder."""
    import time
    end = time.monotonic() + timeout
    k = Keys(prefix)
    key = k.alive_all("recorder") if recorder_id == "*" else k.alive(recorder_id, "recorder")
    while True:
        if list(session.liveliness().get(key, timeout=min(1.0, timeout))):
            return True
        if time.monotonic() > end:
            return False
        time.sleep(0.05)


def _get(session, key: str, payload: bytes | None, timeout: float) -> dict:
    replies = list(session.get(key, payload=payload, timeout=timeout))
    if not replies:
        raise ControlError(f"no recorder answered on {key}")
    r = replies[0]
    if r.ok is None:
        try:
            err = msgpack.unpackb(r.err.payload.to_bytes(), raw=False).get("error")
        except Exception:
            err = r.err.payload.to_bytes()[:200]
        raise ControlError(str(err))
    return messages.unpack(r.ok.payload.to_bytes(), "reply", messages.MAX_PATH_BYTES)


def control(session, op: str, prefix: str = DEFAULT_PREFIX, recorder_id: str = "main",
            timeout: float = 5.0, **fields) -> dict:
    """Send ``{"op": op, **fields}`` to the recorder's control queryable; raises ControlError."""
    req = {"op": op, **fields}
    try:
        key = Keys(prefix).control(recorder_id, op, messages.control_target(req))
    except ValueError as e:  # a target that cannot be a key chunk (wildcards, '/')
        raise ControlError(str(e)) from None
    return _get(session, key, messages.pack(req), timeout)


def status(session, prefix: str = DEFAULT_PREFIX, recorder_id: str = "main", timeout: float = 5.0) -> dict:
    return _get(session, Keys(prefix).recorder(recorder_id, "status"), None, timeout)
