"""A progress bar for long checks (``pathmod check/repair --progress``), on stderr.

The bar follows ``checker.stats.states`` from a small thread, so no check pays for it and every
kind of check (nodes, edges, single states) moves it. ``total`` starts as the guard's estimate
(the number the command's header prints); work beyond it (a repair's search) raises it as the
count passes it, and at the end it is the count itself, the number the result line prints: the
header, the bar and the result line never show three different totals.
"""

from __future__ import annotations

import sys
import threading
from contextlib import contextmanager


class _Bar:
    def __init__(self, total: int, interval: float):
        from tqdm import tqdm
        # exact counts with thousands separators, as the header and the result line print them
        self.bar = tqdm(total=total, file=sys.stderr, dynamic_ncols=True,
                        bar_format="{l_bar}{bar}| {n:,}/{total:,} checks [{elapsed}<{remaining}]")
        self.interval, self.checker, self.base = interval, None, 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="pathmod-progress", daemon=True)

    def watch(self, checker) -> None:
        self.checker, self.base = checker, checker.stats.states
        self.thread.start()

    def phase(self, name: str) -> None:
        """Name what runs now (a phase that checks nothing still shows, with its elapsed time)."""
        self.bar.set_description_str(name, refresh=True)

    @property
    def count(self) -> int:
        """Checks run since ``watch``."""
        return 0 if self.checker is None else self.checker.stats.states - self.base

    def _update(self, final: bool = False) -> None:
        if self.checker is not None:
            n = self.count
            if n > self.bar.total or final:  # past the estimate: the total follows the count
                self.bar.total = n
            self.bar.update(n - self.bar.n)

    def _run(self) -> None:
        while not self.stop.wait(self.interval):
            self._update()

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join()
        self._update(final=True)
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
