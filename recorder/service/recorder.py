"""The recorder service: every device's samples -> durable episode files -> paths for repair.

(About 400 lines: the writer loop, the zenoh wiring, status and the store's state; splitting the
recorder into explicit parts is issue 20's item 3, still to do.)

Threads: samples wait in zenoh's own FIFO and other messages are enqueued by small callbacks;
one *writer* thread drains both and owns all state (streams, episodes, files) and does the
decoding, gap bookkeeping, writing and flushing, so no state is shared; two *finisher* threads
turn closed episodes into paths, store them and publish them (reading a long episode back must
not delay other devices' writes), taking jobs round-robin per identity (recorder.service.fair); exports
have their own queue. A store that fails (a full disk, no descriptors: recorder.service.store) keeps the
samples in memory, bounded, and says so in status. Control requests are answered by the writer thread in order with
the samples, so "stop" means "after the last sample seen".

This module holds the writer loop, the zenoh wiring and the status. The work is in four parts,
one module each, which :class:`Recorder` combines (mixins over the one state the writer owns, so
a sample costs as few Python calls as when it was one class):

- recorder.service.streams: samples, device info and liveliness, sequence gaps and their recovery;
- recorder.service.episodes: episodes (start, events, stop, discard, close) and crash recovery;
- recorder.service.publishing: closed episode -> path -> repair service -> repaired path (finisher);
- recorder.service.control: the control requests.

Files (docs/recorder.md): ``<store>/<episode>/episode.rec`` (append-only, see episode_file),
``recorded.msgpack`` / ``recorded.npy`` (the finalised path), ``repaired.msgpack`` /
``repaired.npy`` (when the repair service answers), ``summary.json``.
"""

from __future__ import annotations

import collections
import errno
import os
import queue
import threading
import time
import traceback
from dataclasses import dataclass

import numpy as np

from services.net.keys import DEFAULT_PREFIX, Keys, check_id

from services.net import capture as messages
from .control import Control
from .episodes import Episodes
from .fair import FairPool
from .store import MAX_EXPORTS, StoreError, check_store, store_code  # noqa: F401  (StoreError: the CLI's)
from .. import episode_file as ef
from .latency import LAT_BIN_NS, LAT_BINS, hist_percentile_ms
from .live import LiveRepairs
from .publishing import Publishing
from .streams import Stream, Streams, _token

