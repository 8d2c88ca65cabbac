"""Small process and polling helpers shared by the demo, the benchmarks and the tests."""

from __future__ import annotations

import os
import signal
import subprocess
import time

#: the checkout holding pathmod, services and recorder (a subprocess must import these same ones)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def free_port() -> int:
    """A TCP port on 127.0.0.1 nobody listens on now (parallel runs get different ones)."""
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_env(**extra) -> dict:
    """This process's environment for a child Python, with the checkout first on PYTHONPATH (and
    ``extra`` variables set), so ``python -m pathmod.cli`` runs this code, installed or not."""
    return dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), **extra)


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
