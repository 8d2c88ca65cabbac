"""Streams: each device's samples as they arrive, and the bookkeeping of its sequence gaps.

Per device the recorder tracks the sequence: a sample beyond the next expected one opens a gap
(a :class:`GapRequest`), which is fetched from the device's history queryable (retried
``recovery_retries`` times); what is still missing after that is recorded as lost (a GAP record),
attributed to the episode it falls in. Repeated sequence numbers are duplicates (counted, not
stored); late ones that fill a gap are out of order (stored, counted). A new ``run`` (the
device's start time) means the device restarted: its sequence begins again.

:class:`Streams` is one part of :class:`recorder.service.Recorder` (a mixin over the writer
thread's state, so the per-sample path costs no more calls than one class did): it uses the
Recorder's ``s``, ``session``, ``q``, ``streams``, ``counters``, ``rx_hist``, ``_error`` and the
episode operations of :class:`recorder.service.episodes.Episodes`. Runs on the writer thread only.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from .. import episode_file as ef
from services.net.keys import Keys, check_id

from services.net import capture as messages
from .gaps import Gaps
from .latency import LAT_BIN_US, LAT_BINS

#: a sample this far beyond the last one is rejected, not taken as a gap: no device loses five
#: minutes at 1 kHz and comes back, and tracking that many missing numbers would cost memory
MAX_SEQ_JUMP = 300_000
MAX_DEVICES = 1000  # streams tracked at once (each keeps a small ring of recent samples)
#: streams one source (one device session's token) may hold at once: a flood from one session
#: fills its own share, not the table (the benchmark's eight devices per process each have a token)
MAX_PER_SOURCE = 64
#: a full table ends the recording of a device with no liveliness token (a real DeviceChannel
#: declares one before its first sample) once it has been silent this long, to make room
EVICT_SILENT = 0.5
#: device ids whose token the recorder holds as alive (a flood of tokens must not grow it forever)
MAX_TOKENS = 10 * MAX_DEVICES
#: samples seen before a device's info (it comes with the first, or within a second) fetched again
#: once it is here; a longer stretch (a recorder joining a long stream) is outside any episode
PRE_INFO_FETCH = 20_000

if TYPE_CHECKING:
    from .episodes import Episode


@dataclass(eq=False, slots=True)
class GapRequest:
    """Sequence numbers ``lo..hi`` (inclusive) to fetch from a device's history. Compared by
    identity: the writer finds the request a history reply answers by the object itself."""

    lo: int
    hi: int
    attempts: int = 0  # history queries sent so far
    due: float = 0.0  # time.monotonic() at which to send the next one
    in_flight: bool = False  # a query is out and its replies not finished


@dataclass
class Stream:
    device: str
    run: int | None = None
    info: dict | None = None
    max_seq: int = -1
    missing: Gaps = field(default_factory=Gaps)  # ranges, never one entry per number
    requests: list[GapRequest] = field(default_factory=list)
    # the last samples outside any episode, (seq, raw): a start event recovered late claims them
    idle: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2048))
    episode: Episode | None = None
    closing: list = field(default_factory=list)
    alive: bool = True
    last_rx: float = 0.0
    dim: int = 7  # configuration size of the device's space (set with info)
    pre_info: list | None = None  # [lo, hi]: sequence numbers seen (and not stored) before the info
    source: bytes | None = None  # the token of the device session this stream is bound to
    src_rx: float = 0.0  # time.monotonic() of the last message from that source
    foreign: int = 0  # messages from other sources, ignored
    closed: bool = False  # the bound session said it is done (its closing heartbeat)
    gone_at: float = 0.0  # time.monotonic() its liveliness token went (a resume's grace counts from it)

    def use_info(self, info: dict) -> None:
        self.info = info
        sp = info["space"]
        self.dim = len(sp.get("low", ())) if sp.get("type") == "joints" else 7


def _token(sample) -> bytes:
    """The device session's token a sample or reply carries (its zenoh attachment), b"" if none."""
    a = sample.attachment
    return b"" if a is None else a.to_bytes()[:64]


