"""The busy reply's wait hint: requests turned away, in line, and when each one's turn comes.

A service whose queue is full answers ``busy`` at once. Without a hint, a burst of clients
retries blindly: most come back while the queue is still full and are turned away again (the
issue #12 measurement: 200 requests, 17,226 busy replies). With one, the n-th request turned
away is told to come back after about the time n queued repairs take on the service's workers
(``retry_after``, seconds): the turned-away requests return roughly one per freed slot, in the
order they first arrived. A request that comes back keeps its place in line; one that was
admitted, or has not come back within ``expiry`` seconds, leaves it.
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
