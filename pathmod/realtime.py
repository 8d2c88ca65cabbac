"""Pacing a fixed-rate loop (a haptic device loop at 1 kHz) so its frames start on time.

A frame that misses its 1 ms deadline has usually not been slow: it started late, because the
host ran something else when its tick came (measured: 52 of 54 missed frames on an idle machine
"woke late"). What a process can do about it, all best effort and reported in ``granted``:

- real-time priority (``SCHED_FIFO``), so ordinary processes cannot take the CPU from the loop;
- pinned to one CPU (the last by default), so it does not migrate and keeps its caches;
- its memory locked as the loop touches it (``mlockall`` with ``MCL_ONFAULT``): a page the loop
  has used is never paged out again (file-backed pages such as library code are dropped under
  memory pressure, or by a kernel reclaimer such as DAMON's ``pageout``, and a major fault costs
  milliseconds), without faulting in every mapped page up front (plain ``MCL_CURRENT`` made a
  70 MB process resident at 240 MB, 470 MB with zenoh: libraries in full);
- the GIL handed over within ``switch_interval`` (100 us) when another thread holds it: Python
  forces a holder to release it only every 5 ms by default, so a zenoh callback running Python
  in the same process delayed the loop by up to 5 ms (measured: 3.9% missed frames with a
  thread running Python 3 ms every 50 ms, 0.2% with 100 us);
- the cyclic garbage collector frozen and off while the loop runs (a collection of a big heap
  takes milliseconds); ``gc_interval`` runs a young-generation pass, which costs tens of
  microseconds, only in a frame's slack;
- the wait split: ``time.sleep`` until ``spin`` seconds before the tick, then spinning on the
  clock, because a sleeping process wakes up to tens of microseconds late (more on a shared
  virtual machine), and a spinning one on time.

What it cannot do: a host that does not schedule the virtual CPU at all (steal time; on a
virtual machine whose CPU quota is spent, the host stops it until its next period) delays the
loop anyway; ``pathmod bench feedback`` measures that floor with a bare loop paced the same way
at the same time and reports the steal time, so its table separates misses the step causes from
misses the host causes (docs/recorder.md, "Deadlines"; tools/rtprobe.c is the same loop in C).

Usage::

    with RealtimeLoop(period=1e-3) as loop:
        for k in range(n):
            loop.wait(loop.t0 + k * loop.period)   # returns when the tick has come
            step()

Only one thread should run a ``RealtimeLoop`` (scheduler, affinity and the collector are the
process's or the calling thread's); leaving the ``with`` block undoes what entering did.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
import time
from dataclasses import dataclass

_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


@dataclass(frozen=True)
class RealtimeSettings:
    """What a paced loop asks of the system; every field has a default (``priority=0``,
    ``cpu=None``, ``lock_memory=False``, ``gc_off=False`` and ``spin=0`` give a plain loop)."""

    #: SCHED_FIFO priority to ask for (1-99; 0: stay an ordinary process). When it is refused,
    #: the loop tries a better nice value instead
    priority: int = 10
    #: pin the loop to this CPU (-1: the last one the process may use; None: do not pin)
    cpu: int | None = -1
    #: lock the process's memory as it is touched (mlockall, MCL_ONFAULT where the kernel has
    #: it), so no frame waits for a page the loop used before to be read back in
    lock_memory: bool = True
    #: freeze the heap and turn the cyclic collector off while the loop runs
    gc_off: bool = True
    #: with the collector off, a young-generation pass at most this often (seconds), in a
    #: frame's slack; 0: never
    gc_interval: float = 1.0
    #: seconds before each tick the loop stops sleeping and spins on the clock (0: sleep only)
    spin: float = 200e-6
    #: the interpreter's switch interval while the loop runs (seconds; None: leave it): how long
    #: the loop waits at most for the GIL another thread holds
    switch_interval: float | None = 100e-6

    def __post_init__(self):
        if not 0 <= int(self.priority) <= 99:
            raise ValueError(f"priority must be 0..99, got {self.priority}")
        if not (self.spin >= 0 and self.gc_interval >= 0):
            raise ValueError("spin and gc_interval must be non-negative")
        if self.switch_interval is not None and not self.switch_interval > 0:
            raise ValueError(f"switch_interval must be positive or None, got {self.switch_interval}")


def _libc():
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None


class RealtimeLoop:
    """A paced loop's context (see the module docstring). ``period``: seconds per frame;
    ``t0``: the first tick (default: 10 ms after entering, on ``time.perf_counter``'s clock,
    which is CLOCK_MONOTONIC on Linux and so shared by processes)."""

    def __init__(self, period: float, settings: RealtimeSettings | None = None, t0: float | None = None):
        if not period > 0:
            raise ValueError("period must be positive")
        self.period = float(period)
        self.settings = settings or RealtimeSettings()
        self.t0 = t0
        self.granted: dict = {}
        self._undo = []
        self._next_gc = 0.0

    # --- entering and leaving --------------------------------------------------------------
    def __enter__(self) -> "RealtimeLoop":
        s = self.settings
        try:
            self.granted = {"priority": self._priority(s.priority), "cpu": self._pin(s.cpu),
                            "memory_locked": self._lock() if s.lock_memory else False,
                            "gc_off": self._gc_off() if s.gc_off else False, "spin_us": round(s.spin * 1e6),
                            "switch_interval_us": self._switch(s.switch_interval)}
        except BaseException:
            self.__exit__()  # what was already changed goes back
            raise
        if self.t0 is None:
            self.t0 = time.perf_counter() + 0.01
        self._next_gc = time.perf_counter() + s.gc_interval
        return self

    def __exit__(self, *exc) -> None:
        while self._undo:
            try:
                self._undo.pop()()
            except (OSError, ValueError):
                pass

    def describe(self) -> str:
        g = self.granted
        return (f"{g.get('priority')}, CPU {g.get('cpu') if g.get('cpu') is not None else 'any'}, memory "
                f"{'locked' if g.get('memory_locked') else 'not locked'}, gc {'off' if g.get('gc_off') else 'on'}, "
                f"spin {g.get('spin_us')} us"
                + (f", GIL switch {g['switch_interval_us']} us" if g.get("switch_interval_us") else ""))

    def _priority(self, prio: int) -> str:
        if prio > 0 and hasattr(os, "sched_setscheduler"):
            try:
                old = os.sched_getscheduler(0), os.sched_getparam(0)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
                self._undo.append(lambda: os.sched_setscheduler(0, old[0], old[1]))
                return f"SCHED_FIFO {prio}"
            except (PermissionError, OSError):
                pass
        if prio > 0:
            try:
                before = os.nice(0)
                os.nice(-10)
                self._undo.append(lambda: os.nice(10))
                return f"nice {os.nice(0)} (from {before})"
            except (PermissionError, OSError):
                pass
        return f"normal (nice {os.nice(0)})"

    def _pin(self, cpu):
        if cpu is None or not hasattr(os, "sched_setaffinity"):
            return None
        allowed = sorted(os.sched_getaffinity(0))
        want = allowed[-1] if cpu == -1 else int(cpu)
        if want not in allowed:
            raise ValueError(f"CPU {want} is not one this process may use ({allowed})")
        os.sched_setaffinity(0, {want})
        self._undo.append(lambda: os.sched_setaffinity(0, allowed))
        return want

    def _lock(self) -> bool:
        libc = _libc()
        if libc is None or not hasattr(libc, "mlockall"):
            return False
        # MCL_ONFAULT (Linux >= 4.4) locks pages as they are touched; an older kernel says EINVAL
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) != 0 and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            return False  # EPERM / ENOMEM: no CAP_IPC_LOCK and a small RLIMIT_MEMLOCK
        self._undo.append(lambda: libc.munlockall())
        return True

    def _switch(self, interval):
        if interval is None:
            return None
        old = sys.getswitchinterval()
        sys.setswitchinterval(interval)
        self._undo.append(lambda: sys.setswitchinterval(old))
        return round(interval * 1e6)

    def _gc_off(self) -> bool:
        was = gc.isenabled()
        gc.collect()
        gc.freeze()  # what exists now is never scanned again: the collections left are small
        gc.disable()

        def undo():
            gc.unfreeze()
            if was:
                gc.enable()
        self._undo.append(undo)
        return True

    # --- the wait ------------------------------------------------------------------------------
    def wait(self, tick: float) -> float:
        """Return at ``tick`` (``time.perf_counter`` seconds), or at once if it has passed; the
        time it returned at."""
        clock = time.perf_counter
        now = clock()
        s = self.settings
        if s.gc_off and s.gc_interval > 0 and now >= self._next_gc and tick - now > s.spin + 2e-4:
            gc.collect(0)  # in the slack, well before the tick
            self._next_gc = now + s.gc_interval
            now = clock()
        rest = tick - s.spin - now
        if rest > 0:
            time.sleep(rest)
        now = clock()
        while now < tick:
            now = clock()
        return now


def steal_seconds(cpu: int | None = None) -> float | None:
    """The time the host did not run this virtual CPU (``cpu``; None: all of them) while it had
    work, so far, in seconds: /proc/stat's steal column (10 ms resolution). None where the system
    does not report it."""
    want = "cpu" if cpu is None else f"cpu{int(cpu)}"
    try:
        with open("/proc/stat") as f:
            for line in f:
                fields = line.split()
                if fields[0] == want and len(fields) > 8:
                    return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError):
        pass
    return None
