"""A hard end for a repair's checks: the time budget bounds the whole call, not only its search.

The strategies and post-processing stages stop themselves at the modifier's deadline (they
look at ``Context.deadline`` between steps). What they cannot bound is a single long check: the
input's metrics, a path verdict, the strict re-check, a quality figure. ``hard_stop(checker,
at)`` makes every check of ``checker`` that starts after ``at`` (``time.monotonic()``) raise
``OutOfTime``: checkers count each check in ``checker.stats`` before or right after running it,
so the counter is where the stop is placed, whatever the checker and without a branch in its
hot path when no stop is set. The callers (``repair``, ``modify``) catch it and return what
they have, with a verdict that says the time ran out and during what.
"""

from __future__ import annotations

import time
from contextlib import contextmanager

from .validity.base import CheckStats

#: ``repair``'s hard end, as a share of the budget past its start: the search stops at its own
#: deadline (leaving time for the verdict), and any check after this raises ``OutOfTime``;
#: the rest (writing the file, printing) takes milliseconds, so the command ends within 1.1x
HARD = 1.05


class OutOfTime(Exception):
    """The time budget ran out during a check (``hard_stop``)."""


class _StoppingStats(CheckStats):
    """``CheckStats`` whose ``states`` counter raises ``OutOfTime`` once ``stop_at`` has passed."""

    #: ``Checker.valid_batch`` counts (and so may stop) every this many states: 64 ms of a
    #: 1 ms-a-state checker, nothing next to the C loop's one call per batch
    chunk = 64

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)
        if name == "states" and time.monotonic() > self.__dict__.get("stop_at", float("inf")):
            raise OutOfTime


@contextmanager
def hard_stop(checker, at: float | None):
    """While inside, any check ``checker`` counts after ``at`` raises ``OutOfTime`` (None: no stop).
    Nested stops keep the earliest: a part's own stop (the bridge's, at the modifier's deadline)
    never outlives the repair's."""
    if at is None or checker is None:
        yield
        return
    old = checker.stats
    at = min(at, old.__dict__.get("stop_at", float("inf")))
    new = _StoppingStats.__new__(_StoppingStats)
    new.__dict__.update(states=old.states, edges=old.edges, stop_at=at)
    checker.stats = new
    try:
        yield
    finally:
        old.states, old.edges = new.__dict__["states"], new.__dict__["edges"]
        checker.stats = old


def stop_of(checker) -> float | None:
    """The hard stop ``checker`` is under (``time.monotonic()``), or None."""
    return None if checker is None else checker.stats.__dict__.get("stop_at")


def expired(at: float | None) -> bool:
    return at is not None and time.monotonic() > at


def check(stats) -> None:
    """Raise ``OutOfTime`` if ``stats`` (a checker's) is under a hard stop that has passed: for
    work that is not counted as checks (a checker's distances)."""
    if time.monotonic() > getattr(stats, "__dict__", {}).get("stop_at", float("inf")):
        raise OutOfTime
