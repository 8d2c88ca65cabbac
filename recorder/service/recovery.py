"""Gap recovery: sequence numbers a device's stream is missing, fetched from its history.

A sample beyond the next expected one opens a gap: a :class:`~recorder.service.table.GapRequest`,
sent ``recovery_delay`` after it opened (a late sample may still fill it) as a query to the
device's history queryable, retried ``recovery_retries`` times; what is still missing after that
is recorded as lost (a GAP record in the episode it falls in). The replies come back through the
writer thread's queue, so their samples are handled in order with the live ones.

A gap is asked for only once the writer has found zenoh's sample queue empty since the gap was
seen (``caught_up``). A device's info (its heartbeat's last sequence number, its closing "done")
and its token's loss come through callbacks and overtake the samples still waiting in that
queue; zenoh delivers one link's messages in order, so those samples are in the queue before the
info is. While a backlog held the writer (another session's 200 short episodes), the info opened
a "gap" of samples the recorder had but had not read, the device's history was gone when it was
asked, the gap was declared lost and the samples, read 12 ms later, were dropped as duplicates,
the stop among them (issue 23: ~400 of an operator's 3,001 samples, its episode interrupted 30 s
later). Past ``CATCH_UP_WAIT`` of a queue that never empties (an overloaded writer) it is asked anyway.
"""

from __future__ import annotations

import time
from typing import Callable

from services.net import capture as messages
from services.net.keys import Keys

from .table import GapRequest, Stream, StreamTable

CATCH_UP_WAIT = 10.0  # s a gap waits for the writer to catch up with its sample queue at most


def token_of(sample) -> bytes:
    """The device session's token a sample or reply carries (its zenoh attachment), b"" if none."""
    a = sample.attachment
    return b"" if a is None else a.to_bytes()[:64]


class GapRecovery:
    """History and info queries for what streams miss. Given: ``settings`` (recovery_delay,
    recovery_retries, recovery_timeout), ``session`` and ``keys`` (the queries), ``post`` (puts
    an item on the writer thread's queue: the replies), ``table`` (the streams: each one's
    ``missing`` and ``requests`` written), ``tally`` and the episode book (``declare_lost``,
    ``maybe_finish``). The samples of a reply go back to the intake (``samples``). Runs on the
    writer thread."""

    def __init__(self, settings, session, keys: Keys, post: Callable, table: StreamTable, tally, book):
        self.s, self.session, self.keys, self.post = settings, session, keys, post
        self.table, self.tally, self.book = table, tally, book

    def add_missing(self, st: Stream, lo: int, hi: int) -> None:
        st.missing.add(lo, hi)
        st.requests.append(GapRequest(lo, hi, due=time.monotonic() + self.s.recovery_delay))

    def request_now(self, st: Stream, lo: int, hi: int) -> None:
        """Ask for ``lo..hi`` (already in ``st.missing``) at the next tick (a resumed episode's holes)."""
        st.requests.append(GapRequest(lo, hi, due=time.monotonic()))

    def due(self, now: float, caught_up: float) -> None:
        """On the tick: send the requests whose time has come; ``caught_up``: when the writer
        last found the sample queue empty (a gap seen after it may be in the queue still)."""
        for st in list(self.table.streams.values()):
            for r in list(st.requests):
                if not r.in_flight and now >= r.due and (caught_up >= r.opened or now - r.opened > CATCH_UP_WAIT):
                    self.ask_history(st, r)

    def ask_history(self, st: Stream, r: GapRequest) -> None:
        import zenoh
        still = st.missing.span(r.lo, r.hi)
        if still is None:
            st.requests.remove(r)
            return
        r.lo, r.hi = still
        r.attempts += 1
        r.in_flight = True
        dev, put = st.device, self.post
        sel = f"{self.keys.teleop(dev, 'history')}?from={r.lo};to={r.hi}"
        handler = zenoh.handlers.Callback(lambda reply: put(("history", dev, reply, 0)),
                                          lambda: put(("history_done", dev, r, 0)))
        try:  # every reply counts: the device answers in batches on one key, which zenoh's default
            # consolidation would reduce to the last batch
            self.session.get(sel, handler, timeout=self.s.recovery_timeout, consolidation=zenoh.ConsolidationMode.NONE)
        except Exception as e:
            self.tally.errors.append(f"history query to {dev} failed: {e}")
            put(("history_done", dev, r, 0))

    def ask_info(self, dev: str) -> None:
        """Ask the device of a recovered episode for its info and last sequence number: after a
        restart that came when the device had finished (nothing live will come), the recorder
        still learns what it missed and fetches it from the device's history."""
        import zenoh
        put = self.post
        self.session.get(self.keys.teleop(dev, "info"), zenoh.handlers.Callback(
            lambda r: put(("info", r.ok.key_expr, r.ok.payload.to_bytes(), token_of(r.ok))) if r.ok is not None else None),
            timeout=self.s.recovery_timeout)

    def samples(self, dev: str, reply) -> tuple[Stream | None, list]:
        """The stream and the (sample, raw) pairs of one history reply; none from a session other
        than the one the device's stream is bound to (a fake queryable)."""
        if not reply.ok:
            return None, []
        st = self.table.streams.get(dev)
        if st is None or not self.table.from_source(st, token_of(reply.ok), live=False):
            return None, []
        try:
            raws = messages.decode_history(reply.ok.payload.to_bytes())
        except messages.ProtocolError as e:
            self.tally.error("rejected", f"history from {dev}: {e}")
            return None, []
        out = []
        for raw in raws:
            try:
                s = messages.decode_sample(raw)
            except messages.ProtocolError as e:
                self.tally.error("rejected", f"history sample from {dev}: {e}")
                continue
            if s["device"] == dev:
                out.append((s, raw))
        return st, out

    def on_history_done(self, dev: str, r: GapRequest, _) -> None:
        st = self.table.streams.get(dev)
        if st is None or r not in st.requests:
            return
        r.in_flight = False
        if not st.missing.any_in(r.lo, r.hi):
            st.requests.remove(r)
        elif r.attempts < self.s.recovery_retries:
            r.due = time.monotonic() + self.s.recovery_delay * 5 * r.attempts
        else:
            st.requests.remove(r)
            self.book.declare_lost(st, st.missing.within(r.lo, r.hi))
        for c in list(st.closing):
            self.book.maybe_finish(st, c)
