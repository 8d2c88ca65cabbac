"""The repair service's answers by request id, so a retried request gets the same answer.

A client that lost a reply (its service vanished, its deadline passed) sends the same request
with the same id again; the service then answers from here without repairing again. The same id
with different bytes is a client bug and gets ``conflict``. Bounded by count and by bytes,
oldest use evicted first. Errors are never stored: a request that failed on ``busy`` may
succeed later. Not thread safe: the service calls it under its own lock.
"""

from __future__ import annotations

from collections import OrderedDict

from .net.keys import digest  # noqa: F401  (the fingerprint lives with the ids)
from .net.protocol import ProtocolError


class ReplyCache:
    """At most ``max_items`` answers and ``max_bytes`` of them, least recently used out first."""

    def __init__(self, max_items: int, max_bytes: int):
        self.max_items, self.max_bytes = max_items, max_bytes
        self._items: OrderedDict[str, tuple[bytes, bytes]] = OrderedDict()  # id -> (digest, answer)
        self.used_bytes = 0

    def __len__(self) -> int:
        return len(self._items)

    def get(self, request_id: str, fingerprint: bytes) -> bytes | None:
        """The stored answer for this request, None if there is none; ``conflict`` if the id was
        stored for a request with other bytes."""
        hit = self._items.get(request_id)
        if hit is None:
            return None
        if hit[0] != fingerprint:
            raise ProtocolError("conflict", f"request id {request_id!r} was used for a different request", request_id)
        self._items.move_to_end(request_id)
        return hit[1]

    def put(self, request_id: str, fingerprint: bytes, answer: bytes) -> None:
        old = self._items.pop(request_id, None)
        self.used_bytes += len(answer) - (len(old[1]) if old else 0)
        self._items[request_id] = (fingerprint, answer)
        while self._items and (len(self._items) > self.max_items or self.used_bytes > self.max_bytes):
            self.used_bytes -= len(self._items.popitem(last=False)[1][1])
