"""Small process and polling helpers shared by the demo, the benchmarks and the tests."""

from __future__ import annotations

import signal
import subprocess
import time


def wait_until(pred, timeout: float, step: float = 0.05):
    """Poll ``pred()`` until it returns something truthy (returned) or ``timeout`` s pass (None)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return None


def stop_process(p: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGINT (the services' clean shutdown), then SIGKILL if it does not exit in ``timeout`` s."""
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    return p.returncode
