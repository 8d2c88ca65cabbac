"""The recorder service: every device's samples -> durable episode files -> paths for repair.

Threads: samples wait in zenoh's own FIFO and other messages are enqueued by small callbacks;
one *writer* thread drains both and owns all state (streams, episodes, files) and does the
decoding, gap bookkeeping, writing and flushing, so no state is shared; two *finisher* threads
turn closed episodes into paths, store them and publish them (reading a long episode back must
not delay other devices' writes), taking jobs round-robin per identity (recorder.service.fair);
exports have their own queue. A store that fails (a full disk, no descriptors:
recorder.service.store) keeps the samples in memory, bounded, and says so in status. Control
requests are answered by the writer thread in order with the samples, so "stop" means "after
the last sample seen".

:class:`Recorder` holds the writer loop, the zenoh wiring and the status, and wires the parts,
each a module, each handed what it may touch in its constructor (no part reaches into another):

- recorder.service.table: the streams, bound to their device sessions, bounded;
- recorder.service.streams: the intake of samples, device info and liveliness;
- recorder.service.recovery: sequence gaps fetched from the devices' histories;
- recorder.service.episodes: episodes (start, events, stop, discard, close) and crash recovery;
- recorder.service.publishing: closed episode -> path -> repair service -> repaired path (finisher);
- recorder.service.control: the control requests;
- recorder.service.live: each episode repaired while it records (a worker process);
- recorder.service.tally, recorder.service.store: what is counted, the store's health.

Files (docs/recorder.md): ``<store>/<episode>/episode.rec`` (append-only, see episode_file),
``recorded.msgpack`` / ``recorded.npy`` (the finalised path), ``repaired.msgpack`` /
``repaired.npy`` (when the repair service answers), ``summary.json``.
"""

from __future__ import annotations

import os
import queue
import threading
import time

import numpy as np

from services.net import capture as messages
from services.net.keys import Keys, check_id

from .. import episode_file as ef
from .control import Control
from .episodes import Catalogue, EpisodeBook
from .fair import Lanes
from .latency import LAT_BIN_NS, LAT_BINS, hist_percentile_ms
from .live import LiveRepairs
from .publishing import Publisher
from .recovery import GapRecovery, token_of
from .settings import RecorderSettings
from .store import StoreHealth, check_store
from .streams import Intake
from .table import StreamTable
from .tally import Guard, Tally

SAMPLE_QUEUE = 200_000  # samples waiting for the writer; when full, zenoh pushes back on the publishers
IDLE_SLEEP = (0.0005, 0.02)  # the writer's poll period when nothing arrives: streaming, silent
DRAIN_BUDGET_S = 0.003  # seconds of samples handled between writes while catching up
DRAIN_BATCH = 64  # samples per write of the bare floor sink (benchmarks/recorder.py) the writer is measured against
INTAKE_HELD = 1024  # samples taken off zenoh's queue into the writer's lanes at most (fair.Lanes)
SWITCH_INTERVAL_S = 0.001  # the GIL switch interval the recorder runs with (Python default: 0.005)


