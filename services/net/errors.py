"""The one error type of the pathmod network and its code table.

Every decoder of services/net (repair messages, capture messages, control requests) raises
``ProtocolError(code, message, request_id)``; a service turns one into an ``error`` reply with the
same code, so a client, a recorder and a repair service speak one error vocabulary
(docs/protocol.md lists the codes).
"""

from __future__ import annotations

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
    "over_quota": "this identity already has as many requests queued, or as many seconds of repair budget "
                  "in flight, as the service allows one identity; retry when one of them is done",
    "timeout": "the repair exceeded its time budget; the worker was stopped",
    "worker_crashed": "the worker process died while repairing this request",
    "resource": "the repair needed more memory than a worker may use (the service's --worker-memory)",
    "conflict": "this request id was already used for a different request",
    "not_found": "no such device or episode (recorder control)",
    "invalid_state": "the device or episode is not in a state that allows this (recorder control: already "
                     "recording, not paused...)",
    "shutting_down": "the service is stopping and did not run this request",
    "disk_full": "the recorder's store is full (recorder control: samples wait in memory until space returns)",
    "too_many_files": "the recorder is out of file descriptors (recorder control)",
    "store_error": "the recorder's store could not be written (recorder control)",
    "internal": "an unexpected error in the service (a bug: please report it)",
}

#: codes after which a client may retry the same request on another service
RETRYABLE = frozenset({"busy", "over_quota", "shutting_down"})


class ProtocolError(ValueError):
    """A message that cannot be accepted; ``code`` is a key of ``ERROR_CODES``."""

    def __init__(self, code: str, message: str, request_id: str | None = None):
        assert code in ERROR_CODES, code
        super().__init__(message)
        self.code, self.message, self.request_id = code, message, request_id
        self.retry_after: float | None = None  # busy: seconds the service suggests waiting
