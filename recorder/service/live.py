"""Live repair: every episode's stream goes to a ``pathmod.streaming`` repairer while it records.

(About 450 lines: both ends of one pipe, the recorder's ``LiveRepairs`` and the ``worker`` it
starts, kept in one file so that the two sides of the protocol change together.)

The repairers run in one worker *process* (``python -m recorder.service.live``), so the recorder's
sample path never waits for the GIL behind a stretch's repair: the writer thread only appends
each stored sample to its episode's batch (``add``) and, on its tick, queues full batches
(``tick``), which a sender thread pickles to the worker's stdin. Samples go over in sequence
order: one past a gap waits until the gap is filled from the device's history or declared lost
(``skip``); numbers the episode will never hold (a pause) are skipped. When the episode closes,
the writer hands over the rest and asks for the result (``close_feed``); the recorder's live
thread waits for it (``result``): the worker repairs the tail and answers with the repaired
states and the repairer's summary (recorder.service.publishing stores and publishes it).

Which configuration is repaired is the ``stream`` setting: ``proxy`` (the sample's ``proxy``,
the collision-feedback proxy, when the device sends one; else its ``q``), ``raw`` (always ``q``)
or ``off``. An episode resumed after a recorder crash gets a new repairer, fed first with the
samples its file holds (recorder.service.episodes, ``EpisodeBook.recover``), then with the rest
as they come.

An episode reaches the worker only once it has ``LIVE_MIN`` samples, or two and has recorded
for ``LIVE_MIN_S`` (:meth:`LiveRepairs.tick`); one that stops before is not repaired live (its
summary's ``live_repair`` says ``skipped``; the repair service repairs it as any other): another
session's 200 two-sample episodes each cost the worker a repairer and a result, and the recorder
a result to store, while an operator's tail was being repaired beside them (issue 23).

At most ``per_identity`` episodes of one identity (recorder.service.fair.identity_of; the
recorder's ``live_per_identity``) have a repairer in the worker at once, counted from its
``open`` until its result is back: one that reaches the worker while its identity has that many
is not repaired live (``skipped`` says why; the repair service repairs it as any other). Skipped,
not held for a slot: a slot frees only when an episode has stopped and been repaired, so a held
one would be repaired from a backlog of its whole recording just when the operator wants it
done, and its samples would wait in the recorder's memory meanwhile. A flood of long episodes
from one identity thus costs the worker at most that many repairers, each taken in turn with
the operator's; the default (8) leaves room for one operator's several arms and devices at once
(in secure mode every device of one user is one identity). Episodes of no known identity
(resumed after a crash) are not counted.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

STREAMS = ("proxy", "raw", "off")
MAX_WAITING = 120_000  # samples held behind a gap before an episode's live repair gives up
BATCH = 64  # samples per hand-off, or whatever arrived within HANDOFF seconds
HANDOFF = 0.01
LIVE_MIN = 16  # samples before an episode's repairer is made in the worker ...
LIVE_MIN_S = 0.25  # ... or two and seconds recording (a slow device); one stopped before is skipped
# repair_ready_ms, phase by phase (summary live_repair.phases_ms): the device's stop sample to the
# recorder's handling of it (bus and intake queue); to the feed's close (missing samples fetched,
# footer written and synced); to the worker starting finish() (hand-off, pipe, the worker's backlog);
# finish() itself; the result back to the recorder; to its live thread; files written; published
# (live_repair.finish_cpu_ms: the CPU time of finish(); its wall time less that is time off a core)
PHASES = ("to_recorder", "close", "to_worker", "finish", "back", "handoff", "write", "publish")


@dataclass
class _Feed:
    """One episode's side on the writer thread."""
    next_seq: int
    batch: list
    waiting: dict  # seq -> state, past a gap
    last: float
    opened: tuple | None  # the worker's ``open`` message, until it is sent (None once sent)
    failed: str | None = None
    identity: str = ""


