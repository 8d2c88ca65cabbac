"""A device channel that loses samples on purpose, for the tests of gap recovery: the product's
DeviceChannel has no such hook, this subclass overrides where samples reach the wire."""

from __future__ import annotations

from recorder.teleop import DeviceChannel


def lossy(drop=(), forget=(), info: bool = True) -> type:
    """A DeviceChannel class that never puts the sequence numbers in ``drop`` on the wire (still
    served from history), loses those in ``forget`` for good (neither put nor kept), and with
    ``info`` False never puts the opening info (the heartbeats still carry it)."""
    drop, forget = frozenset(drop), frozenset(forget)

    class LossyChannel(DeviceChannel):
        def _announce(self) -> None:
            if info:
                super()._announce()

        def _send(self, seq: int, raw: bytes) -> None:
            if seq in forget:
                return
            if seq in drop:
                self._history.append((seq, raw))
                return
            super()._send(seq, raw)

    return LossyChannel
