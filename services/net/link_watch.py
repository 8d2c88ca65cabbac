"""How often a session lost and regained its zenoh links: ``pathmod services`` and the
recorder's status show it, so a router restart (clients reconnect by themselves) is visible."""

from __future__ import annotations

import threading


class LinkWatch:
    """Counts the session's transports (to routers or peers) that closed and that opened again
    after one closed (``reconnects``), from zenoh's transport events."""

    def __init__(self, session):
        import zenoh
        self._put = zenoh.SampleKind.PUT
        self._lock = threading.Lock()
        self.open = 0  # transports up now
        self.lost = 0  # transports that closed
        self.reconnects = 0  # transports opened after one had closed
        self._listener = session.info.declare_transport_events_listener(self._on_event, history=True)

    def _on_event(self, ev) -> None:
        with self._lock:
            if ev.kind == self._put:
                self.open += 1
                self.reconnects += self.lost > 0
            else:
                self.open = max(0, self.open - 1)
                self.lost += 1

    def close(self) -> None:
        try:
            self._listener.undeclare()
        except Exception:
            pass
