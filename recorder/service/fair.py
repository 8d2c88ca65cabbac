"""A small thread pool that is fair between identities (the recorder's finisher and exports).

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

    def __init__(self, workers: int, name: str, max_queued: int | None = None, on_error=None):
        self.max_queued = max_queued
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
