"""``pathmod router``: a zenoh router in this process, so one machine needs nothing but pip.

zenoh-python can run a session in router mode; it routes between the peers and clients that
connect to it, exactly as the standalone ``zenohd`` does (without its plugins: no storages, no
REST). The default endpoint is ``tcp/127.0.0.1:7447``, which every other pathmod command
connects to when given no zenoh flags.
"""

from __future__ import annotations

import signal
import sys
import threading


def run_router(conf, stop: threading.Event | None = None, ready: threading.Event | None = None) -> int:
    """Route until ``stop`` is set or SIGINT/SIGTERM arrives."""
    import zenoh
    from .net.zenoh_config import describe_config
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(conf) as session:
        print(f"zenoh router {session.zid()} running ({describe_config(conf)})", file=sys.stderr, flush=True)
        if ready is not None:
            ready.set()
        while not stop.wait(0.2):
            pass
    return 0
