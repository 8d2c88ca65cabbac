"""The repair service (``pathmod serve repair``): ``pathmod.repair.repair`` behind zenoh.

(About 400 lines: admission, the runners and shutdown share the queue, the in-flight table and
their lock, so they stay in one class; the reply cache, workers, scenes, admission estimates and
the protocol are modules of their own.)

Flow: a query on ``<prefix>/repair`` or ``<prefix>/repair/<service id>`` is decoded and fully
validated in the zenoh callback (bad input gets its error reply at once), checked against the
reply cache (a repeated request id gets the stored answer), then put on a bounded queue (full:
an immediate ``busy`` reply) that is fair per identity (services/admission.FairQueue: the last
chunk of ``<prefix>/repair/<service id>/<identity>``, which the router's ACL ties to the
operator in secure mode; each identity may hold ``identity_queue`` requests queued and
``identity_budget`` seconds of repair budget in flight, beyond them an immediate ``over_quota``
reply). One runner thread per worker process takes jobs off the queue and
waits for the answer at most the job's budget plus a grace period; a worker that overruns is
killed (``timeout`` reply) and one that dies is replaced (``worker_crashed`` reply). When every
worker is busy and an identity with nothing running waits, a spare worker serves it while the
longest-running request is paused (services/preempt.py; its paused seconds are not charged). The worker
encodes a successful reply itself; the service caches those bytes and forwards them. Recorded
paths published on ``<prefix>/paths/<id>`` go through the same queue and their results are
published on ``<prefix>/repaired/<id>``.

``RepairService(config, session)`` runs on a session you own (tests, embedding);
``main(config)`` opens the session, serves until SIGINT/SIGTERM, then shuts down cleanly.
"""

from __future__ import annotations

import importlib
import queue
import signal
import statistics
import sys
import threading
import time
import zlib
from collections import deque
from dataclasses import dataclass, field

#: seconds a worker has, past the repair's budget, for a requested timed repair (pathmod.trajectory:
#: TOPP-RA's first import alone takes about 2 s; RetimeSettings.budget_s bounds the rest)
TIMED_GRACE_S = 30.0


from .net.keys import Keys, check_id
from .net.protocol import ErrorReply, ProtocolError, RepairRequest, StatusReply, decode, encode, fit_states
from .reply_cache import ReplyCache, digest
from .settings import RepairServiceConfig, RepairServiceSettings  # noqa: F401  (Config: the old name)
from .net.scene_registry import SceneRegistry, UnknownScene
from .admission import FairQueue, OverQuota, QueueFull, WaitLine

#: the identity of a request sent on a key that names none (``<prefix>/repair``,
#: ``<prefix>/repair/<service id>``: older clients), and of the service's own recorded-path jobs
ANONYMOUS, RECORDED = "anonymous", "recorded-paths"
from .workers import WorkerHandle, start_all
from .preempt import Spares


@dataclass
class Job:
    request: RepairRequest
    task: dict
    digest: bytes
    received: float
    hard_timeout: float
    waiters: list = field(default_factory=list)  # callables taking the answer's bytes
    path_id: str | None = None
    identity: str = ANONYMOUS
    budget: float = 0.0  # seconds of repair it may take (its share of the identity's budget in flight)
    started: float = 0.0  # when a worker took it (monotonic)


def _blocking():
    import zenoh
    return zenoh.CongestionControl.BLOCK


