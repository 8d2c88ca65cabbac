"""Key expressions of the capture side (``prefix`` defaults to ``pathmod``)."""

from __future__ import annotations

import re

DEFAULT_PREFIX = "pathmod"
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def check_id(name: str, what: str = "id") -> str:
    """Device, recorder and episode ids are one key chunk: letters, digits, ``_ . -``."""
    if not isinstance(name, str) or not _ID.match(name):
        raise ValueError(f"{what} {name!r} must be 1-64 characters of letters, digits, '_', '.', '-'")
    return name


def teleop(prefix: str, device: str, leaf: str) -> str:
    """``<prefix>/teleop/<device>/<leaf>``; leaf: state, info, events, history, alive."""
    return f"{prefix}/teleop/{device}/{leaf}"


def recorder(prefix: str, rid: str, leaf: str) -> str:
    """``<prefix>/recorder/<id>/<leaf>``; leaf: control (and ``control/**``), status, alive."""
    return f"{prefix}/recorder/{rid}/{leaf}"


def control(prefix: str, rid: str, op: str, target: str | None = None) -> str:
    """``<prefix>/recorder/<id>/control/<op>[/<target>]``: one control request's key (the target
    is the device or episode it acts on), so access control can tell who may do what to whom."""
    return "/".join([recorder(prefix, rid, "control"), op, *([check_id(target, "target")] if target is not None else [])])


def paths(prefix: str, path_id: str = "*") -> str:
    return f"{prefix}/paths/{path_id}"


def repaired(prefix: str, path_id: str = "*") -> str:
    return f"{prefix}/repaired/{path_id}"


def chunk(key: str, index: int) -> str:
    return str(key).split("/")[index]
