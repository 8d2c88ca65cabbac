"""Talking to a recorder: control requests and status (what the CLI, the demo and tests use)."""

from __future__ import annotations

from services.net.keys import DEFAULT_PREFIX, Keys
from services.net.protocol import ProtocolError, decode

from services.net import capture as messages
from services.net.control import control_target


class ControlError(RuntimeError):
    """The recorder refused a request (``code``: an error code of ``services.net.protocol.ERROR_CODES``;
    the message says why) or did not answer (``code`` None)."""

    def __init__(self, message: str, code: str | None = None):
        super().__init__(f"{code}: {message}" if code else message)
        self.code, self.message = code, message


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
    if r.ok is None:  # not the recorder's way of refusing (that is an error message): zenoh's own
        raise ControlError(f"zenoh error reply: {r.err.payload.to_bytes()[:200]!r}", "internal")
    data = r.ok.payload.to_bytes()
    m = messages.unpack(data, "reply", messages.MAX_PATH_BYTES)
    if m.get("type") == "error":
        try:
            err = decode(data, expect="error")
        except ProtocolError as e:
            raise ControlError(f"malformed error reply: {e}", "internal") from None
        raise ControlError(err.message, err.code)
    return m


def control(session, op: str, prefix: str = DEFAULT_PREFIX, recorder_id: str = "main",
            timeout: float = 5.0, **fields) -> dict:
    """Send ``{"op": op, **fields}`` to the recorder's control queryable; raises ControlError."""
    req = {"op": op, **fields}
    try:
        key = Keys(prefix).control(recorder_id, op, control_target(req))
    except ValueError as e:  # a target that cannot be a key chunk (wildcards, '/')
        raise ControlError(str(e)) from None
    return _get(session, key, messages.pack(req), timeout)


def status(session, prefix: str = DEFAULT_PREFIX, recorder_id: str = "main", timeout: float = 5.0) -> dict:
    return _get(session, Keys(prefix).recorder(recorder_id, "status"), None, timeout)
