"""Sample intake: each device's samples, info and liveliness as they arrive.

Per device the recorder tracks the sequence (recorder.service.table): a sample beyond the next
expected one opens a gap, fetched from the device's history (recorder.service.recovery); a
repeated sequence number is a duplicate (counted, not stored); a late one that fills a gap is out
of order (stored, counted). A new ``run`` (the device's start time) means the device restarted:
its sequence begins again. A sample goes to the episode that holds it (recorder.service.episodes),
or, outside any, to the stream's ring of idle samples (a start recovered late claims them).

A sample whose number was declared lost (its history gone, or the 10 s fallback) that comes
after all is taken like any other, its events too: dropped as a duplicate, a late stop left its
episode recording forever. It is counted ``recovered_late`` (lost goes down by one; its episode
counts it out of order, or recovered when from history); once its episode is finalised it stays
lost (``too_late``). Only a number already stored is a duplicate.

This is the recorder's hot path (every sample, thousands a second, on the writer thread): the
intake keeps direct references to what it uses, so a sample costs no more calls than it did
when the recorder was one class.
"""

from __future__ import annotations

import time

from services.net import capture as messages
from services.net.keys import Keys, check_id

from .. import episode_file as ef
from .episodes import Episode, EpisodeBook
from .gaps import Gaps
from .latency import LAT_BIN_US, LAT_BINS
from .recovery import GapRecovery
from .table import Stream, StreamTable

#: a sample this far beyond the last one is rejected, not taken as a gap: no device loses five
#: minutes at 1 kHz and comes back, and tracking that many missing numbers would cost memory
MAX_SEQ_JUMP = 300_000
#: samples seen before a device's info (it comes with the first, or within a second) fetched again
#: once it is here; a longer stretch (a recorder joining a long stream) is outside any episode
PRE_INFO_FETCH = 20_000
MAX_KEYS = 10_000  # key expressions whose device id is remembered (validated once)