class Recorder:
    """``Recorder(session, settings).start()`` ... ``.close()``; or use it as a context manager.

    Its parts: ``table`` (StreamTable), ``intake`` (Intake), ``recovery`` (GapRecovery), ``book``
    (EpisodeBook), ``publisher`` (Publisher), ``control`` (Control), ``live`` (LiveRepairs);
    ``streams``, ``done``, ``counters`` and ``errors`` are theirs, shown here for status and tests."""

    def __init__(self, session, settings: RecorderSettings):
        self.session, self.s = session, settings
        check_id(settings.recorder_id, "recorder id")
        self.keys = Keys(settings.prefix)
        check_store(settings.store)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.tally = Tally()
        self.counters, self.errors = self.tally.counters, self.tally.errors
        self.health = StoreHealth(self.tally, settings.recorder_id)
        self.guard = Guard(self.tally, self.health)
        self.lat_hist = np.zeros(LAT_BINS, dtype=np.int64)  # publish -> durable write
        self.rx_hist = np.zeros(LAT_BINS, dtype=np.int64)  # publish -> taken off zenoh's queue (the bus's share)
        self.live = LiveRepairs(settings.repair_source if settings.live_repair else "off", settings.live_seed,
                                scene_dir=settings.scene_dir, per_identity=settings.live_per_identity)
        from services.net.scene_registry import SceneRegistry
        self.scenes = SceneRegistry(settings.scene_dir)
        self.catalogue = Catalogue()
        self.done = self.catalogue.done  # finalised episodes: id -> summary
        self.streams: dict = {}  # device -> Stream (the table's)
        self.behind = False  # the writer's last batch did not empty zenoh's sample queue
        self.publisher = Publisher(settings, session, self.keys, self.scenes, self.catalogue, self.tally,
                                   self.health, self.live, self.guard, lambda: self.behind)
        self.book = EpisodeBook(settings, ef.FilePool(settings.open_files), self.streams, self.catalogue, self.tally,
                                self.health, self.live, self.publisher.finalise_later, self.publisher.publish_live_later)
        self.table = StreamTable(settings, self.streams, self.tally, self.book.interrupt)
        self.recovery = GapRecovery(settings, session, self.keys, self.q.put, self.table, self.tally, self.book)
        self.intake = Intake(settings, self.tally, self.rx_hist, self.table, self.recovery, self.book, self.live,
                             self.health)
        self.control = Control(settings, self.keys, self.streams, self.book, self.catalogue, self.tally, self.health)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._decls = []
        self._links = None
        self._t0 = time.monotonic()
        self._cpu0 = time.process_time()
        self._next_expiry = 0.0
        self.caught_up = time.monotonic()  # when the writer last found zenoh's sample queue empty

    @property
    def store_state(self) -> str:
        return self.health.state

    # --- lifecycle -----------------------------------------------------------------------
    def start(self) -> "Recorder":
        import sys
        import zenoh
        # the writer, finisher, live and reader threads share one GIL: with Python's default 5 ms
        # switch interval each hand-over of the live result between them could cost 5 ms
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        self.live.start()  # first: a resumed episode's live repair is fed while the store is read
        self.book.recover(self.table.get, self.recovery.request_now)
        from services.net.link_watch import LinkWatch
        self._links = LinkWatch(self.session)
        k, rid = self.keys, self.s.recorder_id
        put = self.q.put
        S = self.session
        repaired = self.publisher.repaired_later
        # samples queue up on zenoh's side and the writer thread drains them itself: a Python
        # callback per sample would make each of thousands per second wait for the GIL
        self._state_sub = S.declare_subscriber(k.teleop_all("state"), zenoh.handlers.FifoChannel(SAMPLE_QUEUE))
        self._decls = [self._state_sub,
            S.declare_subscriber(k.teleop_all("info"), lambda smp: put(("info", smp.key_expr, smp.payload.to_bytes(), token_of(smp)))),
            S.declare_subscriber(k.repaired_all, lambda smp: repaired(str(smp.key_expr), smp.payload.to_bytes())),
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
        if self._links is not None:
            self._links.close()
        # what has not started is dropped: a stop under a backlog is prompt, and every episode
        # whose finalising was dropped has its footer on disk, so the next start finalises it
        self.live.close()  # first: a live thread waiting on the worker is released at once
        dropped = self.publisher.close() + self.control.close()
        if dropped:
            print(f"recorder {self.s.recorder_id}: {dropped} finalising job(s) left for the next start", flush=True)
        self.book.close_files()  # left open on purpose: the next start resumes them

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
        active = self.book.active_briefs()
        return {"recorder": self.s.recorder_id, "uptime_s": up, "cpu_s": time.process_time() - self._cpu0,
                "cpu_fraction": (time.process_time() - self._cpu0) / up if up > 0 else 0.0,
                "received": c["received"], "stored": c["stored"], "rejected": c["rejected"],
                "bad_control": c["bad_control"], "internal_errors": c["internal_errors"],
                "duplicates": c["duplicates"], "out_of_order": c["out_of_order"],
                "recovered": c["recovered"], "lost": c["lost"], "recovered_late": c["recovered_late"],
                "too_late": c["too_late"], "flushes": c["flushes"],
                "foreign": c["foreign"], "rebinds": c["rebinds"], "expired": c["expired"],
                "evicted_episodes": c["evicted_episodes"], "unrequested": c["unrequested"], "conflicting": c["conflicting"],
                "reconnects": self._links.reconnects if self._links is not None else 0,
                "episodes_active": active, "episodes_done": len(self.done), "repaired": c["repaired"],
                "latency_p50_ms": self.latency_ms(50), "latency_p99_ms": self.latency_ms(99),
                "latency_max_ms": self.latency_ms(100), "queue": self.q.qsize(),
                "bus_latency_p50_ms": self.latency_ms(50, self.rx_hist), "bus_latency_p99_ms": self.latency_ms(99, self.rx_hist),
                "devices": sorted(self.streams), "errors": list(self.errors),
                "disk_full": c["disk_full"], "too_many_files": c["too_many_files"], "store_errors": c["store_error"],
                "store": {"state": self.health.state, "held_bytes": self.health.held_bytes,
                          "held_samples": sum(ep.writer.samples_buffered for ep in list(self.book.writers()))},
                "finisher_queue": self.publisher.queued()}

    # --- the writer thread ---------------------------------------------------------------
    def _run(self) -> None:
        intake, recovery = self.intake, self.recovery
        handlers = {"info": intake.on_info, "alive": intake.on_alive, "control": self.control.on_control,
                    "history": intake.on_history, "history_done": recovery.on_history_done, "wake": lambda *a: None}
        sub, guard, on_sample = self._state_sub, self.guard, intake.on_sample_raw
        lanes = Lanes(INTAKE_HELD)
        handle = lambda *a: guard("sample", on_sample, *a)  # noqa: E731
        last_busy = time.monotonic()
        while not self._stop.is_set():
            busy = False
            # samples first: what zenoh has queued, into one lane per device session, handled in
            # turn for a few ms so writes stay prompt (recorder.service.fair.Lanes)
            empty = lanes.fill(sub, token_of)
            if lanes:
                busy = True
                lanes.drain(handle, DRAIN_BUDGET_S)
            if empty and not lanes:
                # every sample that reached zenoh before now is handled (recovery.py: what a
                # gap, or a device's token loss, seen before now may still wait for)
                self.caught_up = time.monotonic()
                self.behind = False
            else:
                self.behind = True
            for _ in range(1000):
                try:
                    item = self.q.get_nowait()
                except queue.Empty:
                    break
                busy = True
                guard(item[0], handlers[item[0]], *item[1:])
                item = None  # a query is answered only once its last reference is gone
            # write what this batch added now (one write per file) instead of letting it wait out
            # the flush interval: a sample is durable once handled, and during a backlog after a
            # stall every DRAIN_BUDGET_S of samples is written as it is done. A failed write
            # (a full disk) is counted and its buffer kept for the next try.
            guard("tick", self._tick, self.s.write_each_batch)
            now = time.monotonic()
            if busy:
                last_busy = now
            else:  # while devices stream, poll fast; after 0.2 s of silence back off (costs ~nothing)
                idle = IDLE_SLEEP[0] if now - last_busy < 0.2 else IDLE_SLEEP[1]
                if self._has_buffered():
                    # (a full disk's buffers wait for the retry, not for their long-past deadlines)
                    due = self._next_deadline() if self.health.state == "ok" else self.health.retry_at
                    idle = min(idle, max(0.0, due - now))
                time.sleep(idle)
        self._flush_all(force=True)

    def _has_buffered(self) -> bool:
        return any(w.pending for w in self.book.dirty)

    def _next_deadline(self) -> float:
        return min((w.last_flush + w.flush_interval for w in self.book.dirty if w.pending), default=time.monotonic())

    def _flush_all(self, force=False) -> None:
        now, health, dirty = time.monotonic(), self.health, self.book.dirty
        if health.state != "ok" and now < health.retry_at and not (force and self._stop.is_set()):
            return  # the disk is full: the buffers wait (bounded, max_held_bytes) for the next try
        failed = False
        for w in list(dirty):  # only the writers with something buffered (not every open episode)
            if not w.pending:  # written since it joined (closed, or flushed by its owner)
                dirty.discard(w)
                continue
            if force or w.due(now) or health.state != "ok":
                try:
                    stamps = w.flush()
                except OSError as e:
                    health.failed(e, f"writing {os.path.basename(os.path.dirname(w.filename))}")
                    failed = True
                    break  # the others wait too: one try per retry period, not one per file
                if not w.pending:
                    dirty.discard(w)
                self.counters["flushes"] += 1
                self.counters["stored"] += w.samples_flushed
                t, h = time.monotonic_ns(), self.lat_hist
                for s in stamps:  # a few stamps per write: a plain loop beats numpy's call overhead
                    h[min(LAT_BINS - 1, max(0, (t - s) // LAT_BIN_NS))] += 1
        if failed:
            health.held_bytes = sum(w.buffered_bytes for w in dirty)
        elif health.state != "ok":
            health.recovered()

    def _tick(self, flush_pending: bool = False) -> None:
        self._flush_all(force=flush_pending)
        now = time.monotonic()
        self.recovery.due(now, self.caught_up)
        book = self.book
        for st in list(self.streams.values()):
            ep = st.episode
            if ep is not None and ep.resume_deadline is not None and now > ep.resume_deadline:
                ep.resume_deadline = None
                self.errors.append(f"device {st.device} did not come back: episode {ep.id} finalised as interrupted")
                book.interrupt(st)
            # a device whose token went: at once if it said it was done; else it may be the
            # router that went (its clients reconnect within seconds and the device's history
            # covers the gap), so wait resume_timeout for it, and for its samples still in the
            # queue (the token's loss overtakes them: recovery.py)
            grace = 1.0 if st.closed else self.s.resume_timeout
            if (st.episode is not None and not st.alive and now - max(st.last_rx, st.gone_at) > grace
                    and not st.requests and self.caught_up > st.gone_at):
                book.interrupt(st)
        book.finish_closing()
        self.publisher.tick(now)
        if self.live.feeds:
            self.live.tick(now)
        if now >= self._next_expiry:
            self._next_expiry = now + 1.0
            self.table.expire_idle(now)
