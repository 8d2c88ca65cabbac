"""The recorder service: every device's samples -> durable episode files -> paths for repair.

Threads: samples wait in zenoh's own FIFO and other messages are enqueued by small callbacks;
one *writer* thread drains both and owns all state (streams, episodes,
files) and does the decoding, gap bookkeeping, writing and flushing, so no state is shared;
a *finisher* thread turns closed episodes into paths, stores them and publishes them (reading a
long episode back must not delay other devices' writes). Control requests are answered by the
writer thread in order with the samples, so "stop" means "after the last sample seen".

Per device the recorder tracks the sequence: a sample beyond the next expected one opens a gap,
which is fetched from the device's history queryable (retried ``recovery_retries`` times);
what is still missing after that is recorded as lost (a GAP record), attributed to the episode
it falls in. Repeated sequence numbers are duplicates (counted, not stored); late ones that
fill a gap are out of order (stored, counted).

Files (docs/recorder.md): ``<store>/<episode>/episode.rec`` (append-only, see episode_file),
``recorded.msgpack`` / ``recorded.npy`` (the finalised path), ``repaired.msgpack`` /
``repaired.npy`` (when the repair service answers), ``summary.json``.
"""

from __future__ import annotations

import collections
import json
import os
import queue
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from . import episode_file as ef
from . import keys, messages
from .finalize import episode_path, load_episode

LAT_BIN_US = 100  # latency histogram: 0.1 ms bins up to 10 s
LAT_BIN_NS = LAT_BIN_US * 1000
LAT_BINS = 100_000
SAMPLE_QUEUE = 200_000  # samples waiting for the writer; when full, zenoh pushes back on the publishers
IDLE_SLEEP = (0.0005, 0.02)  # the writer's poll period when nothing arrives: streaming, silent
DRAIN_BATCH = 64  # samples handled between writes while catching up (a few ms of work)
#: a sample this far beyond the last one is rejected, not taken as a gap: no device loses five
#: minutes at 1 kHz and comes back, and tracking that many missing numbers would cost memory
MAX_SEQ_JUMP = 300_000
MAX_DEVICES = 1000  # streams tracked at once (each keeps a small ring of recent samples)


def hist_percentile_ms(hist: np.ndarray, pct: float) -> float | None:
    """The ``pct``-th percentile (upper bin edge, ms) of a latency histogram of LAT_BIN_US bins."""
    total = int(hist.sum())
    if not total:
        return None
    k = int(np.searchsorted(np.cumsum(hist), pct / 100.0 * total))
    return (k + 1) * LAT_BIN_US / 1000.0


class SeqSet:
    """The sequence numbers an episode holds, one bit each from the episode's first (``base``)."""

    def __init__(self, base: int, seqs=()):
        self.base, self.bits, self.n = base, bytearray(), 0
        for q in seqs:
            self.add(int(q))

    def add(self, seq: int) -> None:
        i = seq - self.base
        if i < 0:
            raise ValueError("sequence number before the episode")
        byte, bit = i >> 3, 1 << (i & 7)
        if byte >= len(self.bits):
            self.bits.extend(bytes(max(byte + 1 - len(self.bits), len(self.bits), 1024)))
        if not self.bits[byte] & bit:
            self.bits[byte] |= bit
            self.n += 1

    def __contains__(self, seq: int) -> bool:
        i = seq - self.base
        return 0 <= i and (i >> 3) < len(self.bits) and bool(self.bits[i >> 3] & (1 << (i & 7)))

    def __len__(self) -> int:
        return self.n


@dataclass(frozen=True)
class RecorderSettings:
    store: str
    prefix: str = keys.DEFAULT_PREFIX
    recorder_id: str = "main"
    flush_interval: float = 0.005  # the longest a received record waits in memory (bounded data at risk)
    write_each_batch: bool = True  # write after every batch of samples handled (lower latency, more writes)
    fsync: bool = False  # also fsync on every flush
    spacing: float | str | None = "auto"  # resample on stop: "auto" (the scene's resolution), a number, or None
    recovery_delay: float = 0.01  # wait before asking for a gap (a late sample may still come)
    recovery_retries: int = 3
    recovery_timeout: float = 1.0
    resume_timeout: float = 5.0  # an interrupted episode whose device does not come back is finalised
    republish_interval: float = 10.0  # re-publish a path not yet repaired, this often
    republish_count: int = 3
    publish: bool = True  # publish finalised paths for repair


