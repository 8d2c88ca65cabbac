"""``pathmod bench service``: what the network costs, and how throughput scales with workers.

1. Round-trip overhead: the same repair of a 1000-node path run locally (``repair()``) and
   through a repair service in another process (zenoh on loopback, 1 worker). Reported per
   request as ``round trip - repair time measured inside the worker`` (paired, so the repair's
   own run-to-run noise cancels), and as the difference of the two medians. Two requests: a
   valid 1000-node path (the repair is only its evaluation, so the overhead dominates) and the
   walls scene's 1002-node original (a real repair). The worker gets as many MuJoCo threads as
   the local checker has, so both sides do the same work.
   The floor: a bare zenoh queryable in another process (``echo``) that waits as long as the
   repair took and answers with as many bytes, asked with the same request bytes. It is the
   part of the overhead no service on this bus and machine avoids, measured in the same run:
   loopback zenoh, and waking processes that sat idle while the repair ran (on this virtual
   machine an idle CPU is handed back to the host, and waking it costs a few tenths of a
   millisecond per process, so a 250 ms repair costs more overhead than a 5 ms one).
2. Throughput: narrow-sized requests (the 502-node original, one seed each) sent by 4 client
   threads to a service with 1 worker and to one with 2, in alternating rounds (both services
   stay up: an idle pool costs nothing); the target is 2 workers >= 80% of twice 1.
   Every worker gets one MuJoCo thread here, so the comparison is of the pool, not of MuJoCo's
   own batch threading (a lone worker would otherwise use every core for its batches).

Targets: overhead <= 2 ms median; throughput ratio >= 0.8. Numbers depend on the machine's free
cores: on a shared 2-core machine the 2-worker run competes with the client and other load.
"""

from __future__ import annotations

import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import threading
import time

import numpy as np

from services.client import RepairClient
from services.net.procs import ROOT, child_env, free_port, wait_until

from benchmarks.support import common_args



