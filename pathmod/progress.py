"""A progress bar for long checks (``pathmod check/repair --progress``), on stderr.

The bar follows ``checker.stats.states`` from a small thread, so no check pays for it and every
kind of check (nodes, edges, single states) moves it; ``total`` is the guard's estimate.
"""

from __future__ import annotations

import sys
import threading
from contextlib import contextmanager


class _Bar:
    def __init__(self, total: int, interval: float):
        from tqdm import tqdm
        self.bar = tqdm(total=total, unit="checks", unit_scale=True, file=sys.stderr, dynamic_ncols=True)
        self.interval, self.checker, self.base = interval, None, 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="pathmod-progress", daemon=True)

    def watch(self, checker) -> None:
        self.checker, self.base = checker, checker.stats.states
        self.thread.start()

    def _update(self) -> None:
        if self.checker is not None:
            self.bar.update(self.checker.stats.states - self.base - self.bar.n)

    def _run(self) -> None:
        while not self.stop.wait(self.interval):
            self._update()

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join()
        self._update()
        self.bar.close()


@contextmanager
def progress_bar(checker=None, total: int = 0, interval: float = 0.2):
    """A bar on stderr for ``total`` expected checks; call ``.watch(checker)`` to start it."""
    bar = _Bar(total, interval)
    if checker is not None:
        bar.watch(checker)
    try:
        yield bar
    finally:
        bar.close()