@dataclass
class Episode:
    id: str
    device: str
    dir: str
    writer: ef.EpisodeWriter
    info: dict
    s0: int
    s1: int | None = None
    received: SeqSet | None = None

    def __post_init__(self):
        if self.received is None:
            self.received = SeqSet(self.s0)
    paused: bool = False
    interrupted: bool = False
    status: str = "recording"  # recording | paused | closing | finalizing | done | discarded | interrupted
    duplicates: int = 0
    out_of_order: int = 0
    recovered: int = 0
    lost: int = 0
    marks: int = 0
    resume_deadline: float | None = None
    t_first: int | None = None  # device stamps (ns) of the earliest and latest stored samples
    t_last: int | None = None

    def holds(self, seq: int) -> bool:
        return seq >= self.s0 and (self.s1 is None or seq <= self.s1)

    def brief(self) -> dict:
        return {"episode": self.id, "device": self.device, "status": "paused" if self.paused else self.status,
                "samples": len(self.received), "s0": self.s0, "s1": self.s1, "lost": self.lost,
                "duplicates": self.duplicates, "out_of_order": self.out_of_order, "recovered": self.recovered,
                "interrupted": self.interrupted, "scene": self.info.get("scene"),
                "rate_nominal_hz": self.info.get("rate_hz"), "rate_achieved_hz": self.rate()}

    def rate(self) -> float | None:
        """A live estimate (pauses count as time; the finished path's metadata excludes them)."""
        if self.t_first is None or self.t_last is None or self.t_last <= self.t_first:
            return None
        return (len(self.received) - 1) / ((self.t_last - self.t_first) / 1e9)


@dataclass
class Stream:
    device: str
    run: int | None = None
    info: dict | None = None
    max_seq: int = -1
    missing: set = field(default_factory=set)
    requests: list = field(default_factory=list)  # [lo, hi, attempts, due, in_flight]
    # the last samples outside any episode, (seq, raw): a start event recovered late claims them
    idle: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2048))
    episode: Episode | None = None
    closing: list = field(default_factory=list)
    alive: bool = True
    last_rx: float = 0.0
    dim: int = 7  # configuration size of the device's space (set with info)

    def use_info(self, info: dict) -> None:
        self.info = info
        sp = info["space"]
        self.dim = len(sp.get("low", ())) if sp.get("type") == "joints" else 7


