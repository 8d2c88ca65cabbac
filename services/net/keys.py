"""Key expressions of the whole pathmod zenoh network (recorder, devices, repair services), all
under one configurable prefix, and the one rule for the ids in them.

With the default prefix ``pathmod`` (docs/protocol.md has the full table)::

    pathmod/teleop/<device id>/<leaf>   a device: state, info, events, history (recorder/teleop/publisher.py)
    pathmod/recorder/<id>/<leaf>        a recorder: status, control (and control/<op>[/<target>])
    pathmod/repair                      repair queryable, any service (complete: one answers)
    pathmod/repair/<service id>         repair queryable of one service
    pathmod/repair/<service id>/<who>   the same, naming the sender (what the client uses)
    pathmod/status/repair/<service id>  status queryable of each repair service
    pathmod/paths/<path id>             recorded paths (path messages, published by the recorder)
    pathmod/repaired/<path id>          repaired paths (repair replies or errors, by the service)
    pathmod/alive/<kind>/<id>           liveliness token of everything alive, one layout:
                                        kind ``teleop`` (devices), ``recorder``, ``repair``

Every id (device, recorder, episode, path, service) follows one rule, ``check_id``: it becomes a
key chunk *and*, for episodes, a directory name, so it must be one safe path segment as well as
free of key-expression wildcards. Checking here means no message can build a key with
wildcards or a file name outside the store.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

DEFAULT_PREFIX = "pathmod"

#: one id: letters, digits, '_', '.', '-' (no '/', no wildcard or selector characters
#: '* $ ? #', nothing a shell or a file system reads specially), and not '.' or '..'
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,128}$")
ID_RULE = "1-128 characters from A-Z a-z 0-9 _ . - (and not '.' or '..')"

#: an id position of a key *pattern* (``Keys(prefix, patterns=True)``): wildcards allowed, no '/'
_PATTERN = re.compile(r"^[A-Za-z0-9_.$*-]{1,128}$")

#: what holds a liveliness token, in ``<prefix>/alive/<kind>/<id>``
KINDS = ("teleop", "recorder", "repair")


class KeyExprError(ValueError):
    """An id or prefix that cannot be used in a key expression."""


def check_id(value: str, what: str = "id") -> str:
    """``value`` if it is a valid id (one safe key chunk and path segment), else KeyExprError."""
    # fullmatch: "$" also matches before a final newline, so match() let "alice\n" through
    if not isinstance(value, str) or not _ID.fullmatch(value) or value in (".", ".."):
        raise KeyExprError(f"{what} must be {ID_RULE}, got {value!r}")
    return value


def check_prefix(prefix: str) -> str:
    if not isinstance(prefix, str) or not prefix:
        raise KeyExprError("key prefix must be a non-empty string")
    for chunk in prefix.split("/"):
        check_id(chunk, "key prefix chunk")
    return prefix


def _kind(kind: str) -> str:
    if kind not in KINDS:
        raise KeyExprError(f"liveliness kind must be one of {', '.join(KINDS)}, got {kind!r}")
    return kind


@dataclass(frozen=True)
class Keys:
    """Every key expression a device, recorder, service or client uses, from one prefix.

    ``patterns=True`` lets an id position hold a wildcard chunk (``*``, ``alice.$*``): for
    access-control rules (services/acl.py) and subscriptions, never for ids read off the wire.
    """

    prefix: str = DEFAULT_PREFIX
    patterns: bool = False

    def __post_init__(self):
        check_prefix(self.prefix)

    def _id(self, value: str, what: str) -> str:
        if self.patterns and isinstance(value, str) and _PATTERN.fullmatch(value):
            return value
        return check_id(value, what)

    # liveliness: one layout for everything
    def alive(self, id_: str, kind: str = "repair") -> str:
        return f"{self.prefix}/alive/{_kind(kind)}/{self._id(id_, f'{kind} id')}"

    def alive_all(self, kind: str = "repair") -> str:
        return f"{self.prefix}/alive/{_kind(kind)}/*"

    # devices and recorders
    def teleop(self, device: str, leaf: str) -> str:
        """``<prefix>/teleop/<device>/<leaf>``; leaf: state, info, events, history."""
        return f"{self.prefix}/teleop/{self._id(device, 'device id')}/{leaf}"

    def teleop_all(self, leaf: str) -> str:
        return f"{self.prefix}/teleop/*/{leaf}"

    def recorder(self, recorder_id: str, leaf: str) -> str:
        """``<prefix>/recorder/<id>/<leaf>``; leaf: control (the recorder serves ``control/**``), status."""
        return f"{self.prefix}/recorder/{self._id(recorder_id, 'recorder id')}/{leaf}"

    def control(self, recorder_id: str, op: str, target: str | None = None) -> str:
        """``<prefix>/recorder/<id>/control/<op>[/<target>]``: one control request's key (the
        target is the device or episode it acts on), so access control can tell who may do what
        to whom."""
        key = f"{self.recorder(recorder_id, 'control')}/{self._id(op, 'control op')}"
        return key if target is None else f"{key}/{self._id(target, 'target')}"

    # repair service
    @property
    def repair(self) -> str:
        return f"{self.prefix}/repair"

    def repair_at(self, service_id: str) -> str:
        return f"{self.prefix}/repair/{self._id(service_id, 'service id')}"

    def repair_by(self, service_id: str, identity: str) -> str:
        """``<prefix>/repair/<service id>/<identity>``: a request that names its sender (the
        service queues fairly per identity; the router's ACL ties the name to the operator)."""
        return f"{self.repair_at(service_id)}/{self._id(identity, 'identity')}"

    def status(self, service_id: str) -> str:
        return f"{self.prefix}/status/repair/{self._id(service_id, 'service id')}"

    def status_all(self) -> str:
        return f"{self.prefix}/status/repair/*"

    # recorded and repaired paths
    def paths(self, path_id: str) -> str:
        return f"{self.prefix}/paths/{self._id(path_id, 'path id')}"

    @property
    def paths_all(self) -> str:
        return f"{self.prefix}/paths/*"

    def repaired(self, path_id: str) -> str:
        return f"{self.prefix}/repaired/{self._id(path_id, 'path id')}"

    @property
    def repaired_all(self) -> str:
        return f"{self.prefix}/repaired/*"

    @staticmethod
    def chunk(key_expr, index: int = -1) -> str:
        """One chunk of a concrete key: -1 is the id of ``alive/<kind>/<id>``, ``paths/<id>`` and
        ``repaired/<id>``; -2 the device of ``teleop/<device>/<leaf>``."""
        return str(key_expr).split("/")[index]


def digest(payload: bytes) -> bytes:
    """Fingerprint of a request, to tell a retry from a reused id (a client bug, not an attack:
    crc32 and length are enough, and cost a tenth of a cryptographic hash on a 56 kB path)."""
    return len(payload).to_bytes(8, "little") + zlib.crc32(payload).to_bytes(4, "little")
