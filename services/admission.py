"""The busy reply's wait hint: requests turned away, in line, and when each one's turn comes.

A service whose queue is full answers ``busy`` at once. Without a hint, a burst of clients
retries blindly: most come back while the queue is still full and are turned away again (the
issue #12 measurement: 200 requests, 17,226 busy replies). With one, the n-th request turned
away is told to come back after about the time n queued repairs take on the service's workers
(``retry_after``, seconds): the turned-away requests return roughly one per freed slot, in the
order they first arrived. A request that comes back keeps its place in line; one that was
admitted, or has not come back within ``expiry`` seconds, leaves it.

The queue itself, :class:`FairQueue`: admitted requests per identity (the client's name in its
request key), taken fairly, with a bound per identity on requests waiting and on seconds of
repair budget in flight (issue 23: 16 maximum-budget requests from one client held a one-worker
service for ~32 minutes).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field


@dataclass
class WaitLine:
    """``workers``: repairs that run at once. Seconds per repair: the lower quartile of the last
    64 (``first_guess`` before 4 have run): an estimate too low costs the client one more busy
    reply, one too high leaves workers idle while clients wait, so it errs low. ``expiry``:
    seconds after which a request that has not come back has given up. ``max_wait``: the longest
    hint given (a request far back in line checks again meanwhile, as the estimate may be off)."""

    workers: int
    first_guess: float = 0.01
    expiry: float = 60.0
    max_wait: float = 2.0
    _line: OrderedDict = field(default_factory=OrderedDict, repr=False)  # request id -> last seen (monotonic)
    _runs: deque = field(default_factory=lambda: deque(maxlen=64), repr=False)  # seconds per repair, recent
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def ran(self, seconds: float) -> None:
        """One repair took ``seconds`` on a worker."""
        with self._lock:
            self._runs.append(seconds)

    def seconds_per_repair(self) -> float:
        with self._lock:
            runs = sorted(self._runs)
        # too few to tell a typical repair from the first one (which loads the scene): the guess
        return runs[len(runs) // 4] if len(runs) >= 4 else self.first_guess

    def turned_away(self, request_id: str, now: float | None = None) -> float:
        """Put (or keep) ``request_id`` in line; the seconds it should wait before trying again."""
        now = time.monotonic() if now is None else now
        per = self.seconds_per_repair()
        with self._lock:
            while self._line:  # the oldest first: drop those that gave up
                rid, seen = next(iter(self._line.items()))
                if now - seen <= self.expiry:
                    break
                del self._line[rid]
            self._line[request_id] = now  # one already in line keeps its place (assignment does not move a key)
            position = list(self._line).index(request_id) + 1
        return min(self.max_wait, position * per / max(1, self.workers))

    def admitted(self, request_id: str) -> None:
        with self._lock:
            self._line.pop(request_id, None)

    def __len__(self) -> int:
        with self._lock:
            return len(self._line)


class QueueFull(Exception):
    """The whole queue is full (the service answers ``busy``)."""


class OverQuota(Exception):
    """One identity has as much queued, or as many budget-seconds in flight, as it may."""


class FairQueue:
    """Admitted jobs, queued per identity and taken fairly: ``get`` serves, of the identities with
    a job waiting, the one served longest ago (never served first, then the oldest job), so one
    identity's flood waits behind its own jobs, not in front of everyone's. Bounds: ``limit``
    jobs queued in all (beyond: ``QueueFull``); per identity ``per_identity`` queued and
    ``budget_s`` seconds of repair budget in flight, queued or running, until ``done`` (beyond:
    ``OverQuota``). ``exempt`` identities (the service's own recorded-path jobs) count only towards
    ``limit``. Thread safe."""

    def __init__(self, limit: int, per_identity: int, budget_s: float, exempt=()):
        self.limit, self.per_identity, self.budget_s = limit, per_identity, budget_s
        self.exempt = frozenset(exempt)
        self._q: dict[str, deque] = {}
        self._in_flight: dict[str, float] = {}  # identity -> budget seconds queued or running
        self._served: dict[str, int] = {}  # identity -> the turn it was last served at
        self._turn = self._seq = self._n = 0
        self._cv = threading.Condition()

    def put(self, identity: str, job, budget: float) -> None:
        with self._cv:
            if self._n >= self.limit:
                raise QueueFull(f"{self._n} requests queued")
            if identity not in self.exempt:
                queued, held = len(self._q.get(identity, ())), self._in_flight.get(identity, 0.0)
                if queued >= self.per_identity:
                    raise OverQuota(f"{identity!r} has {queued} requests queued here (at most {self.per_identity})")
                if held + budget > self.budget_s:
                    raise OverQuota(f"{identity!r} has {held:g} s of repair budget in flight here; {budget:g} s more "
                                    f"would pass its {self.budget_s:g} s")
            self._seq += 1
            self._q.setdefault(identity, deque()).append((self._seq, job, budget))
            self._in_flight[identity] = self._in_flight.get(identity, 0.0) + budget
            self._n += 1
            self._cv.notify_all()  # the runners and the spares' watch (``wait``) alike

    def get(self, timeout: float):
        """``(identity, job, budget)``, fairly; ``queue.Empty`` after ``timeout`` s with none."""
        import queue
        with self._cv:
            if not self._n and not self._cv.wait_for(lambda: self._n > 0, timeout):
                raise queue.Empty
            return self._pop(min(self._q, key=self._order))

    def take(self, allow):
        """Like ``get``, among the identities ``allow(identity)`` accepts (called with the queue's
        lock held: it must not take another lock), without waiting; None if none has a job."""
        with self._cv:
            who = [i for i in self._q if allow(i)]
            return self._pop(min(who, key=self._order)) if who else None

    def wait(self, timeout: float) -> None:
        """Until a job is put, or ``timeout`` s."""
        with self._cv:
            self._cv.wait(timeout)

    def waiting(self) -> list[str]:
        """The identities with a job queued."""
        with self._cv:
            return list(self._q)

    def _order(self, who: str):  # the identity served longest ago first (never: -1), then the oldest job
        return self._served.get(who, -1), self._q[who][0][0]

    def _pop(self, who: str):
        dq = self._q[who]
        _, job, budget = dq.popleft()
        if not dq:
            del self._q[who]
        self._n -= 1
        self._turn += 1
        self._served[who] = self._turn
        if len(self._served) > 4 * self.limit + 64:  # forget identities long gone (bounded memory)
            for i in sorted(self._served, key=self._served.get)[:len(self._served) // 2]:
                if i not in self._q:
                    del self._served[i]
        return who, job, budget

    def done(self, identity: str, budget: float) -> None:
        """A job taken by ``get`` (or drained) has finished: its budget leaves the identity's share."""
        with self._cv:
            left = self._in_flight.get(identity, 0.0) - budget
            if left > 1e-9:
                self._in_flight[identity] = left
            else:
                self._in_flight.pop(identity, None)

    def drain(self) -> list:
        """Every queued ``(identity, job, budget)``, removed (shutdown)."""
        with self._cv:
            out = [(who, job, b) for who, dq in self._q.items() for _, job, b in dq]
            self._q.clear()
            self._n = 0
            return out

    def qsize(self) -> int:
        with self._cv:
            return self._n

    def in_flight(self, identity: str) -> float:
        with self._cv:
            return self._in_flight.get(identity, 0.0)