class Recorder:
    """``Recorder(session, settings).start()`` ... ``.close()``; or use it as a context manager."""

    def __init__(self, session, settings: RecorderSettings):
        self.session, self.s = session, settings
        keys.check_id(settings.recorder_id, "recorder id")
        os.makedirs(settings.store, exist_ok=True)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.streams: dict[str, Stream] = {}
        self.done: dict[str, dict] = {}  # finalised episodes: id -> summary
        self.counters = collections.Counter()
        self.errors = collections.deque(maxlen=20)
        self.lat_hist = np.zeros(LAT_BINS, dtype=np.int64)  # publish -> durable write
        self.rx_hist = np.zeros(LAT_BINS, dtype=np.int64)  # publish -> taken off zenoh's queue (the bus's share)
        self._stop = threading.Event()
        self._finisher = ThreadPoolExecutor(1, thread_name_prefix="recorder-finish")
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._decls = []
        self._t0 = time.monotonic()
        self._cpu0 = time.process_time()
        self._pending_publish: dict[str, list] = {}  # path id -> [next time, count left]
        self._n = 0
        self._key_dev: dict[str, str] = {}  # key expression -> validated device id

    # --- lifecycle -----------------------------------------------------------------------
    def start(self) -> "Recorder":
        import zenoh
        self._recover_store()
        p, rid = self.s.prefix, self.s.recorder_id
        put = self.q.put
        S = self.session
        # samples queue up on zenoh's side and the writer thread drains them itself: a Python
        # callback per sample would make each of thousands per second wait for the GIL
        self._state_sub = S.declare_subscriber(f"{p}/teleop/*/state", zenoh.handlers.FifoChannel(SAMPLE_QUEUE))
        self._decls = [self._state_sub,
            S.declare_subscriber(f"{p}/teleop/*/info", lambda smp: put(("info", smp.key_expr, smp.payload.to_bytes(), 0))),
            S.declare_subscriber(keys.repaired(p), lambda smp: self._finisher.submit(self._safe, self._on_repaired, str(smp.key_expr), smp.payload.to_bytes())),
            S.liveliness().declare_subscriber(f"{p}/teleop/*/alive", lambda smp: put(("alive", smp.key_expr, smp.kind == zenoh.SampleKind.PUT, 0)), history=True),
            S.declare_queryable(keys.recorder(p, rid, "control"), lambda qr: put(("control", qr, None, 0))),
            S.declare_queryable(keys.recorder(p, rid, "status"), lambda qr: qr.reply(qr.key_expr, messages.pack({"type": "status", **self.status()}))),
            S.liveliness().declare_token(keys.recorder(p, rid, "alive")),
        ]
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self.q.put(("wake", None, None, 0))
        self._thread.join(timeout=10)
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:
                pass
        self._decls = []
        self._finisher.shutdown(wait=True)
        for st in self.streams.values():
            for ep in [st.episode, *st.closing]:
                if ep is not None and ep.writer.fd is not None:
                    ep.writer.close(sync=True)  # left open on purpose: the next start resumes it

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # --- status --------------------------------------------------------------------------
    def latency_ms(self, pct: float, hist=None) -> float | None:
        return hist_percentile_ms(self.lat_hist if hist is None else hist, pct)

    def status(self) -> dict:
        c = self.counters
        up = time.monotonic() - self._t0
        active = [ep.brief() for st in list(self.streams.values()) for ep in [st.episode, *st.closing] if ep]
        return {"recorder": self.s.recorder_id, "uptime_s": up, "cpu_s": time.process_time() - self._cpu0,
                "cpu_fraction": (time.process_time() - self._cpu0) / up if up > 0 else 0.0,
                "received": c["received"], "stored": c["stored"], "rejected": c["rejected"],
                "bad_control": c["bad_control"], "duplicates": c["duplicates"], "out_of_order": c["out_of_order"],
                "recovered": c["recovered"], "lost": c["lost"], "flushes": c["flushes"],
                "episodes_active": active, "episodes_done": len(self.done), "repaired": c["repaired"],
                "latency_p50_ms": self.latency_ms(50), "latency_p99_ms": self.latency_ms(99),
                "latency_max_ms": self.latency_ms(100), "queue": self.q.qsize(),
                "bus_latency_p50_ms": self.latency_ms(50, self.rx_hist), "bus_latency_p99_ms": self.latency_ms(99, self.rx_hist),
                "devices": sorted(self.streams), "errors": list(self.errors)}

    def _error(self, counter: str, msg: str) -> None:
        self.counters[counter] += 1
        self.errors.append(msg)

    # --- the writer thread ---------------------------------------------------------------
    def _run(self) -> None:
        handlers = {"info": self._on_info, "alive": self._on_alive, "control": self._on_control,
                    "history": self._on_history, "history_done": self._on_history_done, "wake": lambda *a: None}
        sub = self._state_sub
        last_busy = time.monotonic()
        while not self._stop.is_set():
            busy = False
            for _ in range(DRAIN_BATCH):  # samples first, in small batches so writes stay prompt
                smp = sub.try_recv()
                if smp is None:
                    break
                busy = True
                self._guard(self._on_sample_raw, "sample", str(smp.key_expr), smp.payload.to_bytes(), time.monotonic_ns())
            for _ in range(1000):
                try:
                    item = self.q.get_nowait()
                except queue.Empty:
                    break
                busy = True
                self._guard(handlers[item[0]], item[0], *item[1:])
                item = None  # a query is answered only once its last reference is gone
            # write what this batch added now (one write per file) instead of letting it wait out
            # the flush interval: a sample is durable once handled, and during a backlog after a
            # stall every batch of DRAIN_BATCH samples is written as it is done. A failed write
            # (a full disk) is counted and its buffer kept for the next try.
            self._guard(self._tick, "tick", self.s.write_each_batch)
            now = time.monotonic()
            if busy:
                last_busy = now
            else:  # while devices stream, poll fast; after 0.2 s of silence back off (costs ~nothing)
                idle = IDLE_SLEEP[0] if now - last_busy < 0.2 else IDLE_SLEEP[1]
                if self._has_buffered():
                    idle = min(idle, max(0.0, self._next_deadline() - now))
                time.sleep(idle)
        self._flush_all(force=True)

    def _guard(self, fn, what, *a) -> None:
        try:
            fn(*a)
        except Exception as e:  # one bad message never stops the recorder
            self._error("internal_errors", f"{what}: {type(e).__name__}: {e}")
            if self.counters["internal_errors"] <= 10:
                traceback.print_exc()

    def _has_buffered(self) -> bool:
        return any(ep.writer.pending for ep in self._writers())

    def _next_deadline(self) -> float:
        return min((ep.writer.last_flush + ep.writer.flush_interval for ep in self._writers() if ep.writer.pending),
                   default=time.monotonic())

    def _writers(self):
        for st in self.streams.values():
            for ep in [st.episode, *st.closing]:
                if ep is not None and ep.writer.fd is not None:
                    yield ep

    def _flush_all(self, force=False) -> None:
        now = time.monotonic()
        for ep in list(self._writers()):
            if ep.writer.pending and (force or ep.writer.due(now)):
                stamps = ep.writer.flush()
                self.counters["flushes"] += 1
                t, h = time.monotonic_ns(), self.lat_hist
                for s in stamps:  # a few stamps per write: a plain loop beats numpy's call overhead
                    h[min(LAT_BINS - 1, max(0, (t - s) // LAT_BIN_NS))] += 1

    def _tick(self, flush_pending: bool = False) -> None:
        self._flush_all(force=flush_pending)
        now = time.monotonic()
        for st in list(self.streams.values()):
            for r in list(st.requests):
                if not r[4] and now >= r[3]:
                    self._ask_history(st, r)
            ep = st.episode
            if ep is not None and ep.resume_deadline is not None and now > ep.resume_deadline:
                ep.resume_deadline = None
                self.errors.append(f"device {st.device} did not come back: episode {ep.id} finalised as interrupted")
                self._stop_episode(st, st.max_seq, interrupted=True)
            if ep is not None and not st.alive and now - st.last_rx > 1.0 and not st.requests:
                self._stop_episode(st, st.max_seq, interrupted=True)
            for c in list(st.closing):
                self._maybe_finish(st, c)
        for pid, (due, left) in list(self._pending_publish.items()):
            if now >= due:
                if left <= 0:
                    del self._pending_publish[pid]
                else:
                    self._pending_publish[pid] = [now + self.s.republish_interval, left - 1]
                    self._finisher.submit(self._safe, self._republish, pid)

    # --- samples ---------------------------------------------------------------------------
    def _on_sample_raw(self, key, payload: bytes, rx_ns: int) -> None:
        self.counters["received"] += 1
        try:
            m = messages.decode_sample(payload)
            dev = self._key_dev.get(key)
            if dev is None:
                dev = keys.check_id(keys.chunk(key, -2), "device id")
                if len(self._key_dev) < 10_000:
                    self._key_dev[key] = dev
            if m["device"] != dev:
                raise messages.MessageError(f"sample from {m['device']!r} published on the key of {dev!r}")
        except (messages.MessageError, ValueError) as e:
            self._error("rejected", f"{key}: {e}")
            return
        self.rx_hist[min(LAT_BINS - 1, max(0, (rx_ns - m["t_mono"]) // 1000 // LAT_BIN_US))] += 1
        self._on_sample(m, payload, live=True)

    def _stream(self, dev: str) -> Stream:
        st = self.streams.get(dev)
        if st is None:
            if len(self.streams) >= MAX_DEVICES:
                raise ValueError(f"too many devices ({MAX_DEVICES}); not tracking {dev!r}")
            st = self.streams[dev] = Stream(dev)
        return st

    def _on_sample(self, m: dict, payload: bytes, live: bool) -> None:
        try:
            st = self._stream(m["device"])
        except ValueError as e:
            self._error("rejected", str(e))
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
            # no episode can hold it before the device's info arrives (at most a second): track only
            self.counters["before_info"] += 1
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
                if st.episode is None or st.episode.s0 != seq:
                    self._new_episode(st, seq, source="device")
                ep = st.episode
        if ep is not None and ep.status != "discarded" and not ep.paused and seq not in ep.received:
            ep.writer.append(ef.SAMPLE, payload, m["t_mono"] if live else None)
            ep.received.add(seq)
            t = m["t_mono"]
            ep.t_first = t if ep.t_first is None else min(ep.t_first, t)
            ep.t_last = t if ep.t_last is None else max(ep.t_last, t)
            self.counters["stored"] += 1
        elif ep is None:
            st.idle.append((seq, payload))
        for e in events:
            if e["event"] != "start" and ep is not None and ep.status not in ("discarded", "finalizing"):
                self._episode_event(st, ep, e["event"], seq, e, source="device")
        if st.closing:
            for c in list(st.closing):
                self._maybe_finish(st, c)

    def _episode_for(self, st: Stream, seq: int) -> Episode | None:
        for ep in [st.episode, *st.closing]:
            if ep is not None and ep.holds(seq):
                return ep
        return None

    def _set_info(self, st: Stream, info: dict) -> None:
        try:
            messages.check_info(info)
        except messages.MessageError as e:
            self._error("rejected", f"info from {st.device}: {e}")
            return
        run = info.get("run")
        if st.run is not None and run is not None and run < st.run:
            return  # a late message from a previous run of this device (run is its start time)
        if st.run is not None and run is not None and run != st.run:
            self._restart_stream(st, run)
        st.run = run if run is not None else st.run
        st.use_info(info)

    def _restart_stream(self, st: Stream, run: int) -> None:
        """The device restarted: its sequence begins again; an open episode ends, interrupted."""
        if st.episode is not None:
            self._stop_episode(st, st.max_seq, interrupted=True)
        st.max_seq, st.requests = -1, []
        st.missing = set()
        st.idle.clear()
        st.run = run
        self.counters["device_restarts"] += 1

    def _on_info(self, key, payload: bytes, _) -> None:
        try:
            m = messages.unpack(payload, "info")
            dev = keys.chunk(key, -2)
            if m.get("device") != dev:
                raise messages.MessageError("info device does not match its key")
        except (messages.MessageError, ValueError) as e:
            self._error("rejected", f"{key}: {e}")
            return
        try:
            st = self._stream(dev)
        except ValueError as e:
            self._error("rejected", str(e))
            return
        m.pop("v", None)
        m.pop("type", None)
        last = m.pop("seq", None)
        if st.run is not None and m.get("run") is not None and m["run"] < st.run:
            return  # stale: from a previous run
        self._set_info(st, m)
        # heartbeat: the device's latest sequence number reveals a lost tail
        if isinstance(last, int) and st.max_seq < last <= st.max_seq + MAX_SEQ_JUMP and st.max_seq >= 0:
            self._add_missing(st, st.max_seq + 1, last)
            st.max_seq = last
        ep = st.episode
        if ep is not None and ep.resume_deadline is not None and st.run == m.get("run"):
            ep.resume_deadline = None  # the device of a recovered episode answers: it is back

    def _on_alive(self, key, alive: bool, _) -> None:
        dev = keys.chunk(key, -2)
        st = self.streams.get(dev)
        if st is not None:
            st.alive = alive
            if not alive:
                st.last_rx = min(st.last_rx, time.monotonic())
        if alive and st is not None and st.episode is not None and st.episode.resume_deadline is not None:
            self._ask_info(dev)

    def _ask_info(self, dev: str) -> None:
        """Ask the device of a recovered episode for its info and last sequence number: after a
        restart that came when the device had finished (nothing live will come), the recorder
        still learns what it missed and fetches it from the device's history."""
        import zenoh
        put = self.q.put
        self.session.get(keys.teleop(self.s.prefix, dev, "info"), zenoh.handlers.Callback(
            lambda r: put(("info", r.ok.key_expr, r.ok.payload.to_bytes(), 0)) if r.ok is not None else None),
            timeout=self.s.recovery_timeout)

    # --- gaps and recovery -----------------------------------------------------------------
    def _add_missing(self, st: Stream, lo: int, hi: int) -> None:
        st.missing.update(range(lo, hi + 1))
        st.requests.append([lo, hi, 0, time.monotonic() + self.s.recovery_delay, False])

    def _ask_history(self, st: Stream, r: list) -> None:
        import zenoh
        lo, hi = r[0], r[1]
        still = [s for s in range(lo, hi + 1) if s in st.missing]
        if not still:
            st.requests.remove(r)
            return
        r[0], r[1] = still[0], still[-1]
        r[2] += 1
        r[4] = True
        dev, put = st.device, self.q.put
        sel = f"{keys.teleop(self.s.prefix, dev, 'history')}?from={r[0]};to={r[1]}"
        handler = zenoh.handlers.Callback(lambda reply: put(("history", dev, reply, 0)),
                                          lambda: put(("history_done", dev, r, 0)))
        try:
            self.session.get(sel, handler, timeout=self.s.recovery_timeout)
        except Exception as e:
            self.errors.append(f"history query to {dev} failed: {e}")
            put(("history_done", dev, r, 0))

    def _on_history(self, dev: str, reply, _) -> None:
        if not reply.ok:
            return
        try:
            m = messages.unpack(reply.ok.payload.to_bytes(), "history reply", messages.MAX_PATH_BYTES)
            raws = m.get("samples", [])
        except messages.MessageError as e:
            self._error("rejected", f"history from {dev}: {e}")
            return
        for raw in raws:
            try:
                s = messages.decode_sample(raw)
            except messages.MessageError as e:
                self._error("rejected", f"history sample from {dev}: {e}")
                continue
            if s["device"] == dev:
                self._on_sample(s, raw, live=False)

    def _on_history_done(self, dev: str, r: list, _) -> None:
        st = self.streams.get(dev)
        if st is None or r not in st.requests:
            return
        r[4] = False
        still = [s for s in range(r[0], r[1] + 1) if s in st.missing]
        if not still:
            st.requests.remove(r)
        elif r[2] < self.s.recovery_retries:
            r[3] = time.monotonic() + self.s.recovery_delay * 5 * r[2]
        else:
            st.requests.remove(r)
            self._declare_lost(st, still)
        for c in list(st.closing):
            self._maybe_finish(st, c)

    def _declare_lost(self, st: Stream, seqs: list) -> None:
        st.missing.difference_update(seqs)
        self.counters["lost"] += len(seqs)
        runs, start = [], seqs[0]
        for a, b in zip(seqs, seqs[1:] + [None]):
            if b != a + 1:
                runs.append((start, a))
                start = b
        for lo, hi in runs:
            for ep in [st.episode, *st.closing]:
                if ep is None:
                    continue
                a, b = max(lo, ep.s0), hi if ep.s1 is None else min(hi, ep.s1)
                if a <= b:
                    ep.lost += b - a + 1
                    ep.writer.append_map(ef.GAP, {"from": a, "to": b, "after_retries": self.s.recovery_retries})

    # --- episodes --------------------------------------------------------------------------
    def _new_episode(self, st: Stream, s0: int, source: str) -> Episode:
        self._n += 1
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        eid = base = f"{st.device}-{stamp}-{s0}"
        k = 1
        while True:  # a device restarted within the same second must not append to an old episode
            d = os.path.join(self.s.store, eid)
            try:
                os.makedirs(d)
                break
            except FileExistsError:
                k += 1
                eid = f"{base}.{k}"
        w = ef.EpisodeWriter(os.path.join(d, "episode.rec"), self.s.flush_interval, self.s.fsync)
        w.append_map(ef.HEADER, {"format": "pathmod.episode", "version": 1, "episode": eid, "device": st.device,
                                 "info": st.info, "s0": s0, "recorder": self.s.recorder_id,
                                 "created_wall_ns": time.time_ns(), "source": source})
        ep = Episode(eid, st.device, d, w, dict(st.info), s0)
        st.episode = ep
        # samples that arrived before a late (recovered) start event belong to it
        for seq, raw in list(st.idle):
            if seq >= s0 and seq not in ep.received:
                w.append(ef.SAMPLE, raw, None)
                ep.received.add(seq)
                self.counters["stored"] += 1
        st.idle.clear()
        return ep

    def _episode_event(self, st: Stream, ep: Episode, ev: str, seq: int, extra: dict, source: str) -> None:
        rec = {"event": ev, "seq": seq, "source": source, "t_wall_ns": time.time_ns()}
        if "label" in extra:
            rec["label"] = str(extra["label"])[:200]
        ep.writer.append_map(ef.EVENT, rec)
        if ev == "stop":
            self._stop_episode(st, seq)
        elif ev == "discard":
            self._discard(st, ep)
        elif ev == "pause":
            ep.paused = True
        elif ev == "resume":
            ep.paused = False
        elif ev == "mark":
            ep.marks += 1

    def _stop_episode(self, st: Stream, s1: int, interrupted: bool = False) -> None:
        ep = st.episode
        if ep is None:
            return
        ep.s1 = max(s1, ep.s0 - 1)
        ep.interrupted = ep.interrupted or interrupted
        ep.status = "closing"
        st.episode = None
        st.closing.append(ep)
        if interrupted:
            # nothing more will come: whatever is still missing is lost
            pending = sorted(s for s in st.missing if ep.holds(s))
            if pending:
                st.requests = [r for r in st.requests if r[1] < ep.s0 or r[0] > ep.s1]
                self._declare_lost(st, pending)
        self._maybe_finish(st, ep)

    def _discard(self, st: Stream, ep: Episode) -> None:
        ep.status = "discarded"
        ep.writer.append_map(ef.FOOTER, {"status": "discarded", "t_wall_ns": time.time_ns()})
        ep.writer.close()
        if st.episode is ep:
            st.episode = None
        if ep in st.closing:
            st.closing.remove(ep)
        self.done[ep.id] = {**ep.brief(), "status": "discarded"}
        self._write_summary(ep.dir, self.done[ep.id])

    def _maybe_finish(self, st: Stream, ep: Episode) -> None:
        if ep.status != "closing":
            return
        if any(ep.holds(s) for s in st.missing):
            return
        ep.status = "finalizing"
        st.closing.remove(ep)
        status = "interrupted" if ep.interrupted else "complete"
        ep.writer.append_map(ef.FOOTER, {"status": status, "s0": ep.s0, "s1": ep.s1, "duplicates": ep.duplicates,
                                         "out_of_order": ep.out_of_order, "recovered": ep.recovered,
                                         "lost": ep.lost, "samples": len(ep.received), "t_wall_ns": time.time_ns()})
        ep.writer.close(sync=True)
        self._finisher.submit(self._safe, self._finalise, ep.dir, ep.brief())

    # --- finisher thread -------------------------------------------------------------------
    def _safe(self, fn, *a):
        try:
            fn(*a)
        except Exception as e:
            self._error("internal_errors", f"{fn.__name__}: {type(e).__name__}: {e}")
            traceback.print_exc()

    def _spacing(self, scene_name: str):
        sp = self.s.spacing
        if sp == "auto":
            try:
                from pathmod.scenes import load_scene
                return load_scene(scene_name).resolution
            except Exception:
                return None
        return float(sp) if sp else None

    def _finalise(self, d: str, brief: dict) -> None:
        ep = load_episode(os.path.join(d, "episode.rec"))
        info = (ep["header"] or {}).get("info") or {}
        path, meta = episode_path(ep, self._spacing(info.get("scene", "")))
        path.save(os.path.join(d, "recorded.msgpack"))
        path.save(os.path.join(d, "recorded.npy"))
        status = "interrupted" if meta["interrupted"] else "complete"
        summary = {**brief, **meta, "status": status, "recorded": "recorded.msgpack", "repaired": None}
        self._write_summary(d, summary)
        self.done[meta["episode"]] = summary
        if self.s.publish and len(path) >= 2:
            self._publish(meta["episode"], path, ep)
            self._pending_publish[meta["episode"]] = [time.monotonic() + self.s.republish_interval, self.s.republish_count]

    def _publish(self, pid: str, path, ep=None) -> None:
        msg = messages.encode_path_message(pid, path.metadata.get("scene") or "", path.space.describe(), path.states,
                                           None, path.metadata)
        import zenoh
        self.session.put(keys.paths(self.s.prefix, pid), msg, congestion_control=zenoh.CongestionControl.BLOCK)
        self.counters["published"] += 1

    def _republish(self, pid: str) -> None:
        summ = self.done.get(pid)
        if not summ or summ.get("repaired") or summ.get("repair_error"):
            self._pending_publish.pop(pid, None)
            return
        from pathmod.path import Path
        with open(os.path.join(self.s.store, pid, "recorded.msgpack"), "rb") as f:
            self._publish(pid, Path.from_msgpack(f.read()))

    def _on_repaired(self, key: str, payload: bytes) -> None:
        pid = keys.chunk(key, -1)
        try:
            m = messages.decode_repaired(payload)
        except messages.MessageError as e:
            self._error("rejected", f"repaired {pid}: {e}")
            return
        d = os.path.join(self.s.store, pid)
        summ = self.done.get(pid) or self._read_summary(d)
        if summ is None or not os.path.exists(os.path.join(d, "recorded.msgpack")):
            self._error("rejected", f"repaired path for unknown episode {pid!r}")
            return
        self._pending_publish.pop(pid, None)
        if not m["ok"]:
            self.errors.append(f"repair of {pid} failed: {m['code']}: {m['message']}")
            summ = {**summ, "repair_error": f"{m['code']}: {m['message']}"}
            self._write_summary(d, summ)
            self.done[pid] = summ
            return
        from pathmod.path import Path
        with open(os.path.join(d, "recorded.msgpack"), "rb") as f:
            rec = Path.from_msgpack(f.read())
        if m["states"].shape[1:] != (rec.space.dim,):
            self._error("rejected", f"repaired {pid}: states of dimension {m['states'].shape[1:]} for a {rec.space.dim}-D space")
            return
        meta = {**m["metadata"], "episode": pid, "repaired_from": "recorded.msgpack"}
        for k in ("accepted", "before", "after", "service"):
            if m.get(k) is not None:
                meta[k] = m[k]
        rp = Path(m["states"], rec.space, meta)
        rp.save(os.path.join(d, "repaired.msgpack"))
        rp.save(os.path.join(d, "repaired.npy"))
        summ = {**summ, "repaired": "repaired.msgpack", "repaired_nodes": len(rp), "repair_accepted": m.get("accepted")}
        self._write_summary(d, summ)
        self.done[pid] = summ
        self.counters["repaired"] += 1

    @staticmethod
    def _write_summary(d: str, summary: dict) -> None:
        tmp = os.path.join(d, "summary.json.tmp")
        with open(tmp, "w") as f:
            json.dump(summary, f, indent=1, default=lambda o: o.item() if hasattr(o, "item") else str(o))
        os.replace(tmp, os.path.join(d, "summary.json"))

    @staticmethod
    def _read_summary(d: str) -> dict | None:
        try:
            with open(os.path.join(d, "summary.json")) as f:
                return json.load(f)
        except (OSError, ValueError):
            return None

    # --- crash recovery --------------------------------------------------------------------
    def _recover_store(self) -> None:
        """Finished episodes are listed; an episode file without a footer (the recorder died)
        is truncated to its last good record, marked interrupted, and resumed: samples of the
        same device run continue it, and what the recorder missed is fetched from history."""
        for eid in sorted(os.listdir(self.s.store)):
            d = os.path.join(self.s.store, eid)
            rec = os.path.join(d, "episode.rec")
            if not os.path.isfile(rec):
                continue
            summ = self._read_summary(d)
            if summ is not None and summ.get("status") in ("complete", "interrupted", "discarded"):
                self.done[eid] = summ
                continue
            res = ef.read_records(rec)
            if res.torn_bytes:
                ef.truncate_to(rec, res.good_bytes)
            ep_data = load_episode(rec)
            header = ep_data["header"]
            if header is None:
                self.errors.append(f"{rec}: no readable header, left as is")
                continue
            if ep_data["footer"] is not None:  # died while finalising: finish the job
                self._finisher.submit(self._safe, self._finalise, d, {"episode": eid, "device": header["device"]})
                continue
            info = header["info"]
            w = ef.EpisodeWriter(rec, self.s.flush_interval, self.s.fsync)
            seqs = ep_data["seqs"]
            w.append_map(ef.RECOVERY, {"records": len(res.records), "dropped_bytes": res.torn_bytes,
                                       "problem": res.problem, "samples": int(len(seqs)),
                                       "last_seq": int(seqs[-1]) if len(seqs) else None, "t_wall_ns": time.time_ns()})
            w.flush()
            self.counters["recovered_episodes"] += 1
            self.errors.append(f"recovered episode {eid}: {len(seqs)} samples, {res.torn_bytes} torn bytes dropped")
            st = self._stream(header["device"])
            st.use_info(info)
            st.run = info.get("run")
            ep = Episode(eid, header["device"], d, w, dict(info), int(header["s0"]),
                         received=SeqSet(int(header["s0"]), seqs), interrupted=True)
            stops = [e for e in ep_data["events"] if e.get("event") == "stop"]
            st.max_seq = int(seqs[-1]) if len(seqs) else ep.s0 - 1
            holes = np.setdiff1d(np.arange(ep.s0, st.max_seq + 1), seqs).tolist()
            if holes:
                st.missing.update(holes)
                st.requests.append([holes[0], holes[-1], 0, time.monotonic(), False])
            st.last_rx = time.monotonic()
            ep.resume_deadline = time.monotonic() + self.s.resume_timeout
            st.episode = ep
            if stops:
                self._stop_episode(st, int(stops[-1]["seq"]))

    # --- control ---------------------------------------------------------------------------
    def _on_control(self, query, *_):
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            req = messages.decode_control(payload)
            handler = getattr(self, f"_op_{req['op']}", None) or self._op_episode_event
            reply = handler(req, query)
        except (messages.MessageError, ValueError, KeyError) as e:
            self._reject_control(query, str(e) if not isinstance(e, KeyError) else f"unknown {e}")
            return
        if reply is not None:  # None: answered later, by the finisher thread
            query.reply(query.key_expr, messages.pack({"type": "control_reply", "ok": True, **reply}))

    def _reject_control(self, query, msg: str) -> None:
        self._error("bad_control", f"control: {msg}")
        query.reply_err(messages.pack({"type": "error", "error": msg}))

    def _op_list(self, req, query) -> dict:
        eps = [ep.brief() for st in self.streams.values() for ep in [st.episode, *st.closing] if ep]
        shown = ("episode", "device", "status", "samples", "lost", "scene", "repaired", "interrupted")
        return {"episodes": eps + [{k: v for k, v in s.items() if k in shown} for s in self.done.values()]}

    def _op_get(self, req, query) -> dict:
        eid = keys.check_id(req["episode"], "episode id")
        for st in self.streams.values():
            for ep in [st.episode, *st.closing]:
                if ep is not None and ep.id == eid:
                    return {"episode": ep.brief()}
        s = self.done.get(eid) or self._read_summary(os.path.join(self.s.store, eid))
        if s is None:
            raise ValueError(f"no episode {eid!r}")
        out = {"episode": s, "dir": os.path.join(self.s.store, eid)}
        if req.get("states"):
            from pathmod.codec import encode_array
            from pathmod.path import Path
            for which in ("recorded", "repaired"):
                f = os.path.join(self.s.store, eid, f"{which}.msgpack")
                if os.path.exists(f):
                    with open(f, "rb") as fh:
                        out[which] = encode_array(Path.from_msgpack(fh.read()).states)
        return out

    def _op_export(self, req, query) -> None:
        from .export import EXPORTERS, export_episode
        eid = keys.check_id(req["episode"], "episode id")
        d = os.path.join(self.s.store, eid)
        if not os.path.isfile(os.path.join(d, "episode.rec")):
            raise ValueError(f"no episode {eid!r}")
        fmt = req.get("format", "mcap")
        if fmt not in EXPORTERS:
            raise ValueError(f"unknown export format {fmt!r} ({', '.join(EXPORTERS)})")

        def job():  # minutes of samples take seconds to export: never on the writer thread
            try:
                f = export_episode(os.path.join(d, "episode.rec"), os.path.join(d, f"{eid}.{fmt}"), fmt)
                query.reply(query.key_expr, messages.pack({"type": "control_reply", "ok": True, "file": f}))
            except Exception as e:
                self._reject_control(query, f"export failed: {type(e).__name__}: {e}")
        self._finisher.submit(job)
        return None

    def _device_stream(self, req) -> Stream:
        dev = keys.check_id(req["device"], "device id")
        st = self.streams.get(dev)
        if st is None or st.info is None:
            raise ValueError(f"unknown device {dev!r} (no samples or info from it yet)")
        return st

    def _op_start(self, req, query) -> dict:
        st = self._device_stream(req)
        if st.episode is not None:
            raise ValueError(f"device {st.device!r} is already recording episode {st.episode.id}")
        ep = self._new_episode(st, st.max_seq + 1, source="control")  # from the next sample on
        ep.writer.append_map(ef.EVENT, {"event": "start", "seq": ep.s0, "source": "control", "t_wall_ns": time.time_ns()})
        return {"episode": ep.id, "s0": ep.s0}

    def _op_episode_event(self, req, query) -> dict:
        """stop, pause, resume, mark, discard: at the last sample seen from the device."""
        st = self._device_stream(req)
        ep, op = st.episode, req["op"]
        if ep is None:
            raise ValueError(f"device {st.device!r} has no episode recording")
        if op == "pause" and ep.paused or op == "resume" and not ep.paused:
            raise ValueError(f"episode {ep.id} is already {'paused' if ep.paused else 'recording'}")
        extra = {"label": req["label"]} if "label" in req else {}
        self._episode_event(st, ep, op, st.max_seq, extra, source="control")
        return {"episode": ep.id, "seq": st.max_seq}
