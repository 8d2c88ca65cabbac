"""Recorder control requests: the ops, what each acts on, and the decoder.

``<prefix>/recorder/<id>/control[/<op>[/<target>]]`` takes ``{"v": 1, "op": ..., "device"?,
"episode"?, ...}`` (docs/recorder.md). The op lists are the one definition: the recorder's
control handler, its CLI (``pathmod recorder OP``) and the access rules of ``pathmod secure``
(services/acl.py) all read them here.
"""

from __future__ import annotations

from typing import Literal, TypedDict

from .errors import ProtocolError
from .schema import conform

DEVICE_OPS = ("start", "stop", "pause", "resume", "mark", "discard")  # act on one device's episode
EPISODE_OPS = ("get", "export")  # read one stored episode
CONTROL_OPS = (*DEVICE_OPS, "list", *EPISODE_OPS)


def control_target(req: dict) -> str | None:
    """What a control request acts on: its device, its episode, or nothing (``list``)."""
    return req.get("device") if req.get("op") in DEVICE_OPS else req.get("episode") if req.get("op") in EPISODE_OPS else None


def check_control_key(key: str, control_key: str, req: dict) -> None:
    """A request sent to ``<control_key>/<op>[/<target>]`` must be that op on that target, so an
    access-control rule on the key (``pathmod secure``: an operator controls only its own
    devices) binds the payload too. Requests on the bare ``control_key`` are not checked."""
    key = str(key)
    if key == control_key:
        return
    tail = key[len(control_key) + 1:].split("/") if key.startswith(control_key + "/") else None
    target = control_target(req)
    if tail != [req["op"]] + ([target] if target is not None else []):
        raise ProtocolError("invalid_field", f"control request {req['op']!r} on {target!r} sent to key {key!r}, which names another")


class _Control(TypedDict, total=False):
    op: Literal[CONTROL_OPS]
    device: str
    episode: str


def decode_control(blob) -> dict:
    """``{"v":1, "op": one of CONTROL_OPS, "device"?: str, "episode"?: str, ...}``."""
    from .capture import MAX_SAMPLE_BYTES, _unpack  # msgpack and numpy only when a request comes
    m = _unpack(blob, MAX_SAMPLE_BYTES, "control request")
    op = m.get("op")
    if op not in CONTROL_OPS:  # named here, not as the schema's enum error: the one mistake a person makes
        raise ProtocolError("invalid_field", f"unknown control op {op!r} (one of {', '.join(CONTROL_OPS)})")
    conform(m, _Control, "control request")
    need = "device" if op in DEVICE_OPS else "episode" if op in EPISODE_OPS else None
    if need is not None and need not in m:
        raise ProtocolError("invalid_field", f"control op {op!r} needs a {need!r} string")
    return m
