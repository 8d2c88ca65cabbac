"""Spare workers: another identity's request is served while a long one is paused (issue 23).

The fair queue (services/admission.FairQueue) decides who runs next, but not what a request
that is already running does to the others: on a one-worker service, one identity's request
that takes its whole 2 s budget made another's 0.13 s repair wait for it (8.7x its time alone).
So the service keeps ``spare_workers`` spare worker processes. When every worker is busy, an
identity with nothing running has a request queued, and a worker's request (another identity's)
has run at least ``preempt_after`` seconds, a spare takes the waiting request and that worker is
stopped (SIGSTOP) until the spare is done, then continued (SIGCONT). The spare then serves the
next identity that waits with nothing running, while the request it stands in for stays paused.

What holds:
- At most ``workers`` requests run at once, as the operator configured: a spare runs only while
  the worker it stands in for is stopped. The one exception is bounded: a request is held at
  most its own budget in all (then it runs on, beside the spare's request until that one ends),
  so its answer comes at most its budget later than it would have.
- The paused seconds are not the request's: its clocks, its budget and the service's overrun
  kill exclude them (services/workers.py); the reply's ``timings`` say how long it was paused.
- A worker or spare that dies while paused or running gives its request ``worker_crashed`` and
  is replaced, as any worker (the paused one is continued before anything else happens to it).
- Memory: each spare is one more worker process (about 36 MB resident at start, from the fork
  server's preloaded modules, plus each scene's checker once loaded: the spare loads the scenes
  the workers have, so the request it takes finds its scene ready).
- ``spare_workers`` 0: no spares and no pausing (a request waits for a worker).
"""

from __future__ import annotations

import threading
import time

from .workers import WorkerHandle, WorkerStartError, start_all


class Spares:
    """The spare workers of one ``RepairService`` and the thread that drives each one."""

    def __init__(self, service, n: int, preempt_after: float):
        self.svc, self.n, self.after = service, n, preempt_after
        self.handles: list[WorkerHandle] = []
        self.threads: list[threading.Thread] = []
        self.preempted = 0  # requests stopped for another identity's
        self.served = 0  # requests a spare ran

    def start(self) -> None:
        c = self.svc.config
        self.handles = [WorkerHandle(c.workers + k, c.scene_dir, c.plugins, c.worker_threads,
                                     memory_mb=c.worker_memory_mb or None) for k in range(self.n)]
        start_all(self.handles)
        for h in self.handles:
            t = threading.Thread(target=self._loop, args=(h,), name=f"{self.svc.sid}-spare-{h.index}", daemon=True)
            t.start()
            self.threads.append(t)

    def _loop(self, spare: WorkerHandle) -> None:
        svc, tried, gen = self.svc, set(), spare.restarts
        while not svc._closed.is_set():
            if spare.restarts != gen:  # a new process: it has no scene yet
                tried, gen = set(), spare.restarts
            self._ready(spare, tried)
            pick, wake = self._pick()
            if pick is None:
                svc._queue.wait(wake)
                continue
            handle, job, task = pick
            hog = job.identity
            allow = lambda i: i != hog and i not in svc._busy_ids  # noqa: E731  (the queue's lock is held)
            got = svc._queue.take(allow)
            if got is None:
                continue
            paused = handle.pause(task, job.budget)
            with svc._lock:
                self.preempted += paused
            try:
                while got is not None and not svc._closed.is_set():
                    with svc._lock:
                        self.served += 1
                    svc._run_on(spare, got[1], primary=False)
                    if not paused or not handle.paused():  # continued (its cap) or never stopped: done
                        break
                    got = svc._queue.take(allow)  # the next identity waiting with nothing running
            finally:
                if paused:
                    handle.resume(task)

    def _pick(self):
        """``((worker, job, task number), 0)`` to stop for an identity that waits with nothing
        running, or ``(None, seconds to look again)``."""
        svc, now = self.svc, time.monotonic()
        with svc._lock:
            if svc.busy_workers < svc.config.workers:
                return None, 0.5  # a worker is free (its runner takes the request): a put wakes us
            waiting = [i for i in svc._queue.waiting() if i not in svc._busy_ids]
            if not waiting:
                return None, 0.5
            best, wake = None, 0.5
            for handle, job in svc._running.values():
                task, held = handle.task(), handle.held()
                if not task or handle.paused() or held >= job.budget:
                    continue
                ran = now - job.started - held
                if ran < self.after:
                    wake = min(wake, self.after - ran)
                elif best is None or ran > best[0]:  # the one that has run longest
                    best = (ran, handle, job, task)
        if best is None:
            return None, max(wake, 0.005)
        return best[1:], 0.0

    def _ready(self, spare: WorkerHandle, tried: set) -> None:
        """Load the scenes the workers have into ``spare`` (once each), so a request it takes
        does not wait for its scene."""
        have = set().union(*(set(h.scenes) for h in self.svc._handles))
        for name in sorted(have - spare.scenes - tried):
            if self.svc._closed.is_set():
                return
            tried.add(name)
            try:
                spare.run({"scene": name, "warm": True}, spare.start_timeout)
            except WorkerStartError:
                return
