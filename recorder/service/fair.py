"""Fairness between identities: a small thread pool (the recorder's finisher, exports, the live
worker) and the writer's intake lanes (:class:`Lanes`).

Jobs are queued per identity and the workers take them round-robin over the identities that have
any: one identity's two hundred start/stop episodes wait behind each other, not in front of
another operator's one (a single FIFO finisher finalised that one 19 minutes after its stop,
issue 23). ``shutdown(cancel=True)`` drops what has not started, so a stop under a backlog is
prompt; whatever was dropped is redone from the store at the next start (an episode whose file
has a footer but no final summary is finalised again).
"""

from __future__ import annotations

import collections
import threading
import time


def identity_of(mode: str, device: str, source: bytes | None) -> str:
    """Whose work a device's is. ``mode`` "owner" (a `pathmod secure` router enforces
    NAME.<...> device ids per user): ``user:<name>`` for such ids; otherwise the device session
    the stream is bound to, ``session:<token>`` (open mode: a session that forges a new token
    per device id gets a share per token, within the stream table's limits), or
    ``device:<id>`` when no session is known yet."""
    if mode == "owner" and "." in device:
        return "user:" + device.split(".", 1)[0]
    return "session:" + source.hex() if source else "device:" + device


class FairPool:
    """``submit(identity, fn, *args)``; ``max_queued`` per identity (None: unbounded) makes
    ``submit`` refuse (return False) beyond it."""

    def __init__(self, workers: int, name: str, max_queued: int | None = None, on_error=None, pause=None):
        """``pause()``: called before each job, outside the lock (may wait: the recorder's
        finishers let its writer catch up first)."""
        self.max_queued = max_queued
        self._pause = pause
        self._q: collections.OrderedDict[str, collections.deque] = collections.OrderedDict()
        self._cv = threading.Condition()
        self._closed = False
        self.running = 0
        self._on_error = on_error
        self._threads = [threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True)
                         for i in range(max(1, workers))]
        for t in self._threads:
            t.start()

    def submit(self, identity: str, fn, *args) -> bool:
        with self._cv:
            if self._closed:
                return False
            dq = self._q.get(identity)
            if dq is None:
                dq = self._q[identity] = collections.deque()
            elif self.max_queued is not None and len(dq) >= self.max_queued:
                return False
            dq.append((fn, args))
            self._cv.notify()
            return True

    def queued(self, identity: str | None = None) -> int:
        with self._cv:
            if identity is not None:
                return len(self._q.get(identity, ()))
            return sum(len(d) for d in self._q.values())

    def _take(self):
        identity, dq = next(iter(self._q.items()))
        job = dq.popleft()
        if dq:
            self._q.move_to_end(identity)  # the next identity goes next
        else:
            del self._q[identity]
        return job

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._closed:
                    self._cv.wait()
                if not self._q:
                    return
                fn, args = self._take()
                self.running += 1
            try:
                if self._pause is not None:
                    self._pause()
                fn(*args)
            except Exception as e:  # a job's failure is its own (the recorder's jobs report theirs)
                if self._on_error is not None:
                    self._on_error(fn, e)
            finally:
                # let go of the job before waiting again: a zenoh query it holds is answered
                # (its final reply sent) only once its last reference is gone
                fn = args = None
                with self._cv:
                    self.running -= 1
                    self._cv.notify_all()

    def shutdown(self, cancel: bool = True, timeout: float | None = 10.0) -> int:
        """Stop taking jobs; ``cancel``: drop the queued ones (returns how many). Waits up to
        ``timeout`` s for the running ones."""
        with self._cv:
            self._closed = True
            dropped = sum(len(d) for d in self._q.values()) if cancel else 0
            if cancel:
                self._q.clear()
            self._cv.notify_all()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout)
        return dropped


class Lanes:
    """The writer's intake: samples taken off zenoh's one queue into a lane per device session
    (its token) and handled lane by lane, each for up to ``slice_s`` per turn, so one session's
    expensive messages (another session's 400 start and stop samples, each an episode file
    opened or closed: ~0.7 ms) do not hold another's cheap ones (~0.05 ms) behind them: an
    operator's stop waited 0.4-1.3 s for them, most of its ``repair_ready_ms`` (issue 23). Per
    session the order is zenoh's. At most ``max_held`` samples are held here; the rest wait in
    zenoh's queue (which pushes back on the publishers when full). Writer thread only."""

    def __init__(self, max_held: int = 1024, slice_s: float = 0.001):
        self.max_held, self.slice_s = max_held, slice_s
        self._lanes: collections.OrderedDict[bytes, collections.deque] = collections.OrderedDict()
        self.held = 0

    def __bool__(self) -> bool:
        return self.held > 0

    def fill(self, sub, token_of) -> bool:
        """Take what ``sub`` (a zenoh FIFO handler) has, up to ``max_held``; True if it is empty."""
        lanes = self._lanes
        while self.held < self.max_held:
            smp = sub.try_recv()
            if smp is None:
                return True
            src = token_of(smp)
            lane = lanes.get(src)
            if lane is None:
                lane = lanes[src] = collections.deque()
            lane.append((str(smp.key_expr), smp.payload.to_bytes(), time.monotonic_ns(), src))
            self.held += 1
        return False

    def drain(self, handle, budget_s: float) -> None:
        """``handle(key, payload, rx_ns, src)`` for the held samples, lane by lane (each at
        least one sample and up to ``slice_s`` per turn), for up to ``budget_s`` in all."""
        lanes, clock = self._lanes, time.perf_counter
        t_end = clock() + budget_s
        while lanes:
            src, lane = next(iter(lanes.items()))
            t_lane = min(t_end, clock() + self.slice_s)
            while lane:
                handle(*lane.popleft())
                self.held -= 1
                if clock() >= t_lane:
                    break
            if lane:
                lanes.move_to_end(src)  # its turn is over: the next session's comes
            else:
                del lanes[src]
            if clock() >= t_end:
                return
