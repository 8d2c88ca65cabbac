"""``pathmod bench burst``: a burst of requests on one service that cannot take them all at once.

200 requests (``--quick``: 50) from as many client threads at the same moment, on one repair
service in another process with 1 worker and a queue of 8, so most are turned away ``busy`` at
first. Each request is a valid path with no post-processing (the repair is only its evaluation,
a few milliseconds: the load is the point). Two client policies, in alternating rounds
(``--seeds`` of them) so a slow spell of the machine falls on both:

- ``hint``: the client waits for the busy reply's ``retry_after`` (its turn in the service's
  line, services/admission.py), plus up to 20% jitter;
- ``backoff``: it ignores the hint: exponential backoff with full jitter, from 50 ms to 2 s.

Per policy: requests served, re-sends per request (median, 90th percentile, max), the wait of a
request from first send to answer (median, max) and the burst's wall time. Target (issue #12):
all served, median re-sends <= 5.
"""

from __future__ import annotations

import json
import os
import statistics
import threading
import time

import numpy as np

from benchmarks.service import _Service
from services.client import RepairClient, RetryPolicy
from services.net.procs import free_port

from benchmarks.support import common_args

POLICIES = {"hint": RetryPolicy(seed=1), "backoff": RetryPolicy(use_hints=False, seed=1)}


def burst(session, policy: RetryPolicy, path, n: int) -> dict:
    """``n`` simultaneous requests through one fresh client; its retry histogram and the waits."""
    with RepairClient(session, retry=policy) as client:
        client.services(refresh=True)
        go, waits, errors = threading.Event(), [], []

        def one(i):
            go.wait()
            t = time.monotonic()
            try:
                client.repair("narrow", path, {"postprocess": []}, timeout=300, seed=i, time_budget=5)
                waits.append(time.monotonic() - t)
            except Exception as e:  # noqa: BLE001 (counted and reported)
                errors.append(f"{type(e).__name__}: {e}")
        threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
        for t in threads:
            t.start()
        t0 = time.monotonic()
        go.set()
        for t in threads:
            t.join()
        wall = time.monotonic() - t0
        resends = sorted(k for k, c in client.stats["retries"].items() for _ in range(c))
    return {"requests": n, "served": len(waits), "errors": errors[:3], "seconds": wall, "resends": resends,
            "waits": sorted(waits)}


def _valid_path():
    from pathmod.repair import make_settings, repair
    from pathmod.scenes import load_scene
    scene = load_scene("narrow")
    r = repair(scene, scene.original_path(), make_settings(seed=1, time_budget=10))
    if not r.accepted:
        raise RuntimeError("could not make a valid narrow path for the burst")
    return r.path.states


def add_args(p) -> None:
    common_args(p, seeds=5)  # rounds of the burst (at most 10)


def run(args) -> int:
    import zenoh
    from services.net.zenoh_config import loopback_config
    quick = getattr(args, "quick", False)
    n = 50 if quick else 200
    rounds = 1 if quick else max(1, min(getattr(args, "seeds", 3) or 3, 10))
    path = _valid_path()
    port = free_port()
    out = {"requests": n, "rounds": rounds, "cpus": os.cpu_count(), "load_before": os.getloadavg()[0],
           "policies": {k: [] for k in POLICIES}}
    with zenoh.open(loopback_config(port, listen=True)) as session:
        # one client session stands for 200 clients: its identity may fill the whole queue
        svc = _Service(port, 1, "bench-burst", extra=("--queue", "8", "--identity-queue", "8"))
        try:
            with RepairClient(session) as c:
                svc.wait(c)
                c.repair("narrow", path, {"postprocess": []}, timeout=120)  # the worker loads the scene
            for _ in range(rounds):
                for name, policy in POLICIES.items():
                    out["policies"][name].append(burst(session, policy, path, n))
        finally:
            svc.stop()
    out["load_after"] = os.getloadavg()[0]
    print(format_table(out))
    if getattr(args, "json", None):
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    ok = all(r["served"] == n and statistics.median(r["resends"]) <= 5 for r in out["policies"]["hint"])
    return 0 if ok else 1


def format_table(res: dict) -> str:
    lines = [f"A burst of {res['requests']} requests on one service (1 worker, queue 8), {res['rounds']} alternating "
             f"round(s); {res['cpus']} cores, load average {res['load_before']:.1f} before, {res['load_after']:.1f} after",
             f"{'policy':<9}{'served':>8}{'re-sends median':>17}{'p90':>6}{'max':>6}{'mean':>7}"
             f"{'wait median s':>15}{'max s':>8}{'burst s':>9}"]
    for name, runs in res["policies"].items():
        for r in runs:
            rs, w = np.array(r["resends"] or [0]), np.array(r["waits"] or [0.0])
            lines.append(f"{name:<9}{r['served']:>5}/{r['requests']:<3}{np.median(rs):>16.1f}{np.percentile(rs, 90):>6.0f}"
                         f"{rs.max():>6}{rs.mean():>7.1f}{np.median(w):>15.2f}{w.max():>8.2f}{r['seconds']:>9.2f}")
    lines.append("target: every request served, median re-sends <= 5 (hint)")
    return "\n".join(lines)