SAMPLE_QUEUE = 200_000  # samples waiting for the writer; when full, zenoh pushes back on the publishers
IDLE_SLEEP = (0.0005, 0.02)  # the writer's poll period when nothing arrives: streaming, silent
DRAIN_BATCH = 64  # samples handled between writes while catching up (a few ms of work)
SWITCH_INTERVAL_S = 0.001  # the GIL switch interval the recorder runs with (Python default: 0.005)
DISK_RETRY_S = 0.2  # while the disk is full, how often writing is tried again
@dataclass(frozen=True)
class RecorderSettings:
    """How a recorder stores, flushes, recovers and publishes; the defaults are the CLI's."""

    store: str  # directory of the episodes, one folder each
    prefix: str = DEFAULT_PREFIX
    recorder_id: str = "main"
    flush_interval: float = 0.005  # the longest a received record waits in memory (bounded data at risk)
    write_each_batch: bool = True  # write after every batch of samples handled (lower latency, more writes)
    fsync: bool = False  # also fsync on every flush
    spacing: float | str | None = "auto"  # resample on stop: "auto" (the scene's resolution), a number, or None
    recovery_delay: float = 0.01  # wait before asking for a gap (a late sample may still come)
    recovery_retries: int = 3  # history queries per gap before what is missing is recorded as lost
    recovery_timeout: float = 1.0  # seconds one history (or info) query may take
    resume_timeout: float = 5.0  # an interrupted episode whose device does not come back is finalised
    republish_interval: float = 10.0  # re-publish a path not yet repaired, this often
    republish_count: int = 3  # re-publications before the recorder stops asking
    publish: bool = True  # publish finalised paths for repair
    #: which stream is published for repair when the device sent both: "proxy" (the feedback's
    #: collision-free proxy, proxy.msgpack) or "raw" (the device's own, recorded.msgpack)
    repair_source: str = "proxy"
    live_repair: bool = True  # repair each episode as it records (recorder.service.live), the repair_source stream
    live_seed: int = 0  # the live repair's seed
    scene_dir: str | None = None  # scenes beyond the built-ins a device's info may name (services/net/scene_registry.py)
    rebind_after: float = 3.0  # another session may take over a device id once its own fell silent this long
    device_expiry: float = 60.0  # a device silent this long with nothing open is forgotten
    episode_idle_expiry: float = 30.0  # an episode whose device is silent this long is ended (interrupted)
    #: samples held in memory while the disk is full (bytes, all episodes); beyond it new samples
    #: are counted as lost (GAP records "disk full"), never silently dropped
    max_held_bytes: int = 256 * 1024 * 1024
    open_files: int = 32  # episode files open at once (recorder.episode_file.FilePool)
    finishers: int = 2  # finisher threads (finalising episodes, fair per identity)
    #: whose work is whose in the fair queues: "session" (the device session's token) or "owner"
    #: (the NAME of NAME.<...> device ids, which a `pathmod secure` router enforces per user)
    identity: str = "session"

    def __post_init__(self):
        if self.identity not in ("session", "owner"):
            raise ValueError(f"identity must be 'session' or 'owner', not {self.identity!r}")
        if self.repair_source not in ("proxy", "raw"):
            raise ValueError(f"repair_source must be 'proxy' or 'raw', not {self.repair_source!r}")


