"""The store's health: checked writable at start, and what an OSError of it means.

An OSError from the store is never an ``internal`` error (issue 23): a full disk is
``disk_full`` (the samples wait in memory, bounded, and are written when space returns), no more
descriptors is ``too_many_files``, anything else ``store_error``; each has its own counter in the
recorder's status and its own code in control replies (services.net.errors.ERROR_CODES).
"""

from __future__ import annotations

import errno
import os
import time

DISK_RETRY_S = 0.2  # while the store cannot be written, how often writing is tried again
MAX_EXPORTS = 4  # exports one identity may have waiting (beyond: "busy")

#: what an OSError means for the store: its own counter and reply code, never ``internal``
STORE_ERRNOS = {errno.ENOSPC: "disk_full", errno.EDQUOT: "disk_full", errno.EMFILE: "too_many_files",
                errno.ENFILE: "too_many_files"}


class StoreHealth:
    """Whether the store can be written now: ``state`` (``ok`` or the code of the last failure),
    ``retry_at`` (while not ok: when writing is tried again) and ``held_bytes`` (samples kept in
    memory meanwhile). Written by whichever part's write failed (``failed``) and by the writer
    thread's flush (``recovered``); read by the intake (hold the samples or count them lost) and
    by status."""

    def __init__(self, tally, name: str):
        self.tally, self.name = tally, name  # tally: the recorder's counters and errors
        self.state = "ok"  # ok | disk_full | too_many_files | store_error (status "store")
        self.retry_at = 0.0
        self.held_bytes = 0  # bytes in the writers' buffers when the last write failed (plus since)

    def failed(self, e: OSError, what: str) -> None:
        """A write to the store failed: its own counter (``disk_full``, ``too_many_files``,
        ``store_error``), the state for status and devices, and a retry soon."""
        code = store_code(e)
        self.tally.counters[code] += 1
        if self.state != code:
            self.tally.errors.append(f"store: {what}: {e.strerror or e} ({code}): samples held in memory, retried "
                                     f"every {DISK_RETRY_S:g} s")
            print(f"recorder {self.name}: store {code.replace('_', ' ')}: {what}: {e.strerror or e}", flush=True)
        self.state = code
        self.retry_at = time.monotonic() + DISK_RETRY_S

    def recovered(self) -> None:
        """A write succeeded again."""
        if self.state != "ok":
            self.tally.errors.append(f"store writable again ({self.held_bytes} bytes were held)")
            print(f"recorder {self.name}: store writable again", flush=True)
        self.state = "ok"
        self.held_bytes = 0


class StoreError(RuntimeError):
    """The store cannot be used (not a directory, not writable): the one line a command prints."""


def store_code(e: OSError) -> str:
    """``disk_full``, ``too_many_files`` or ``store_error``: what an OSError of the store is."""
    return STORE_ERRNOS.get(e.errno, "store_error")


def check_store(store: str) -> None:
    """Make the store if it is missing and prove it writable (a probe file created and removed);
    StoreError otherwise. A read-only store used to receive 3,001 samples and store none while the
    operator was told success (issue 23)."""
    if os.path.exists(store) and not os.path.isdir(store):
        raise StoreError(f"store {store!r} is not a directory")
    try:
        os.makedirs(store, exist_ok=True)
    except OSError as e:
        raise StoreError(f"store {store!r} cannot be used: {e.strerror or e}") from None
    probe = os.path.join(store, f".pathmod-write-probe-{os.getpid()}")
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        try:
            os.write(fd, b"x")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        raise StoreError(f"store {store!r} is not writable: {e.strerror or e}") from None
