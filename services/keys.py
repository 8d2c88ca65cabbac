"""Key expressions of the pathmod zenoh network, all under one configurable prefix.

With the default prefix ``pathmod`` (docs/protocol.md has the full table)::

    pathmod/repair                      repair queryable, any service (complete: one answers)
    pathmod/repair/<service id>         repair queryable of one service (what the client uses)
    pathmod/paths/<path id>             recorded paths (path messages, published by the recorder)
    pathmod/repaired/<path id>          repaired paths (repair replies or errors, by the service)
    pathmod/alive/repair/<service id>   liveliness token of each repair service
    pathmod/status/repair/<service id>  status queryable of each repair service

Ids and the prefix are checked here so a request can never build a key with wildcards.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_PREFIX = "pathmod"

# one key chunk: no '/', no wildcard or selector characters ('*', '$', '?', '#')
_CHUNK = re.compile(r"^[A-Za-z0-9_.:@+=-]{1,128}$")


class KeyExprError(ValueError):
    """An id or prefix that cannot be used in a key expression."""


def check_chunk(value: str, what: str = "id") -> str:
    """``value`` if it is one safe key-expression chunk, else ValueError."""
    if not isinstance(value, str) or not _CHUNK.match(value) or value in (".", ".."):
        raise KeyExprError(f"{what} must be 1-128 characters from A-Z a-z 0-9 _ . : @ + = -, got {value!r}")
    return value


def check_prefix(prefix: str) -> str:
    if not isinstance(prefix, str) or not prefix:
        raise KeyExprError("key prefix must be a non-empty string")
    for chunk in prefix.split("/"):
        check_chunk(chunk, "key prefix chunk")
    return prefix


@dataclass(frozen=True)
class Keys:
    """Every key expression a service, client or recorder uses, from one prefix."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self):
        check_prefix(self.prefix)

    # repair service
    @property
    def repair(self) -> str:
        return f"{self.prefix}/repair"

    def repair_at(self, service_id: str) -> str:
        return f"{self.prefix}/repair/{check_chunk(service_id, 'service id')}"

    def alive(self, service_id: str, kind: str = "repair") -> str:
        return f"{self.prefix}/alive/{check_chunk(kind, 'service kind')}/{check_chunk(service_id, 'service id')}"

    def alive_all(self, kind: str = "repair") -> str:
        return f"{self.prefix}/alive/{check_chunk(kind, 'service kind')}/*"

    def status(self, service_id: str, kind: str = "repair") -> str:
        return f"{self.prefix}/status/{check_chunk(kind, 'service kind')}/{check_chunk(service_id, 'service id')}"

    def status_all(self, kind: str = "repair") -> str:
        return f"{self.prefix}/status/{check_chunk(kind, 'service kind')}/*"

    # recorded and repaired paths
    def paths(self, path_id: str) -> str:
        return f"{self.prefix}/paths/{check_chunk(path_id, 'path id')}"

    @property
    def paths_all(self) -> str:
        return f"{self.prefix}/paths/*"

    def repaired(self, path_id: str) -> str:
        return f"{self.prefix}/repaired/{check_chunk(path_id, 'path id')}"

    @property
    def repaired_all(self) -> str:
        return f"{self.prefix}/repaired/*"

    @staticmethod
    def last_chunk(key_expr) -> str:
        """The id at the end of a concrete key (e.g. the path id of ``pathmod/paths/<id>``)."""
        return str(key_expr).rsplit("/", 1)[-1]