class Intake:
    """Samples, info, liveliness and history replies in. Given: ``settings`` (max_held_bytes),
    ``tally`` (counters, errors), ``rx_hist`` (the bus's latency histogram: written), ``table``
    (the streams: found, made, bound, written), ``recovery`` (gaps opened, info asked), ``book``
    (episodes started, fed, stopped), ``live`` (the live repairs: fed) and ``store`` (the store's
    health: read; its ``held_bytes`` written while it cannot be written). Runs on the writer thread."""

    def __init__(self, settings, tally, rx_hist, table: StreamTable, recovery: GapRecovery, book: EpisodeBook,
                 live, store):
        self.s, self.tally, self.counters, self.rx_hist = settings, tally, tally.counters, rx_hist
        self.table, self.streams, self.recovery, self.book, self.live, self.store = (
            table, table.streams, recovery, book, live, store)
        self._key_dev: dict[str, str] = {}  # key expression -> validated device id

    # --- samples ---------------------------------------------------------------------------
    def on_sample_raw(self, key, payload: bytes, rx_ns: int, src: bytes = b"") -> None:
        self.counters["received"] += 1
        try:
            m = messages.decode_sample(payload)
            dev = self._key_dev.get(key)
            if dev is None:
                dev = check_id(Keys.chunk(key, -2), "device id")
                if len(self._key_dev) < MAX_KEYS:
                    self._key_dev[key] = dev
            if m["device"] != dev:
                raise messages.ProtocolError("invalid_field", f"sample from {m['device']!r} published on the key of {dev!r}")
        except (messages.ProtocolError, ValueError) as e:
            self.tally.error("rejected", f"{key}: {e}")
            return
        self.rx_hist[min(LAT_BINS - 1, max(0, (rx_ns - m["t_mono"]) // 1000 // LAT_BIN_US))] += 1
        self.on_sample(m, payload, live=True, src=src)

    def on_sample(self, m: dict, payload: bytes, live: bool, src: bytes = b"") -> None:
        try:
            st = self.table.get(m["device"], src)
        except ValueError as e:
            self.tally.error("rejected", str(e))
            return
        if not self.table.from_source(st, src, live):
            return
        st.last_rx = time.monotonic()
        st.alive = True
        seq = m["seq"]
        run = m.get("run")
        if run is not None and st.run is not None and run != st.run:
            if run < st.run:  # from a previous run of the device (a late history reply)
                self.counters["stale"] += 1
                return
            self._restart_stream(st, run)
        events = m["events"]
        for e in events:
            if e["event"] == "start" and isinstance(e.get("info"), dict):
                self._set_info(st, e["info"])
        if run is not None and st.run is None:
            st.run = run
        if st.info is None:
            # no episode can hold it before the device's info arrives (at most a second): track it,
            # to fetch from the device's history once the info is here (_set_info)
            self.counters["before_info"] += 1
            if st.pre_info is None:
                st.pre_info = [st.max_seq + 1, seq]
            st.pre_info[1] = max(st.pre_info[1], seq)
            st.max_seq = max(st.max_seq, seq)
            return
        dim = st.dim
        if len(m["q"]) != dim:
            self.tally.error("rejected", f"sample {seq} from {st.device}: configuration of dimension {len(m['q'])}, "
                                         f"its {st.info['space'].get('type')} space needs {dim}")
            return
        if live and st.episode is not None and st.episode.resume_deadline is not None:
            st.episode.resume_deadline = None  # the device of a recovered episode is back
        if seq > st.max_seq + MAX_SEQ_JUMP and st.max_seq >= 0:
            self.tally.error("rejected", f"sample {seq} from {st.device}: implausible jump from {st.max_seq}")
            return
        late = False
        if seq > st.max_seq + 1:
            self.recovery.add_missing(st, st.max_seq + 1, seq - 1)
        elif seq <= st.max_seq:
            if seq in st.missing:
                st.missing.discard(seq)
                if live:
                    self.counters["out_of_order"] += 1
                else:
                    self.counters["recovered"] += 1
            elif seq in st.lost:  # declared lost, and here after all
                st.lost.discard(seq)
                late = True
                self.counters["lost"] -= 1
                self.counters["recovered_late"] += 1
            elif seq in st.sealed:  # declared lost, and its episode finalised since: it stays lost
                st.sealed.discard(seq)
                self.counters["too_late"] += 1
                return
            else:
                if live:
                    self.counters["duplicates"] += 1
                    ep = st.episode_for(seq)
                    if ep:
                        ep.duplicates += 1
                return
        st.max_seq = max(st.max_seq, seq)
        ep = st.episode_for(seq)
        if ep is not None and not live and seq not in ep.received:
            ep.recovered += 1
        if ep is not None and live and seq < st.max_seq:
            ep.out_of_order += 1
        if late and ep is not None and ep.lost > 0:
            ep.lost -= 1  # (its GAP record stays: recorder.finalize counts what the file holds)
        book = self.book
        # a start opens an episode that holds this sample; the other events apply after it
        for e in events:
            if e["event"] == "start":
                if st.episode is not None and st.episode.holds(seq) and st.episode.s0 < seq:
                    book.stop(st, seq - 1)
                if (st.episode is None or st.episode.s0 != seq) and not book.replayed(st, seq):
                    book.new_episode(st, seq, source="device")
                ep = st.episode
        if ep is not None and ep.status != "discarded" and not ep.paused and seq not in ep.received:
            # (counted as stored once written: recorder.service.recorder's flush)
            if self.store.state == "ok" or self._hold(ep, seq, len(payload)):
                ep.writer.append(ef.SAMPLE, payload, m["t_mono"] if live else None)
                ep.received.add(seq)
            live_repairs = self.live
            if live_repairs.feeds:
                live_repairs.add(ep.id, seq, live_repairs.state_of(m), st.missing.__contains__)
            t = m["t_mono"]
            ep.t_first = t if ep.t_first is None else min(ep.t_first, t)
            ep.t_last = t if ep.t_last is None else max(ep.t_last, t)
        elif ep is None:
            st.idle.append((seq, payload))
        for e in events:
            if e["event"] != "start" and ep is not None and ep.status not in ("discarded", "finalizing"):
                if e["event"] == "stop" and ep.t_stop_ns is None:
                    ep.t_stop_ns = m["t_mono"]  # repair_ready_ms counts from the device's stop
                book.event(st, ep, e["event"], seq, e, source="device")
        if st.closing:
            for c in list(st.closing):
                book.maybe_finish(st, c)

    def _hold(self, ep: Episode, seq: int, size: int) -> bool:
        """While the store cannot be written: keep the sample in memory if the held bytes stay
        under ``max_held_bytes``; else it is lost, and counted so (a GAP record "disk full")."""
        store = self.store
        if store.held_bytes + size <= self.s.max_held_bytes:
            store.held_bytes += size
            return True
        ep.lost += 1
        self.counters["lost"] += 1
        self.counters["lost_disk_full"] += 1
        if ep.dropped and ep.dropped[-1][1] == seq - 1:
            ep.dropped[-1][1] = seq
        else:
            ep.dropped.append([seq, seq])
        return False

    def on_history(self, dev: str, reply, _) -> None:
        """One reply to a history query: its samples, as recovered ones."""
        st, samples = self.recovery.samples(dev, reply)
        for s, raw in samples:
            self.on_sample(s, raw, live=False, src=st.source)

    # --- info and liveliness ---------------------------------------------------------------
    def _set_info(self, st: Stream, info: dict) -> None:
        try:
            messages.check_info(info)
        except messages.ProtocolError as e:
            self.tally.error("rejected", f"info from {st.device}: {e}")
            return
        run = info.get("run")
        if st.run is not None and run is not None and run < st.run:
            return  # a late message from a previous run of this device (run is its start time)
        if st.run is not None and run is not None and run != st.run:
            self._restart_stream(st, run)
        st.run = run if run is not None else st.run
        st.use_info(info)
        if st.pre_info is not None:
            lo, hi = st.pre_info
            st.pre_info = None
            # what came before the info (and what was lost before it, say the start event: a new
            # session's first puts can go out before the recorder's subscription reaches it)
            if hi - lo < PRE_INFO_FETCH:
                self.recovery.add_missing(st, lo, hi)

    def _restart_stream(self, st: Stream, run: int) -> None:
        """The device restarted: its sequence begins again; an open episode ends, interrupted."""
        if st.episode is not None:
            self.book.interrupt(st)
        st.max_seq, st.requests, st.pre_info = -1, [], None
        st.missing, st.lost, st.sealed = Gaps(), Gaps(), Gaps()
        st.idle.clear()
        st.run = run
        self.counters["device_restarts"] += 1

    def _release(self, st: Stream) -> None:
        """The bound session is gone: the next session may bind at once. One already heard (a
        restarted device whose first samples were ignored) is asked what it sent meanwhile."""
        st.src_rx = float("-inf")
        if st.foreign:
            self.recovery.ask_info(st.device)

    def on_info(self, key, payload: bytes, src) -> None:
        src = src or b""
        try:
            m = messages.decode_info(payload)
            dev = Keys.chunk(key, -2)
            if m.get("device") != dev:
                raise messages.ProtocolError("invalid_field", "info device does not match its key")
        except (messages.ProtocolError, ValueError) as e:
            self.tally.error("rejected", f"{key}: {e}")
            return
        try:
            st = self.table.get(dev, src)
        except ValueError as e:
            self.tally.error("rejected", str(e))
            return
        if not self.table.from_source(st, src):
            return
        last = m.pop("seq", None)
        closed = m.pop("closed", False) is True
        if st.run is not None and m.get("run") is not None and m["run"] < st.run:
            return  # stale: from a previous run
        self._set_info(st, m)
        # heartbeat: the device's latest sequence number reveals a lost tail
        # (from the start, too, after a restart: a restarted device's first samples may have come
        # while the stream was still bound to its previous session)
        if isinstance(last, int) and st.max_seq < last <= st.max_seq + MAX_SEQ_JUMP and (
                st.max_seq >= 0 or (st.info is not None and last < PRE_INFO_FETCH)):
            self.recovery.add_missing(st, st.max_seq + 1, last)
            st.max_seq = last
        if closed:  # the bound session says it is done: the next session may bind at once
            st.closed = True
            self._release(st)
        ep = st.episode
        if ep is not None and ep.resume_deadline is not None and st.run == m.get("run"):
            ep.resume_deadline = None  # the device of a recovered episode answers: it is back

    def on_alive(self, key, alive: bool, _) -> None:
        dev = Keys.chunk(key)  # alive/teleop/<device>
        self.table.token(dev, alive)
        st = self.streams.get(dev)
        if st is not None:
            st.alive = alive
            if not alive:
                # the grace before an episode is given up counts from here, not from the last
                # sample: a partition goes silent long (zenoh's 10 s lease) before the token goes
                st.gone_at = time.monotonic()
                # the bound session's token is gone (zenoh drops a key's token only when its last
                # holder does, so another session cannot fake this): the next session may bind at
                # once; one already heard (a restarted device) is asked what it sent meanwhile
                self._release(st)
        if alive and st is not None and st.episode is not None and st.episode.resume_deadline is not None:
            self.recovery.ask_info(dev)
