"""What the recorder counts, the errors its status shows, and the guard that keeps it running.

Every part of the service is handed the one :class:`Tally` (its counters and its recent errors)
and the one :class:`Guard`, instead of reaching into a shared object: a part's constructor says
what it may count. One bad message or job never stops the recorder: :class:`Guard` runs it,
hands an OSError to the store's health (recorder.service.store: a full disk is never an
``internal`` error) and counts anything else as ``internal_errors``.
"""

from __future__ import annotations

import collections
import traceback

TRACES = 10  # internal errors printed with their traceback (the rest are counted, and listed in status)


class Tally:
    """``counters`` (every status count) and ``errors`` (the last 20 messages). Threads share it:
    a Counter's ``+=`` and a bounded deque's ``append`` are single steps under the GIL."""

    def __init__(self):
        self.counters = collections.Counter()
        self.errors: collections.deque = collections.deque(maxlen=20)

    def error(self, counter: str, msg: str) -> None:
        self.counters[counter] += 1
        self.errors.append(msg)


class Guard:
    """``guard(what, fn, *args)`` runs ``fn(*args)``; a failure is counted, never raised."""

    def __init__(self, tally: Tally, store):
        self.tally, self.store = tally, store  # store: a StoreHealth (its ``failed(e, what)``)

    def __call__(self, what: str, fn, *args) -> None:
        try:
            fn(*args)
        except OSError as e:  # the store (a full disk, no descriptors): never an "internal" error
            self.store.failed(e, what)
        except Exception as e:  # one bad message never stops the recorder
            self.tally.error("internal_errors", f"{what}: {type(e).__name__}: {e}")
            if self.tally.counters["internal_errors"] <= TRACES:
                traceback.print_exc()

    def job(self, fn, *args) -> None:
        """The same for a queued job, named after its function."""
        self(getattr(fn, "__name__", "job"), fn, *args)
