"""What many tests share: waiting until something holds, and the process helpers.

``wait_for`` fails the test when its condition does not hold in time; ``wait_until`` (from
services.net.procs) returns None instead. Both poll; neither sleeps a fixed time to assert a
negative.
"""

from __future__ import annotations

from services.net.procs import child_env, free_port, stop_process, wait_until  # noqa: F401  (tests import them from here)


def wait_for(pred, timeout: float = 60.0, step: float = 0.05, what: str = "timed out"):
    """``pred()``'s first truthy value within ``timeout`` seconds (polled every ``step``); fails
    the test with ``what`` otherwise."""
    v = wait_until(pred, timeout, step)
    assert v, what
    return v