class RepairService:
    """One repair service on a zenoh session. Thread safe; ``start()`` then ``close()``."""

    def __init__(self, config: RepairServiceSettings, session):
        self.config, self.session = config, session
        self.sid = config.service_id
        self._links = None  # LinkWatch, from start()
        self.keys = Keys(config.prefix)
        self.registry = SceneRegistry(config.scene_dir)
        # recorded paths count only towards the whole queue: their publisher is the recorder,
        # and a burst of episodes ending at once must not be refused for being one identity
        self._queue = FairQueue(config.queue_limit, config.identity_queue, config.identity_budget, exempt=(RECORDED,))
        self._lock = threading.Lock()
        self._cache = ReplyCache(config.cache_size, config.cache_bytes)  # guarded by _lock
        self._inflight: dict[str, Job] = {}
        self._latencies: deque = deque(maxlen=1000)
        self._line = WaitLine(config.workers)  # the busy reply's retry_after
        self.served = self.failed = self.rejected_busy = self.rejected_quota = self.busy_workers = 0
        # recorded paths heard on paths/*, and those left to other shards (what tests wait on)
        self.auto_received = self.auto_skipped = 0
        self.state = "starting"
        self._started = time.monotonic()
        self._handles: list[WorkerHandle] = []
        self._runners: list[threading.Thread] = []
        self._running: dict[int, tuple] = {}  # worker index -> (handle, job) it runs (workers only, not spares)
        self._busy: dict[str, int] = {}  # identity -> its jobs running (paused ones too, on spares too)
        self._busy_ids: frozenset = frozenset()  # the same, read without the lock (FairQueue.take's filter)
        self._spares = Spares(self, config.spare_workers, config.preempt_after)
        self._decls: list = []
        self._token = self._paths_sub = None
        self._closed = threading.Event()
        for mod in config.plugins:  # strategies from plugins must be known here to validate requests
            __import__(mod)

    # --- lifecycle -----------------------------------------------------------------------
    def start(self) -> "RepairService":
        from .net.link_watch import LinkWatch
        c = self.config
        self._links = LinkWatch(self.session)
        self._handles = [WorkerHandle(i, c.scene_dir, c.plugins, c.worker_threads, memory_mb=c.worker_memory_mb or None)
                         for i in range(c.workers)]
        start_all(self._handles)
        for h in self._handles:
            t = threading.Thread(target=self._runner, args=(h,), name=f"{self.sid}-runner-{h.index}", daemon=True)
            t.start()
            self._runners.append(t)
        try:
            self._spares.start()
        except BaseException:
            self._closed.set()
            for h in self._handles:
                h.close(0.5)
            raise
        s = self.session
        self._decls.append(s.declare_queryable(self.keys.repair, lambda q: self._on_query(q, self.keys.repair),
                                               complete=True))
        mine = self.keys.repair_at(self.sid)
        self._decls.append(s.declare_queryable(mine, lambda q: self._on_query(q, mine), complete=True))
        # <prefix>/repair/<id>/<identity>: what the client sends on (its identity, for fairness)
        self._decls.append(s.declare_queryable(f"{mine}/*", lambda q: self._on_query(q, mine), complete=True))
        self._decls.append(s.declare_queryable(self.keys.status(self.sid), self._on_status, complete=True))
        if c.auto_repair:
            self._paths_sub = s.declare_subscriber(self.keys.paths_all, self._on_path)
        self.state = "running"
        # the token last: a client that sees it can be served at once
        self._token = s.liveliness().declare_token(self.keys.alive(self.sid))
        self._log(f"repair service {self.sid} ready: {c.workers} worker(s) + {c.spare_workers} spare, queue "
                  f"{c.queue_limit}, prefix "
                  f"{c.prefix!r}, auto-repair {'on' if c.auto_repair else 'off'}")
        return self

    def close(self) -> None:
        """Stop: leave the network view, reject queued work, let running work finish within
        ``drain_timeout`` (then stop it), undeclare everything, stop the workers."""
        if self._closed.is_set():
            return
        self._closed.set()
        if self._links is not None:
            self._links.close()
        self.state = "stopping"
        if self._token is not None:
            self._token.undeclare()
        if self._paths_sub is not None:
            self._paths_sub.undeclare()
        for _, job, _ in self._queue.drain():  # queued but not started: the client can retry elsewhere
            self._finish(job, ("error", "shutting_down", "the service stopped before running this request"))
        deadline = time.monotonic() + self.config.drain_timeout
        runners, handles = self._runners + self._spares.threads, self._handles + self._spares.handles
        for t in runners:  # a paused request is continued when its spare's is done
            t.join(max(0.0, deadline - time.monotonic()))
        for h in handles:
            h.closed = True
            if any(t.is_alive() for t in runners):
                h.interrupt()  # the runner then reports shutting_down to its job's waiters
        for t in runners:
            t.join(5.0)
        for d in self._decls:
            d.undeclare()
        for h in handles:
            h.close()
        self._log(f"repair service {self.sid} stopped: served {self.served}, failed {self.failed}")

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # --- status ----------------------------------------------------------------------------
    def status(self) -> StatusReply:
        with self._lock:
            lat = statistics.median(self._latencies) if self._latencies else None
        return StatusReply(self.sid, self.config.workers, self.busy_workers, self._queue.qsize(),
                           self.config.queue_limit, self.served, self.failed, self.rejected_busy, lat,
                           time.monotonic() - self._started, self.registry.names(), self.config.auto_repair,
                           self.state, self._links.reconnects if self._links else 0)

    def _on_status(self, query) -> None:
        try:
            query.reply(self.keys.status(self.sid), encode(self.status()))
        finally:
            query.drop()

    # --- admission -------------------------------------------------------------------------
    def _on_query(self, query, key: str) -> None:
        received = time.monotonic()
        payload = query.payload.to_bytes() if query.payload is not None else b""
        asked = str(query.key_expr)  # a reply's key must be the query's own (it may name an identity)

        def answer(data: bytes, q=query):
            try:
                # a reply's congestion control is the query's: the client asks with BLOCK
                q.reply(asked, data)
            except Exception as e:  # the querier may be gone: nothing to do but note it
                self._log(f"reply failed: {e}")
            finally:
                q.drop()

        try:
            if self._closed.is_set():
                raise ProtocolError("shutting_down", "the service is stopping")
            req = decode(payload, self.config.limits, expect="repair_request")
            self._admit(req, digest(payload), answer, received, identity=self._identity(asked, key))
        except ProtocolError as e:
            self._reject(e, answer)
        except Exception as e:  # never let a bug leave the query unanswered
            self._reject(ProtocolError("internal", f"{type(e).__name__}: {e}"), answer)

    def _identity(self, asked: str, key: str) -> str:
        """The identity a query names: the chunk after ``key`` (``<prefix>/repair/<id>/<identity>``),
        else ``ANONYMOUS``. In secure mode the router's ACL lets an operator send only on its own
        name; in open mode it is what the client says (one session's default: its zenoh id)."""
        rest = asked[len(key):].lstrip("/") if asked.startswith(key) else ""
        if not rest:
            return ANONYMOUS
        try:
            return check_id(rest, "identity")
        except ValueError as e:
            raise ProtocolError("invalid_field", str(e)) from None

    def _on_path(self, sample) -> None:
        """A recorded path: repair it if it falls in this service's shard, publish the result."""
        path_id = Keys.chunk(sample.key_expr)
        k, n = self.config.auto_shard
        mine = zlib.crc32(path_id.encode()) % n == k
        with self._lock:
            self.auto_received += 1
            self.auto_skipped += not mine
        if not mine:
            return
        out_key = self.keys.repaired(path_id)

        def publish(data: bytes):
            try:
                self.session.put(out_key, data, congestion_control=_blocking())
            except Exception as e:
                self._log(f"publish on {out_key} failed: {e}")

        payload = sample.payload.to_bytes()
        fingerprint = digest(payload)
        rid = f"auto:{path_id}:{fingerprint.hex()}"  # the same path again: the cached answer
        try:
            if self._closed.is_set():
                raise ProtocolError("shutting_down", "the service is stopping", rid)
            pm = decode(payload, self.config.limits, expect="path")
            if not pm.scene:
                raise ProtocolError("invalid_field", f"recorded path {path_id!r} names no scene: cannot repair it", rid)
            pm.path_id = path_id
            c = self.config
            req = RepairRequest(rid, pm.scene, pm, list(c.auto_methods) if c.auto_methods else None, {}, None, None,
                                c.auto_seed, c.auto_time_budget, c.auto_query)
            self._admit(req, fingerprint, publish, time.monotonic(), path_id=path_id, identity=RECORDED)
        except ProtocolError as e:
            e.request_id = e.request_id or rid
            self._reject(e, publish)
        except Exception as e:
            self._reject(ProtocolError("internal", f"{type(e).__name__}: {e}", rid), publish)

    def _reject(self, e: ProtocolError, waiter) -> None:
        with self._lock:
            if e.code == "busy":
                self.rejected_busy += 1
            elif e.code == "over_quota":
                self.rejected_quota += 1
            else:
                self.failed += 1
        waiter(encode(ErrorReply.from_exception(e, self.sid)))

    def _admit(self, req: RepairRequest, fingerprint: bytes, waiter, received: float, path_id: str | None = None,
               identity: str = ANONYMOUS) -> None:
        rid = req.request_id
        with self._lock:
            hit = self._cache.get(rid, fingerprint)  # a retry of a finished request: its answer (or conflict)
            if hit is None and rid in self._inflight:
                job = self._inflight[rid]
                if job.digest != fingerprint:
                    raise ProtocolError("conflict", f"request id {rid!r} is in use for a different request", rid)
                job.waiters.append(waiter)  # a retry while the first try runs: one repair, two replies
                return
        if hit is not None:
            waiter(hit)
            return
        job = self._prepare(req, fingerprint, received, path_id)
        job.identity = identity
        job.waiters.append(waiter)
        with self._lock:
            if rid in self._inflight:  # lost a race with an identical request: join it
                self._inflight[rid].waiters.append(waiter)
                return
            if self._closed.is_set():
                raise ProtocolError("shutting_down", "the service is stopping", rid)
            try:
                self._queue.put(identity, job, job.budget)
            except QueueFull:
                e = ProtocolError("busy", f"service {self.sid} has {self.config.queue_limit} requests queued; "
                                  "retry later or on another service", rid)
                e.retry_after = self._line.turned_away(rid)
                raise e from None
            except OverQuota as why:
                e = ProtocolError("over_quota", f"service {self.sid}: {why}; retry when one of them is done "
                                  "(pathmod serve repair --identity-queue, --identity-budget)", rid)
                e.retry_after = self._line.turned_away(rid)  # in line like a busy one: spaced out
                raise e from None
            self._line.admitted(rid)
            self._inflight[rid] = job

    def _prepare(self, req: RepairRequest, fingerprint: bytes, received: float, path_id) -> Job:
        """Everything that can be checked without running the repair."""
        rid, c = req.request_id, self.config
        try:
            scene = self.registry.get(req.scene)
        except UnknownScene as e:
            raise ProtocolError("unknown_scene", str(e), rid) from None
        except Exception as e:  # a scene file that fails to load is the server's problem, named
            raise ProtocolError("unknown_scene", f"scene {req.scene!r} cannot be loaded: {e}", rid) from None
        states = fit_states(req.path.states, scene.space, c.limits, rid)
        budget = c.default_time_budget if req.time_budget is None else req.time_budget
        if budget > c.max_time_budget:
            raise ProtocolError("invalid_field", f"time_budget {budget:g} s exceeds this service's limit of "
                                f"{c.max_time_budget:g} s", rid)
        # the one validation of the request's settings; the worker gets them as plain data and
        # rebuilds them without checking again
        from pathmod.repair import make_settings, settings_to_data
        try:
            settings = make_settings(req.methods, req.params, req.seed, budget, req.postprocess,
                                     req.path_evaluator or "valid")
        except (ValueError, TypeError, KeyError) as e:
            raise ProtocolError("bad_settings", str(e).strip("'\""), rid) from None
        task = {"scene": req.scene, "states": states, "settings": settings_to_data(settings), "query": req.query,
                "timed": req.timed, "timestamps": req.path.timestamps,
                "reply": {"request_id": rid, "service": self.sid, "path_id": path_id or req.path.path_id,
                          "scene": req.scene, "seed": req.seed, "metadata": req.path.metadata,
                          "received": received, "sent": None}}
        # the timed repair runs after the repair, in the same worker: its own time on top
        timed = TIMED_GRACE_S if req.timed is not None else 0.0
        return Job(req, task, fingerprint, received, budget + c.timeout_grace + timed, path_id=path_id or req.path.path_id,
                   budget=budget)

    # --- running ---------------------------------------------------------------------------
    def _runner(self, handle: WorkerHandle) -> None:
        while True:
            try:
                _, job, _ = self._queue.get(timeout=0.2)  # the timeout only bounds how late an idle runner sees close()
            except queue.Empty:
                if self._closed.is_set():
                    return
                continue
            if self._closed.is_set():
                self._finish(job, ("error", "shutting_down", "the service stopped before running this request"))
                continue
            self._run_on(handle, job, primary=True)

    def _run_on(self, handle: WorkerHandle, job: Job, primary: bool) -> None:
        """Run ``job`` on ``handle`` (a worker's, or a spare's: services/preempt.py) and answer it."""
        with self._lock:
            self.busy_workers += primary
            if primary:
                self._running[handle.index] = (handle, job)
            self._busy[job.identity] = self._busy.get(job.identity, 0) + 1
            self._busy_ids = frozenset(self._busy)
        job.task["reply"]["sent"] = job.started = t0 = time.monotonic()
        try:
            answer = handle.run(job.task, job.hard_timeout)
        except Exception as e:
            answer = ("error", "internal", f"{type(e).__name__}: {e}")
        self._line.ran(time.monotonic() - t0 - handle.held())
        if self._closed.is_set() and answer[0] == "error" and answer[1] in ("worker_crashed", "timeout"):
            answer = ("error", "shutting_down", "the service stopped while this request ran")
        with self._lock:
            self.busy_workers -= primary
            if primary:
                self._running.pop(handle.index, None)
            left = self._busy.pop(job.identity, 1) - 1
            if left:
                self._busy[job.identity] = left
            self._busy_ids = frozenset(self._busy)
        self._finish(job, answer)

    def _finish(self, job: Job, answer: tuple) -> None:
        """Cache and send the answer; the worker has already encoded a successful reply."""
        req, now = job.request, time.monotonic()
        if answer[0] == "ok":
            data, ok = answer[1], True
        else:
            data, ok = encode(ErrorReply(answer[1], answer[2], req.request_id, self.sid)), False
        self._queue.done(job.identity, job.budget)
        with self._lock:
            if ok:
                self._cache.put(req.request_id, job.digest, data)
                self.served += 1
                self._latencies.append(now - job.received)
            else:
                self.failed += 1
            self._inflight.pop(req.request_id, None)
            waiters = list(job.waiters)
        for w in waiters:
            w(data)

    def _log(self, msg: str) -> None:
        (self.config.log or (lambda m: print(m, file=sys.stderr, flush=True)))(msg)


def main(config: RepairServiceSettings, stop: threading.Event | None = None, ready: threading.Event | None = None) -> int:
    """Serve until ``stop`` is set or SIGINT/SIGTERM arrives; returns an exit code."""
    import zenoh
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    # the configuration first: a bad scene directory or plugin is its own one-line error, not
    # hidden behind "cannot connect" when the router is not up yet (every command is a client now)
    SceneRegistry(config.scene_dir)
    for mod in config.plugins:
        importlib.import_module(mod)
    with zenoh.open(config.zenoh if config.zenoh is not None else zenoh.Config()) as session:
        service = RepairService(config, session)
        try:
            service.start()
            if ready is not None:
                ready.set()
            while not stop.wait(0.2):
                pass
        finally:
            service.close()
    return 0
