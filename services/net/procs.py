"""Small process and polling helpers shared by the demo, the benchmarks and the tests."""

from __future__ import annotations

import os
import signal
import subprocess
import time

#: the checkout holding pathmod, services and recorder (a subprocess must import these same ones)
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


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


def limit_memory(extra_mb: float) -> int:
    """Cap this process's address space (``RLIMIT_AS``) at its size now plus ``extra_mb`` MB, so an
    allocation past it raises MemoryError here instead of the kernel's OOM killer picking a
    victim on the machine. Returns the limit in bytes (0: ``extra_mb`` <= 0, nothing set)."""
    if not extra_mb or extra_mb <= 0:
        return 0
    import resource
    with open("/proc/self/status") as f:
        size = next((int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:")), 0)
    limit = size + int(extra_mb * 1024 * 1024)
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    return limit