class _Service:
    """``pathmod serve repair`` in a subprocess on a loopback port (the benchmark's session listens)."""

    def __init__(self, port: int, workers: int, sid: str, worker_threads: int = 1, extra=()):
        env = child_env()
        self.sid = sid
        self.proc = subprocess.Popen([sys.executable, "-m", "pathmod.cli", "serve", "repair", "--id", sid,
                                      "--workers", str(workers), "--worker-threads", str(worker_threads),
                                      "--no-auto-repair", "--max-time-budget", "600", *extra,
                                      "-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"],
                                     cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def wait(self, client, timeout=60.0):
        end = time.monotonic() + timeout
        while self.sid not in client.services(refresh=True):
            if time.monotonic() > end or self.proc.poll() is not None:
                raise RuntimeError(f"repair service {self.sid} did not come up")
            time.sleep(0.2)

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def echo_main(port: int) -> None:
    """The floor's queryable (``python -m benchmarks.service echo PORT``): on ``pathmod/bench/echo``
    with parameters ``wait=<s>;bytes=<n>``, sleep ``wait`` seconds and reply with ``n`` bytes."""
    import zenoh
    from services.net.zenoh_config import loopback_config
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(loopback_config(port)) as session:
        def on_query(q):
            time.sleep(float(q.parameters.get("wait", "0")))
            q.reply(q.key_expr, bytes(int(q.parameters.get("bytes", "0"))))
        # keep both: zenoh undeclares what is garbage collected
        queryable = session.declare_queryable("pathmod/bench/echo", on_query, complete=True)
        token = session.liveliness().declare_token("pathmod/bench/echo-alive")
        stop.wait()
        token.undeclare()
        queryable.undeclare()


def _floor(session, payload: bytes, wait: float, reply_bytes: int, reps: int) -> float:
    """Median of (round trip - wait) of a bare zenoh get to the echo queryable, in seconds."""
    import zenoh
    key = f"pathmod/bench/echo?wait={wait:.6f};bytes={reply_bytes}"
    out = []
    for i in range(reps + 1):
        t = time.perf_counter()
        replies = session.get(key, payload=payload, timeout=60, consolidation=zenoh.ConsolidationMode.NONE,
                              congestion_control=zenoh.CongestionControl.BLOCK)
        r = next(iter(replies), None)
        dt = time.perf_counter() - t
        if r is None or r.ok is None:
            raise RuntimeError("the echo queryable did not answer")
        if i:  # the first one warms up
            out.append(dt - wait)
    return statistics.median(out)


def _valid_path(scene, n=1000):
    """A collision-free n-node path (the start, drifting 5 cm along x in free space)."""
    from pathmod.path import Path
    q = np.repeat(scene.start[None], n, 0)
    q[:, 0] += np.linspace(0.0, 0.05, n)
    return Path(q, scene.space)


def overhead(client, reps: int, echo: bool = True) -> list[dict]:
    from pathmod.repair import make_settings, repair
    from pathmod.scenes import load_scene
    from services.client import request_from_settings
    from services.net.protocol import encode
    rows = []
    cases = [("valid 1000-node path (narrow)", "narrow", _valid_path(load_scene("narrow")), "path"),
             ("walls original, 1002 nodes", "walls", load_scene("walls").original_path(), "scene")]
    for label, name, path, query in cases:
        scene = load_scene(name)
        settings = make_settings(seed=1)
        checker = scene.checker()
        repair(scene, path, settings, checker, query=query)  # warm-up
        local = []
        for _ in range(reps):
            t = time.perf_counter()
            repair(scene, path, settings, checker, query=query)
            local.append(time.perf_counter() - t)
        client.repair(name, path, settings, query=query, timeout=600)  # warm-up (worker loads the scene)
        rtt, paired, inner, reply_bytes = [], [], [], 0
        for _ in range(reps):
            t = time.perf_counter()
            r = client.repair(name, path, settings, query=query, timeout=600)
            dt = time.perf_counter() - t
            rtt.append(dt)
            paired.append(dt - r.timings["repair"])
            inner.append(r.timings["repair"])
            reply_bytes = len(encode(r))
        payload = encode(request_from_settings(name, path, settings, query=query))
        floor = _floor(client.session, payload, statistics.median(inner), reply_bytes, reps) if echo else None
        rows.append({"case": label, "nodes": len(path), "request_bytes": len(payload), "reply_bytes": reply_bytes,
                     "reps": reps, "local_ms": 1e3 * statistics.median(local),
                     "network_ms": 1e3 * statistics.median(rtt),
                     "paired_overhead_ms": 1e3 * statistics.median(paired),
                     "median_difference_ms": 1e3 * (statistics.median(rtt) - statistics.median(local)),
                     "floor_ms": None if floor is None else 1e3 * floor})
    return rows


class _PinnedClient(RepairClient):
    """A RepairClient that sends only to service ``sid`` (the throughput rounds address each pool)."""

    def __init__(self, session, sid: str):
        super().__init__(session)
        self.sid = sid

    def services(self, refresh: bool = False) -> list[str]:
        return [s for s in super().services(refresh) if s == self.sid]


def throughput(client, n: int, concurrency: int = 4) -> dict:
    from pathmod.repair import make_settings
    from pathmod.scenes import load_scene
    path = load_scene("narrow").original_path()
    client.repair("narrow", path, make_settings(seed=10_000), timeout=600)  # warm-up
    todo = list(range(n))
    lock = threading.Lock()
    errors = []

    def work():
        while True:
            with lock:
                if not todo:
                    return
                i = todo.pop()
            try:
                client.repair("narrow", path, make_settings(seed=i), timeout=600)
            except Exception as e:
                errors.append(repr(e))
    t = time.perf_counter()
    threads = [threading.Thread(target=work) for _ in range(concurrency)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t
    if errors:
        raise RuntimeError(f"{len(errors)} requests failed: {errors[0]}")
    return {"requests": n, "seconds": wall, "per_second": n / wall}


def add_args(p) -> None:
    common_args(p)


def run(args) -> int:
    import zenoh
    from services.net.zenoh_config import loopback_config
    quick = getattr(args, "quick", False)
    reps = 10 if quick else 50
    n, rounds = (8, 1) if quick else (16, 3)
    port = free_port()
    result = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                          "load_before": os.getloadavg()[0]}}
    with zenoh.open(loopback_config(port, listen=True)) as session, RepairClient(session) as client:
        # the overhead service's worker gets every core for its batches, as the local repair does
        svc = _Service(port, 1, "bench-overhead", worker_threads=os.cpu_count() or 1)
        echo = subprocess.Popen([sys.executable, "-m", "benchmarks.service", "echo", str(port)], cwd=ROOT,
                                env=child_env(),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            svc.wait(client)
            if not wait_until(lambda: list(session.liveliness().get("pathmod/bench/echo-alive", timeout=1.0)), 60):
                raise RuntimeError("the floor's echo queryable did not come up")
            result["overhead"] = overhead(client, reps)
        finally:
            svc.stop()
            echo.terminate()
            echo.wait(20)
        # both pools up at once, measured in alternating rounds, so a slow spell of the machine
        # falls on both rather than on whichever ran second; each client sends to one pool only
        svcs = [_Service(port, 1, "bench-1"), _Service(port, 2, "bench-2")]
        try:
            for svc in svcs:
                svc.wait(client)
            pinned = [_PinnedClient(session, svc.sid) for svc in svcs]
            runs: dict = {1: [], 2: []}
            for _ in range(rounds):
                for workers, c in zip((1, 2), pinned):
                    runs[workers].append(throughput(c, n))
            for workers, rs in runs.items():
                req, sec = sum(r["requests"] for r in rs), sum(r["seconds"] for r in rs)
                result[f"throughput_{workers}"] = {"requests": req, "seconds": sec, "per_second": req / sec,
                                                   "rounds": rs}
            for c in pinned:
                c.close()
        finally:
            for svc in svcs:
                svc.stop()
    result["machine"]["load_after"] = os.getloadavg()[0]
    t1, t2 = result["throughput_1"]["per_second"], result["throughput_2"]["per_second"]
    result["throughput_ratio"] = t2 / (2 * t1)
    print(format_table(result))
    if getattr(args, "json", None):
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


def format_table(res: dict) -> str:
    m = res["machine"]
    lines = [f"Round-trip overhead of a networked repair (1 worker, loopback; {m['cpus']} cores, load average "
             f"{m['load_before']:.1f} before, {m['load_after']:.1f} after)",
             f"{'request':<32}{'bytes':>8}{'local ms':>10}{'network ms':>12}{'overhead ms':>13}{'diff ms':>9}"
             f"{'floor ms':>10}{'ours ms':>9}",
             ]
    for r in res["overhead"]:
        fl = r.get("floor_ms")
        tail = f"{fl:>10.2f}{r['paired_overhead_ms'] - fl:>9.2f}" if fl is not None else ""
        lines.append(f"{r['case']:<32}{r['request_bytes']:>8}{r['local_ms']:>10.2f}{r['network_ms']:>12.2f}"
                     f"{r['paired_overhead_ms']:>13.2f}{r['median_difference_ms']:>9.2f}{tail}")
    lines += ["overhead = median(round trip - repair time inside the worker); diff = median(network) - "
              "median(local); target <= 2 ms",
              "floor = a bare zenoh get answered by another process after the same wait with as many bytes; "
              "ours = overhead - floor"]
    t1, t2 = res["throughput_1"], res["throughput_2"]
    ratios = [b["per_second"] / (2 * a["per_second"]) for a, b in zip(t1.get("rounds", ()), t2.get("rounds", ()))]
    by_round = f"; by round: {' '.join(f'{r:.2f}' for r in ratios)}" if len(ratios) > 1 else ""
    lines += ["", "Throughput, narrow-sized requests (502 nodes), 4 client threads",
              f"{'workers':<10}{'requests':>10}{'seconds':>10}{'req/s':>8}   (one MuJoCo thread per worker; "
              f"{len(t1.get('rounds', ())) or 1} alternating round(s))",
              f"{1:<10}{t1['requests']:>10}{t1['seconds']:>10.2f}{t1['per_second']:>8.2f}",
              f"{2:<10}{t2['requests']:>10}{t2['seconds']:>10.2f}{t2['per_second']:>8.2f}",
              f"2 workers / (2 x 1 worker) = {res['throughput_ratio']:.2f} (target >= 0.80){by_round}"]
    return "\n".join(lines)


if __name__ == "__main__":  # python -m benchmarks.service echo PORT (the floor's queryable)
    if len(sys.argv) == 3 and sys.argv[1] == "echo":
        echo_main(int(sys.argv[2]))
    else:
        sys.exit("usage: python -m benchmarks.service echo PORT (run by `pathmod bench service`)")