class Streams:
    """Sample intake, device info and liveliness, gap requests and history replies."""

    # --- samples ---------------------------------------------------------------------------
    def _on_sample_raw(self, key, payload: bytes, rx_ns: int, src: bytes = b"") -> None:
        self.counters["received"] += 1
        try:
            m = messages.decode_sample(payload)
            dev = self._key_dev.get(key)
            if dev is None:
                dev = check_id(Keys.chunk(key, -2), "device id")
                if len(self._key_dev) < 10_000:
                    self._key_dev[key] = dev
            if m["device"] != dev:
                raise messages.ProtocolError("invalid_field", f"sample from {m['device']!r} published on the key of {dev!r}")
        except (messages.ProtocolError, ValueError) as e:
            self._error("rejected", f"{key}: {e}")
            return
        self.rx_hist[min(LAT_BINS - 1, max(0, (rx_ns - m["t_mono"]) // 1000 // LAT_BIN_US))] += 1
        self._on_sample(m, payload, live=True, src=src)

    # --- identities: whose work the finisher's fair queues hold (recorder.service.fair) ---------------
    def _identity(self, st: Stream) -> str:
        return self._identity_of_device(st.device, st.source)

    def _owner(self, device: str) -> str | None:
        """The user a device id belongs to when the router enforces NAME.<...> (secure mode)."""
        return device.split(".", 1)[0] if self.s.identity == "owner" and "." in device else None

    def _identity_of_device(self, device: str, source: bytes | None = None) -> str:
        """``user:<name>`` for ``<name>.<...>`` device ids when the router enforces that naming
        (``identity="owner"``, secure mode); else ``session:<token>``, the device session the
        stream is bound to (open mode: a session that forges a new token per device id gets a
        share per token, within MAX_PER_SOURCE and MAX_DEVICES)."""
        if self.s.identity == "owner" and "." in device:
            return "user:" + device.split(".", 1)[0]
        if source is None:
            st = self.streams.get(device)
            source = st.source if st is not None else None
        return "session:" + source.hex() if source else "device:" + device

    # --- sources: a stream is bound to the session that announced it ------------------------
    def _stream(self, dev: str, src: bytes | None = None) -> Stream:
        """The stream of ``dev``, made (bound to ``src``; None: the first source heard, for an
        episode recovered from the store) if new."""
        st = self.streams.get(dev)
        if st is None:
            if self._per_source[src] >= MAX_PER_SOURCE:
                raise ValueError(f"too many devices ({MAX_PER_SOURCE}) from one session; not tracking {dev!r}")
            owner = self._owner(dev)
            if owner is not None and self._per_owner[owner] >= MAX_PER_SOURCE:
                # one user's 1,000 NAME.* ids filled the table and locked another out (issue 23)
                raise ValueError(f"too many devices ({MAX_PER_SOURCE}) of user {owner!r}; not tracking {dev!r}")
            if len(self.streams) >= MAX_DEVICES and not self._evict_idle():
                raise ValueError(f"too many devices ({MAX_DEVICES}) recording; not tracking {dev!r}")
            st = self.streams[dev] = Stream(dev, source=src, src_rx=time.monotonic())
            self._per_source[src] += 1
            if owner is not None:
                self._per_owner[owner] += 1
        return st

    def _from_source(self, st: Stream, src: bytes, live: bool = True) -> bool:
        """Whether a message from ``src`` may act on ``st``. Only the bound session's messages
        do; another session takes the device id over only once the bound one has been silent
        for ``rebind_after`` seconds (a device that restarted has a new session). The rest are
        counted (``foreign``) and ignored, so a forged newer ``run`` or far sequence number
        never ends an episode or displaces real samples."""
        now = time.monotonic()
        if src == st.source:
            st.src_rx = now
            st.closed = False
            return True
        if st.source is None or (live and now - st.src_rx > self.s.rebind_after):
            st.closed = False
            self._per_source[st.source] -= 1
            self._per_source[src] += 1
            self.counters["rebinds"] += st.source is not None
            st.source, st.src_rx = src, now
            return True
        st.foreign += 1
        self.counters["foreign"] += 1
        if st.foreign == 1 or st.foreign % 1000 == 0:
            self.errors.append(f"{st.foreign} message(s) for {st.device} from a session other than the one "
                               "it is bound to: ignored")
        return False

    def _release(self, st: Stream) -> None:
        """The bound session is gone: the next session may bind at once. One already heard (a
        restarted device whose first samples were ignored) is asked what it sent meanwhile."""
        st.src_rx = float("-inf")
        if st.foreign:
            self._ask_info(st.device)

    def _evict_idle(self) -> bool:
        """Make room in a full table: drop the longest-silent stream with nothing to record; else
        end the recording (interrupted: stored and finalised, never discarded) of the longest-
        silent device that holds no liveliness token and has been silent ``EVICT_SILENT`` s,
        which no real device is (a flood of started episodes under fresh device ids), or that
        has been silent ``device_expiry`` s, token or not."""
        idle = [st for st in self.streams.values() if st.episode is None and not st.closing]
        if idle:
            self._drop_stream(min(idle, key=lambda st: st.last_rx))
            return True
        now = time.monotonic()
        # a real device sends every tick: one silent this long with its token up is hung (or
        # a flood that declared tokens too)
        orphans = sorted((st for st in self.streams.values() if st.episode is not None and (
            now - st.last_rx > self.s.device_expiry or st.device not in self._tokens and now - st.last_rx > EVICT_SILENT)),
            key=lambda st: st.last_rx)
        for st in orphans[:8]:  # one whose episode finishes at once (nothing missing) frees its place
            self._stop_episode(st, st.max_seq, interrupted=True)
            self.counters["evicted_episodes"] += 1
            if st.closing:
                continue
            self._drop_stream(st)
            if self.counters["evicted_episodes"] == 1 or self.counters["evicted_episodes"] % 1000 == 0:
                self.errors.append(f"table full: ended {self.counters['evicted_episodes']} silent recording(s) "
                                   "(no liveliness token, or silent for device_expiry) to make room")
            return True
        return False

    def _drop_stream(self, st: Stream) -> None:
        del self.streams[st.device]
        self._per_source[st.source] -= 1
        if self._per_source[st.source] <= 0:
            del self._per_source[st.source]
        owner = self._owner(st.device)
        if owner is not None:
            self._per_owner[owner] -= 1
            if self._per_owner[owner] <= 0:
                del self._per_owner[owner]
        self.counters["expired"] += 1

    def _expire_idle(self, now: float) -> None:
        """Forget devices silent for ``device_expiry`` seconds with nothing open, and end the
        episodes of devices silent ``episode_idle_expiry`` seconds (on the tick): a started
        episode nobody sends to is a descriptor, memory and a table place held for nothing (a
        flood's never-ending starts). Ended interrupted: stored and finalised, never discarded."""
        for st in list(self.streams.values()):
            if (st.episode is not None and not st.requests and st.episode.resume_deadline is None
                    and now - st.last_rx > self.s.episode_idle_expiry):
                self._stop_episode(st, st.max_seq, interrupted=True)
                self.counters["idle_episodes_ended"] += 1
        for st in list(self.streams.values()):
            if (st.episode is None and not st.closing and not st.requests
                    and now - max(st.last_rx, st.src_rx) > self.s.device_expiry):
                self._drop_stream(st)

    def _on_sample(self, m: dict, payload: bytes, live: bool, src: bytes = b"") -> None:
        try:
            st = self._stream(m["device"], src)
        except ValueError as e:
            self._error("rejected", str(e))
            return
        if not self._from_source(st, src, live):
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
            self._error("rejected", f"sample {seq} from {st.device}: configuration of dimension {len(m['q'])}, "
                                    f"its {st.info['space'].get('type')} space needs {dim}")
            return
        if live and st.episode is not None and st.episode.resume_deadline is not None:
            st.episode.resume_deadline = None  # the device of a recovered episode is back
        if seq > st.max_seq + MAX_SEQ_JUMP and st.max_seq >= 0:
            self._error("rejected", f"sample {seq} from {st.device}: implausible jump from {st.max_seq}")
            return
        if seq > st.max_seq + 1:
            self._add_missing(st, st.max_seq + 1, seq - 1)
        elif seq <= st.max_seq:
            if seq in st.missing:
                st.missing.discard(seq)
                if live:
                    self.counters["out_of_order"] += 1
                else:
                    self.counters["recovered"] += 1
            else:
                if live:
                    self.counters["duplicates"] += 1
                    ep = self._episode_for(st, seq)
                    if ep:
                        ep.duplicates += 1
                return
        st.max_seq = max(st.max_seq, seq)
        ep = self._episode_for(st, seq)
        if ep is not None and not live and seq not in ep.received:
            ep.recovered += 1
        if ep is not None and live and seq < st.max_seq:
            ep.out_of_order += 1
        # a start opens an episode that holds this sample; the other events apply after it
        for e in events:
            if e["event"] == "start":
                if st.episode is not None and st.episode.holds(seq) and st.episode.s0 < seq:
                    self._stop_episode(st, seq - 1)
                if (st.episode is None or st.episode.s0 != seq) and not self._replayed(st, seq):
                    self._new_episode(st, seq, source="device")
                ep = st.episode
        if ep is not None and ep.status != "discarded" and not ep.paused and seq not in ep.received:
            # (counted as stored once written: recorder.service._flush_all)
            if self.store_state == "ok" or self._hold(ep, seq, len(payload)):
                ep.writer.append(ef.SAMPLE, payload, m["t_mono"] if live else None)
                ep.received.add(seq)
            if self.live.feeds:
                self.live.add(ep.id, seq, self.live.state_of(m), st.missing.__contains__)
            t = m["t_mono"]
            ep.t_first = t if ep.t_first is None else min(ep.t_first, t)
            ep.t_last = t if ep.t_last is None else max(ep.t_last, t)
        elif ep is None:
            st.idle.append((seq, payload))
        for e in events:
            if e["event"] != "start" and ep is not None and ep.status not in ("discarded", "finalizing"):
                if e["event"] == "stop" and ep.t_stop_ns is None:
                    ep.t_stop_ns = m["t_mono"]  # repair_ready_ms counts from the device's stop
                self._episode_event(st, ep, e["event"], seq, e, source="device")
        if st.closing:
            for c in list(st.closing):
                self._maybe_finish(st, c)

    def _hold(self, ep: Episode, seq: int, size: int) -> bool:
        """While the store cannot be written: keep the sample in memory if the held bytes stay
        under ``max_held_bytes``; else it is lost, and counted so (a GAP record "disk full")."""
        if self._held_bytes + size <= self.s.max_held_bytes:
            self._held_bytes += size
            return True
        ep.lost += 1
        self.counters["lost"] += 1
        self.counters["lost_disk_full"] += 1
        if ep.dropped and ep.dropped[-1][1] == seq - 1:
            ep.dropped[-1][1] = seq
        else:
            ep.dropped.append([seq, seq])
        return False

    def _replayed(self, st: Stream, seq: int) -> bool:
        """Whether an episode of this device run already began at ``seq`` (a replayed start)."""
        key = (st.device, st.run, seq)
        if st.run is not None and key in self._starts:
            self.counters["replayed_starts"] += 1
            if self.counters["replayed_starts"] == 1 or self.counters["replayed_starts"] % 1000 == 0:
                self.errors.append(f"start of {st.device} at {seq} (run {st.run}) replayed: that episode exists "
                                   f"({self._starts[key]}); not started again")
            return True
        return False

    def _episode_for(self, st: Stream, seq: int) -> Episode | None:
        for ep in [st.episode, *st.closing]:
            if ep is not None and ep.holds(seq):
                return ep
        return None

    def _set_info(self, st: Stream, info: dict) -> None:
        try:
            messages.check_info(info)
        except messages.ProtocolError as e:
            self._error("rejected", f"info from {st.device}: {e}")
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
                self._add_missing(st, lo, hi)

    def _restart_stream(self, st: Stream, run: int) -> None:
        """The device restarted: its sequence begins again; an open episode ends, interrupted."""
        if st.episode is not None:
            self._stop_episode(st, st.max_seq, interrupted=True)
        st.max_seq, st.requests, st.pre_info = -1, [], None
        st.missing = Gaps()
        st.idle.clear()
        st.run = run
        self.counters["device_restarts"] += 1

    def _on_info(self, key, payload: bytes, src) -> None:
        src = src or b""
        try:
            m = messages.decode_info(payload)
            dev = Keys.chunk(key, -2)
            if m.get("device") != dev:
                raise messages.ProtocolError("invalid_field", "info device does not match its key")
        except (messages.ProtocolError, ValueError) as e:
            self._error("rejected", f"{key}: {e}")
            return
        try:
            st = self._stream(dev, src)
        except ValueError as e:
            self._error("rejected", str(e))
            return
        if not self._from_source(st, src):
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
            self._add_missing(st, st.max_seq + 1, last)
            st.max_seq = last
        if closed:  # the bound session says it is done: the next session may bind at once
            st.closed = True
            self._release(st)
        ep = st.episode
        if ep is not None and ep.resume_deadline is not None and st.run == m.get("run"):
            ep.resume_deadline = None  # the device of a recovered episode answers: it is back

    def _on_alive(self, key, alive: bool, _) -> None:
        dev = Keys.chunk(key)  # alive/teleop/<device>
        if not alive:
            self._tokens.discard(dev)
        elif len(self._tokens) < MAX_TOKENS:
            self._tokens.add(dev)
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
            self._ask_info(dev)

    def _ask_info(self, dev: str) -> None:
        """Ask the device of a recovered episode for its info and last sequence number: after a
        restart that came when the device had finished (nothing live will come), the recorder
        still learns what it missed and fetches it from the device's history."""
        import zenoh
        put = self.q.put
        self.session.get(self.keys.teleop(dev, "info"), zenoh.handlers.Callback(
            lambda r: put(("info", r.ok.key_expr, r.ok.payload.to_bytes(), _token(r.ok))) if r.ok is not None else None),
            timeout=self.s.recovery_timeout)

    # --- gaps and recovery -----------------------------------------------------------------
    def _add_missing(self, st: Stream, lo: int, hi: int) -> None:
        st.missing.add(lo, hi)
        st.requests.append(GapRequest(lo, hi, due=time.monotonic() + self.s.recovery_delay))

    def _ask_history(self, st: Stream, r: GapRequest) -> None:
        import zenoh
        still = st.missing.span(r.lo, r.hi)
        if still is None:
            st.requests.remove(r)
            return
        r.lo, r.hi = still
        r.attempts += 1
        r.in_flight = True
        dev, put = st.device, self.q.put
        sel = f"{self.keys.teleop(dev, 'history')}?from={r.lo};to={r.hi}"
        handler = zenoh.handlers.Callback(lambda reply: put(("history", dev, reply, 0)),
                                          lambda: put(("history_done", dev, r, 0)))
        try:  # every reply counts: the device answers in batches on one key, which zenoh's default
            # consolidation would reduce to the last batch
            self.session.get(sel, handler, timeout=self.s.recovery_timeout, consolidation=zenoh.ConsolidationMode.NONE)
        except Exception as e:
            self.errors.append(f"history query to {dev} failed: {e}")
            put(("history_done", dev, r, 0))

    def _on_history(self, dev: str, reply, _) -> None:
        if not reply.ok:
            return
        st = self.streams.get(dev)
        if st is None or not self._from_source(st, _token(reply.ok), live=False):
            return  # a history reply from another session than the device's (a fake queryable)
        try:
            raws = messages.decode_history(reply.ok.payload.to_bytes())
        except messages.ProtocolError as e:
            self._error("rejected", f"history from {dev}: {e}")
            return
        for raw in raws:
            try:
                s = messages.decode_sample(raw)
            except messages.ProtocolError as e:
                self._error("rejected", f"history sample from {dev}: {e}")
                continue
            if s["device"] == dev:
                self._on_sample(s, raw, live=False, src=st.source)

    def _on_history_done(self, dev: str, r: GapRequest, _) -> None:
        st = self.streams.get(dev)
        if st is None or r not in st.requests:
            return
        r.in_flight = False
        if not st.missing.any_in(r.lo, r.hi):
            st.requests.remove(r)
        elif r.attempts < self.s.recovery_retries:
            r.due = time.monotonic() + self.s.recovery_delay * 5 * r.attempts
        else:
            st.requests.remove(r)
            self._declare_lost(st, st.missing.within(r.lo, r.hi))
        for c in list(st.closing):
            self._maybe_finish(st, c)

    def _declare_lost(self, st: Stream, runs: list[tuple[int, int]]) -> None:
        """``runs`` (inclusive ranges) will never come: lost, each a GAP record in its episode."""
        for lo, hi in runs:
            st.missing.remove(lo, hi)
            self.counters["lost"] += hi - lo + 1
        for lo, hi in runs:
            for ep in [st.episode, *st.closing]:
                if ep is None:
                    continue
                a, b = max(lo, ep.s0), hi if ep.s1 is None else min(hi, ep.s1)
                if a <= b:
                    self.live.skip(ep.id, a, b, st.missing.__contains__)
                    ep.lost += b - a + 1
                    ep.writer.append_map(ef.GAP, {"from": a, "to": b, "after_retries": self.s.recovery_retries})