class Recorder(Streams, Episodes, Publishing, Control):
    """``Recorder(session, settings).start()`` ... ``.close()``; or use it as a context manager."""

    def __init__(self, session, settings: RecorderSettings):
        self.session, self.s = session, settings
        check_id(settings.recorder_id, "recorder id")
        self.keys = Keys(settings.prefix)
        check_store(settings.store)
        self._files = ef.FilePool(settings.open_files)
        self.store_state = "ok"  # ok | disk_full | too_many_files | store_error (status "store")
        self._store_retry = 0.0  # while not ok: when writing is tried again
        self._held_bytes = 0  # bytes in the writers' buffers when the last write failed (plus since)
        self._unwritten: list = []  # stopped episodes whose footer is not on disk yet (listed)
        self._finalising: dict[str, dict] = {}  # episode id -> brief, until its summary is written
        self._refinalise: queue.SimpleQueue = queue.SimpleQueue()  # (dir, brief, identity): failed on the store
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.streams: dict[str, Stream] = {}
        self.done: dict[str, dict] = {}  # finalised episodes: id -> summary
        self.counters = collections.Counter()
        self.errors = collections.deque(maxlen=20)
        self.lat_hist = np.zeros(LAT_BINS, dtype=np.int64)  # publish -> durable write
        self.rx_hist = np.zeros(LAT_BINS, dtype=np.int64)  # publish -> taken off zenoh's queue (the bus's share)
        self._stop = threading.Event()
        # finalising closed episodes and storing repairs, fair per identity (recorder.service.fair); exports
        # have their own (minutes of samples take seconds), a few queued per identity at most
        self._finisher = FairPool(settings.finishers, "recorder-finish")
        self._exports = FairPool(1, "recorder-export", max_queued=MAX_EXPORTS)
        self._live_thread = FairPool(2, "recorder-live")  # live repair results, fair per identity too
        self._summary_lock = threading.Lock()  # summary.json: the finisher and the live thread
        self._live_fields: dict[str, dict] = {}  # live repair fields waiting for the finisher's summary
        self._live_done: dict[str, tuple] = {}  # episode id -> (its live result published, by when to wait)
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._decls = []
        self._t0 = time.monotonic()
        self._cpu0 = time.process_time()
        self._pending_publish: dict[str, list] = {}  # path id -> [next time, count left]
        self._key_dev: dict[str, str] = {}  # key expression -> validated device id
        self.live = LiveRepairs(settings.repair_source if settings.live_repair else "off", settings.live_seed)
        self._live_service = f"live:{settings.recorder_id}"  # the service name of its repaired paths
        self._nonces: dict[str, str] = {}  # path id -> the nonce its published path carries
        self._asked: dict[str, set] = {}  # path id -> request ids of the repairs this recorder asked for
        self._answered: dict[str, dict] = {}  # path id -> {request id: digest of the one reply accepted}
        #: (device, run, first seq) of the episodes started lately: a replay of a start after the
        #: device was forgotten (device_expiry) must not make the same episode again (issue 23)
        self._starts: collections.OrderedDict = collections.OrderedDict()
        self._per_source = collections.Counter()  # source token -> streams bound to it
        self._per_owner = collections.Counter()  # user (identity "owner") -> streams of its NAME.* ids
        self._tokens: set[str] = set()  # device ids whose liveliness token is alive
        self._next_expiry = 0.0
        from services.net.scene_registry import SceneRegistry
        self.scenes = SceneRegistry(settings.scene_dir)

    # --- lifecycle -----------------------------------------------------------------------
    def start(self) -> "Recorder":
        import sys
        import zenoh
        # the writer, finisher, live and reader threads share one GIL: with Python's default 5 ms
        # switch interval each hand-over of the live result between them could cost 5 ms
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        self.live.start()  # first: a resumed episode's live repair is fed while the store is read
        self._recover_store()
        from services.net.link_watch import LinkWatch
        self._links = LinkWatch(self.session)
        k, rid = self.keys, self.s.recorder_id
        put = self.q.put
        S = self.session
        # samples queue up on zenoh's side and the writer thread drains them itself: a Python
        # callback per sample would make each of thousands per second wait for the GIL
        self._state_sub = S.declare_subscriber(k.teleop_all("state"), zenoh.handlers.FifoChannel(SAMPLE_QUEUE))
        self._decls = [self._state_sub,
            S.declare_subscriber(k.teleop_all("info"), lambda smp: put(("info", smp.key_expr, smp.payload.to_bytes(), _token(smp)))),
            S.declare_subscriber(k.repaired_all, lambda smp: self._finisher.submit("repaired", self._safe, self._on_repaired, str(smp.key_expr), smp.payload.to_bytes())),
            S.liveliness().declare_subscriber(k.alive_all("teleop"), lambda smp: put(("alive", smp.key_expr, smp.kind == zenoh.SampleKind.PUT, 0)), history=True),
            S.declare_queryable(k.recorder(rid, "control") + "/**", lambda qr: put(("control", qr, None, 0))),
            S.declare_queryable(k.recorder(rid, "status"), lambda qr: qr.reply(qr.key_expr, messages.pack({"type": "status", **self.status()}))),
            S.liveliness().declare_token(k.alive(rid, "recorder")),
        ]
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self.q.put(("wake", None, None, 0))
        if self._thread.ident is not None:  # a start that failed part way is closed too
            self._thread.join(timeout=10)
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:
                pass
        self._decls = []
        if getattr(self, "_links", None) is not None:
            self._links.close()
        # what has not started is dropped: a stop under a backlog is prompt, and every episode
        # whose finalising was dropped has its footer on disk, so the next start finalises it
        self.live.close()  # first: a live thread waiting on the worker is released at once
        dropped = self._finisher.shutdown(cancel=True) + self._exports.shutdown(cancel=True)
        self._live_thread.shutdown(cancel=True)
        if dropped:
            print(f"recorder {self.s.recorder_id}: {dropped} finalising job(s) left for the next start", flush=True)
        left = [ep for st in self.streams.values() for ep in [st.episode, *st.closing]
                if ep is not None and not ep.writer.closed] + [ep for ep in self._unwritten if not ep.writer.closed]
        for ep in left:  # left open on purpose: the next start resumes it
            try:
                ep.writer.close(sync=len(left) <= 8)
            except OSError as e:  # a full disk: what is not written is lost (counted)
                self._store_failed(e, f"closing {ep.id}")
                self.counters["lost"] += ep.writer.samples_buffered
        if len(left) > 8:
            os.sync()  # one sync for them all: an fsync each took 11 s for 900 (a flood's episodes)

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
        active = self._active_briefs()
        return {"recorder": self.s.recorder_id, "uptime_s": up, "cpu_s": time.process_time() - self._cpu0,
                "cpu_fraction": (time.process_time() - self._cpu0) / up if up > 0 else 0.0,
                "received": c["received"], "stored": c["stored"], "rejected": c["rejected"],
                "bad_control": c["bad_control"], "internal_errors": c["internal_errors"],
                "duplicates": c["duplicates"], "out_of_order": c["out_of_order"],
                "recovered": c["recovered"], "lost": c["lost"], "flushes": c["flushes"],
                "foreign": c["foreign"], "rebinds": c["rebinds"], "expired": c["expired"],
                "evicted_episodes": c["evicted_episodes"], "unrequested": c["unrequested"], "conflicting": c["conflicting"],
                "reconnects": self._links.reconnects if getattr(self, "_links", None) else 0,
                "episodes_active": active, "episodes_done": len(self.done), "repaired": c["repaired"],
                "latency_p50_ms": self.latency_ms(50), "latency_p99_ms": self.latency_ms(99),
                "latency_max_ms": self.latency_ms(100), "queue": self.q.qsize(),
                "bus_latency_p50_ms": self.latency_ms(50, self.rx_hist), "bus_latency_p99_ms": self.latency_ms(99, self.rx_hist),
                "devices": sorted(self.streams), "errors": list(self.errors),
                "disk_full": c["disk_full"], "too_many_files": c["too_many_files"], "store_errors": c["store_error"],
                "store": {"state": self.store_state, "held_bytes": self._held_bytes,
                          "held_samples": sum(ep.writer.samples_buffered for ep in list(self._writers()))},
                "finisher_queue": self._finisher.queued()}

    def _active_briefs(self) -> list[dict]:
        """Every episode not finalised yet: recording, closing, writing (its footer waits for
        space) or finalising (the finisher's queue): none drops out of ``list`` meanwhile."""
        out = [ep.brief() for st in list(self.streams.values()) for ep in [st.episode, *st.closing] if ep]
        out += [{**ep.brief(), "status": "writing", "store": self.store_state} for ep in list(self._unwritten)]
        out += [{**b, "status": "finalizing"} for b in list(self._finalising.values())]
        return out

    def _store_failed(self, e: OSError, what: str) -> None:
        """A write to the store failed: its own counter (``disk_full``, ``too_many_files``,
        ``store_error``), the store's state for status and devices, and a retry soon."""
        code = store_code(e)
        self.counters[code] += 1
        if self.store_state != code:
            self.errors.append(f"store: {what}: {e.strerror or e} ({code}): samples held in memory, retried "
                               f"every {DISK_RETRY_S:g} s")
            print(f"recorder {self.s.recorder_id}: store {code.replace('_', ' ')}: {what}: {e.strerror or e}",
                  flush=True)
        self.store_state = code
        self._store_retry = time.monotonic() + DISK_RETRY_S

    def _store_ok(self) -> None:
        if self.store_state != "ok":
            self.errors.append(f"store writable again ({self._held_bytes} bytes were held)")
            print(f"recorder {self.s.recorder_id}: store writable again", flush=True)
        self.store_state = "ok"
        self._held_bytes = 0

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
                self._guard(self._on_sample_raw, "sample", str(smp.key_expr), smp.payload.to_bytes(), time.monotonic_ns(),
                            _token(smp))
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
                    # (a full disk's buffers wait for the retry, not for their long-past deadlines)
                    due = self._next_deadline() if self.store_state == "ok" else self._store_retry
                    idle = min(idle, max(0.0, due - now))
                time.sleep(idle)
        self._flush_all(force=True)

    def _guard(self, fn, what, *a) -> None:
        try:
            fn(*a)
        except OSError as e:  # the store (a full disk, no descriptors): never an "internal" error
            self._store_failed(e, what)
        except Exception as e:  # one bad message never stops the recorder
            self._error("internal_errors", f"{what}: {type(e).__name__}: {e}")
            if self.counters["internal_errors"] <= 10:
                traceback.print_exc()

    def _safe(self, fn, *a):
        try:
            fn(*a)
        except OSError as e:
            self._store_failed(e, fn.__name__)
        except Exception as e:
            self._error("internal_errors", f"{fn.__name__}: {type(e).__name__}: {e}")
            traceback.print_exc()

    def _has_buffered(self) -> bool:
        return any(ep.writer.pending for ep in self._writers())

    def _next_deadline(self) -> float:
        return min((ep.writer.last_flush + ep.writer.flush_interval for ep in self._writers() if ep.writer.pending),
                   default=time.monotonic())

    def _writers(self):
        for st in self.streams.values():
            for ep in [st.episode, *st.closing]:
                if ep is not None and not ep.writer.closed:
                    yield ep
        yield from (ep for ep in self._unwritten if not ep.writer.closed)

    def _flush_all(self, force=False) -> None:
        now = time.monotonic()
        if self.store_state != "ok" and now < self._store_retry and not (force and self._stop.is_set()):
            return  # the disk is full: the buffers wait (bounded, max_held_bytes) for the next try
        failed = False
        for ep in list(self._writers()):
            w = ep.writer
            if w.pending and (force or w.due(now) or self.store_state != "ok"):
                try:
                    stamps = w.flush()
                except OSError as e:
                    self._store_failed(e, f"writing {ep.id}")
                    failed = True
                    break  # the others wait too: one try per retry period, not one per file
                self.counters["flushes"] += 1
                self.counters["stored"] += w.samples_flushed
                t, h = time.monotonic_ns(), self.lat_hist
                for s in stamps:  # a few stamps per write: a plain loop beats numpy's call overhead
                    h[min(LAT_BINS - 1, max(0, (t - s) // LAT_BIN_NS))] += 1
        if failed:
            self._held_bytes = sum(ep.writer.buffered_bytes for ep in self._writers())
        elif self.store_state != "ok":
            self._store_ok()

    def _tick(self, flush_pending: bool = False) -> None:
        self._flush_all(force=flush_pending)
        now = time.monotonic()
        for st in list(self.streams.values()):
            for r in list(st.requests):
                if not r.in_flight and now >= r.due:
                    self._ask_history(st, r)
            ep = st.episode
            if ep is not None and ep.resume_deadline is not None and now > ep.resume_deadline:
                ep.resume_deadline = None
                self.errors.append(f"device {st.device} did not come back: episode {ep.id} finalised as interrupted")
                self._stop_episode(st, st.max_seq, interrupted=True)
            # a device whose token went: at once if it said it was done; else it may be the
            # router that went (its clients reconnect within seconds and the device's history
            # covers the gap), so wait resume_timeout for it
            grace = 1.0 if st.closed else self.s.resume_timeout
            if ep is not None and not st.alive and now - max(st.last_rx, st.gone_at) > grace and not st.requests:
                self._stop_episode(st, st.max_seq, interrupted=True)
            for c in list(st.closing):
                self._maybe_finish(st, c)
        if self._unwritten and self.store_state == "ok":
            for ep in list(self._unwritten):
                self._close_file(ep)
        while self.store_state == "ok" and not self._refinalise.empty():
            self._submit_finalise(*self._refinalise.get_nowait())
        self._republish_due(now)
        if self.live.feeds:
            self.live.tick(now)
        if now >= self._next_expiry:
            self._next_expiry = now + 1.0
            self._expire_idle(now)