class LiveRepairs:
    """The recorder's handle on the worker process. ``open``/``add``/``skip``/``tick``/``drop`` run
    on the writer thread, ``finish`` on the finisher thread."""

    def __init__(self, stream: str = "proxy", seed: int = 0, timeout: float = 60.0, scene_dir: str | None = None,
                 per_identity: int = 8):
        if stream not in STREAMS:
            raise ValueError(f"live repair stream must be one of {', '.join(STREAMS)}")
        if per_identity < 1:
            raise ValueError(f"live repairs per identity must be at least 1, not {per_identity}")
        self.per_identity = int(per_identity)
        # identity -> its episodes with a repairer in the worker (opened, result not back yet),
        # and whose each of those is; the writer adds, the result reader takes away
        self.live_of: dict[str, int] = {}
        self._live_who: dict[str, str] = {}
        self._live_lock = threading.Lock()
        self.stream, self.seed, self.timeout = stream, int(seed), float(timeout)
        self.scene_dir = scene_dir  # the recorder's (scene names resolve as the repair service resolves them)
        self.feeds: dict[str, _Feed] = {}
        self.skipped: dict[str, str] = {}  # episode -> why it was not repaired live (read by the finisher)
        self.opened = 0  # episodes handed to the worker
        self._results: dict[str, tuple] = {}
        self._ready: dict[str, threading.Event] = {}
        self.spaces: dict[str, dict | None] = {}  # episode -> its space's description (for the result)
        self.ready = threading.Event()  # the worker has imported everything (episodes before wait in its pipe)
        self._proc = None

    @property
    def enabled(self) -> bool:
        return self.stream != "off"

    def start(self) -> "LiveRepairs":
        if not self.enabled:
            return self
        import queue
        import subprocess
        import sys
        from services.net.procs import child_env
        # a child interpreter of its own (not multiprocessing: it would run the parent's main
        # script again, and forking a process that runs zenoh's threads is unsafe); pickled
        # messages over its stdin/stdout, written by a sender thread so the writer never blocks
        self._proc = subprocess.Popen([sys.executable, "-m", "recorder.service.live",
                                       *([self.scene_dir] if self.scene_dir else [])],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=child_env())
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._sender = threading.Thread(target=self._send_loop, name="recorder-live-send", daemon=True)
        self._reader = threading.Thread(target=self._read, name="recorder-live-results", daemon=True)
        self._sender.start()
        self._reader.start()
        return self

    def _put(self, msg) -> None:
        self._outbox.put(msg)

    def _send_loop(self) -> None:
        import pickle
        import queue
        while True:
            # what is queued goes in one write: a write (and a wait for the GIL after it) per
            # message made 600 of a flood's short episodes' messages cost ~0.3 s (issue 23)
            msgs = [self._outbox.get()]
            while msgs[-1][0] != "quit" and len(msgs) < 256:
                try:
                    msgs.append(self._outbox.get_nowait())
                except queue.Empty:
                    break
            try:
                for msg in msgs:
                    pickle.dump(msg, self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
                self._proc.stdin.flush()
            except (OSError, ValueError):  # the worker is gone: results will time out
                return
            if msgs[-1][0] == "quit":
                return

    def close(self) -> None:
        if self._proc is None:
            return
        self._put(("quit",))
        try:
            self._proc.wait(5)
        except Exception:
            self._proc.kill()
            self._proc.wait()
        self._reader.join(5)
        self._proc = None

    def _read(self) -> None:
        import pickle
        while True:
            try:
                kind, eid, result = pickle.load(self._proc.stdout)
            except (EOFError, OSError, pickle.UnpicklingError, ValueError):
                return
            if kind == "ready":
                self.ready.set()
                continue
            result["t_read_ns"] = time.monotonic_ns()
            self._release(eid)
            self._results[eid] = result
            ev = self._ready.get(eid)
            if ev is not None:
                ev.set()

    # --- the writer thread ---------------------------------------------------------------
    def open(self, eid: str, scene: str, s0: int, space: dict | None = None, identity: str = "") -> None:
        """``identity``: whose episode it is; the worker takes identities' messages in turn."""
        if self._proc is None or not scene:
            return
        # the worker hears of it once it is worth a repairer (tick): not at all if it stops first
        self.feeds[eid] = _Feed(s0, [], {}, time.monotonic(), ("open", eid, scene, self.seed, identity),
                                identity=identity)
        self._ready[eid] = threading.Event()
        self.spaces[eid] = space

    def state_of(self, m: dict) -> np.ndarray:
        """The configuration of sample ``m`` that is repaired."""
        if self.stream == "proxy":
            p = m.get("proxy")
            if p is not None and len(p) == len(m["q"]):
                return p
        return m["q"]

    def add(self, eid: str, seq: int, q, missing) -> None:
        """A stored sample. ``missing(seq)``: whether ``seq`` is still being fetched."""
        f = self.feeds.get(eid)
        if f is None or f.failed:
            return
        if seq == f.next_seq:
            f.batch.append(q)
            f.next_seq += 1
            if f.waiting:
                self._drain(f, missing)
        elif seq > f.next_seq:
            f.waiting[seq] = q
            self._drain(f, missing)
            if len(f.waiting) > MAX_WAITING:
                f.failed = "too many samples waiting behind a gap"
                f.waiting.clear()
        # seq < next_seq: it came after its number was declared lost; the repair went on without it

    def skip(self, eid: str, lo: int, hi: int, missing) -> None:
        """Sequence numbers ``lo..hi`` will never come (lost)."""
        f = self.feeds.get(eid)
        if f is not None and not f.failed and lo <= f.next_seq <= hi:
            f.next_seq = hi + 1
            self._drain(f, missing)

    @staticmethod
    def _drain(f: _Feed, missing) -> None:
        while f.waiting:
            q = f.waiting.pop(f.next_seq, None)
            if q is not None:
                f.batch.append(q)
                f.next_seq += 1
                continue
            if missing(f.next_seq):
                return  # still being fetched: wait for it
            f.next_seq = min(f.waiting)  # never coming (a pause): go on with the next one held

    def tick(self, now: float, final: str | None = None) -> None:
        """Hand full (or old enough) batches to the worker; ``final``: that episode's now."""
        over = []
        for eid, f in self.feeds.items():
            if not f.batch:
                continue
            if f.opened is not None:
                if len(f.batch) < LIVE_MIN and (now - f.last < LIVE_MIN_S or len(f.batch) < 2):
                    continue  # (f.last: its opening until its first hand-off; one sample: nothing to repair)
                if f.identity:
                    with self._live_lock:
                        if self.live_of.get(f.identity, 0) >= self.per_identity:
                            over.append(eid)
                            continue
                        self.live_of[f.identity] = self.live_of.get(f.identity, 0) + 1
                        self._live_who[eid] = f.identity
                self._put(f.opened)
                f.opened = None
                self.opened += 1
            if len(f.batch) >= BATCH or now - f.last >= HANDOFF or eid == final:
                self._put(("extend", eid, np.array(f.batch)))
                f.batch, f.last = [], now
        for eid in over:  # never sent to the worker: nothing to drop there, no result to wait for
            self.feeds.pop(eid)
            self._ready.pop(eid, None)
            self.spaces.pop(eid, None)
            self.skipped[eid] = (f"not repaired live: its identity had {self.per_identity} episodes with a live "
                                 f"repairer (live_per_identity)")

    def _release(self, eid: str) -> None:
        """Episode ``eid``'s repairer (if it got one) no longer counts against its identity: its
        result is back, or it was dropped."""
        with self._live_lock:
            who = self._live_who.pop(eid, None)
            if who is not None:
                n = self.live_of.get(who, 0) - 1
                if n > 0:
                    self.live_of[who] = n
                else:
                    self.live_of.pop(who, None)

    def drop(self, eid: str) -> None:
        """A discarded episode."""
        self.skipped.pop(eid, None)
        f = self.feeds.pop(eid, None)
        if f is not None:
            self._release(eid)
            if f.opened is None:
                self._put(("drop", eid))
            self._ready.pop(eid, None)
            self.spaces.pop(eid, None)

    def close_feed(self, eid: str) -> bool:
        """The episode stopped: hand over what is left and ask for the result (writer thread).
        False if the episode has no live repair."""
        f = self.feeds.get(eid)
        if f is None:
            return False
        self.tick(time.monotonic(), final=eid)
        f = self.feeds.pop(eid, None)
        if f is None:  # over its identity's bound (tick): skipped
            return False
        if f.failed:
            self._release(eid)
            if f.opened is None:
                self._put(("drop", eid))
            self._results[eid] = {"error": f.failed}
            self._ready[eid].set()
        elif f.opened is not None:  # never worth a repairer: nothing was sent, nothing to wait for
            self._ready.pop(eid, None)
            self.spaces.pop(eid, None)
            self.skipped[eid] = (f"{len(f.batch) + len(f.waiting)} samples: not repaired live (it starts at "
                                 f"{LIVE_MIN} samples, or 2 and {LIVE_MIN_S:g} s)")
            return False
        else:
            self._put(("finish", eid, time.monotonic_ns()))
        return True

    # --- the finisher thread -------------------------------------------------------------
    def result(self, eid: str) -> dict | None:
        """Wait for the repaired path of a closed feed: ``{"states", "summary", ...}`` or
        ``{"error"}``; None if the episode had no live repair."""
        ev = self._ready.get(eid)
        if ev is None:
            return None
        if not ev.wait(self.timeout):
            alive = self._proc is not None and self._proc.poll() is None
            return {"error": f"no live repair result within {self.timeout:g} s" + ("" if alive else " (the worker died)")}
        self._ready.pop(eid, None)
        return {**self._results.pop(eid), "space": self.spaces.pop(eid, None)}


#: scenes (each with one checker) the worker keeps loaded for the next episode of the same scene
SCENE_CACHE = 8


def worker(inp, out, scene_dir: str | None = None) -> None:
    """The worker process: one StreamingRepairer per episode, fed in order. Reads pickled
    messages from ``inp``, writes ``("result", episode, dict)`` to ``out``. Each episode's
    messages are handled in order, and the identities' (the ``open`` message's last field) in
    turn (recorder.service.fair): one FIFO put an operator's finish behind another session's 200
    short episodes in the pipe, 2.8 s of repair_ready_ms under load (issue 23). Episodes of one scene
    share its loaded scene and checker (one thread feeds them in turn; each repairer counts its
    own checks): loaded per episode, a scene cost ~1.6 MB each, and 1,000 fake episodes took the
    worker to 1.8 GB (issue 23); the last ``SCENE_CACHE`` scenes used are kept. A device's scene
    is looked up by name as the recorder and the repair service look it up (the built-ins and
    ``scene_dir``: ``services.net.scene_registry``), its reference's agents and joints included:
    a file name would find no scene of the recorder's directory (a device on two arms of
    ``<scene_dir>/two_jacos.xml`` announces ``two_jacos?agent=...``), nor should it open one
    outside it."""
    import collections
    import pickle
    from services.net.scene_registry import SceneRegistry
    from pathmod.streaming import StreamingRepairer, StreamingSettings
    registry = SceneRegistry(scene_dir, cache=False)  # the bounded cache below holds them
    reps: dict = {}
    scenes: collections.OrderedDict = collections.OrderedDict()  # name -> (scene, checker), least recent first

    def shared(name):
        if name in scenes:
            scenes.move_to_end(name)
        else:
            sc = registry.get(name)
            scenes[name] = (sc, sc.checker())
            while len(scenes) > SCENE_CACHE:  # episodes still open on an evicted scene keep theirs
                scenes.popitem(last=False)
        return scenes[name]

    def answer(eid, result, kind="result"):
        pickle.dump((kind, eid, result), out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()

    answer(None, None, "ready")
    from .fair import FairPool
    jobs = FairPool(1, "live-worker")  # one thread handles every message: the repairers are its own
    whose: dict = {}  # episode -> identity (the reader's; read and written by this thread only)
    quit_ = threading.Event()

    def handle(msg) -> None:
        if quit_.is_set():
            return
        op, eid = msg[0], (msg[1] if len(msg) > 1 else None)
        try:
            if op == "quit":
                quit_.set()
                return
            if op == "open":
                _, _, scene, seed, *_ = msg
                try:
                    sc, checker = shared(scene)
                    reps[eid] = StreamingRepairer(sc, StreamingSettings(seed=seed), checker)
                except Exception as e:  # an unknown scene: no live repair for it
                    reps[eid] = f"{type(e).__name__}: {e}"
            elif op == "extend":
                r = reps.get(eid)
                if r is not None and not isinstance(r, str):
                    r.extend(msg[2])
            elif op == "drop":
                reps.pop(eid, None)
            elif op == "finish":
                r = reps.pop(eid, None)
                if r is None or isinstance(r, str):
                    answer(eid, {"error": r or "no live repair for this episode"})
                    return
                t_in, c_in = time.monotonic_ns(), time.thread_time_ns()
                res = r.finish()
                # the CPU finish() took beside its wall time: the rest it waited for a core
                cpu = time.thread_time_ns() - c_in
                answer(eid, {"states": res.path.states, "summary": res.summary(), "accepted": res.accepted,
                             "repair_summary": res.repair_summary().to_plain(), "t_close_ns": msg[2],
                             "t_in_ns": t_in, "t_out_ns": time.monotonic_ns(), "finish_cpu_ns": cpu})
        except (BrokenPipeError, OSError):  # the recorder is gone
            quit_.set()
        except Exception as e:  # one episode's failure never stops the others
            if isinstance(reps.get(eid), StreamingRepairer):
                reps[eid] = f"{type(e).__name__}: {e}"
            if op == "finish":
                answer(eid, {"error": f"{type(e).__name__}: {e}"})

    try:
        while not quit_.is_set():
            try:
                msg = pickle.load(inp)
            except (EOFError, OSError, pickle.UnpicklingError, KeyboardInterrupt):  # the recorder is gone
                return
            op, eid = msg[0], (msg[1] if len(msg) > 1 else None)
            if op == "open":
                whose[eid] = msg[4] if len(msg) > 4 else ""
            who = whose.get(eid, "")
            if op in ("finish", "drop"):
                whose.pop(eid, None)
            jobs.submit(who, handle, msg)
            if op == "quit":  # handled in turn with what came before it of its identity
                quit_.wait()
    finally:
        jobs.shutdown(cancel=True)


def die_with_parent(period: float = 0.5) -> None:
    """Exit (at once, whatever the worker is doing) when the process that started this one is
    gone: a recorder killed with SIGKILL left its worker repairing at 100% of a core, because a
    busy worker never reads the end of its pipe (issue 23)."""
    import os
    parent = os.getppid()

    def watch():
        while True:
            time.sleep(period)
            if os.getppid() != parent:
                os._exit(0)
    threading.Thread(target=watch, name="live-parent-watch", daemon=True).start()


if __name__ == "__main__":
    import sys
    die_with_parent()
    # the reader (pipe -> queue) and the repairing thread share the GIL: with the default 5 ms a
    # message read behind a busy repair waited up to 5 ms for it
    sys.setswitchinterval(0.001)
    _out = sys.stdout.buffer
    sys.stdout = sys.stderr  # the pipe carries pickles only
    worker(sys.stdin.buffer, _out, sys.argv[1] if len(sys.argv) > 1 else None)
