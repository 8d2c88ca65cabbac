"""What one validity call costs: single states, batches, edges (``pathmod bench validity``).

Measures, on one scene, the calls strategies and stages make: ``is_valid`` of one state,
``valid_batch`` of 8 and of 1000, and over every edge of the scene's original path (blocked
edges too, so early exit counts) ``segments``, ``edge_valid``, ``edge_last_valid``,
``motion_valid``, ``quick_then_full``, and ``edges_valid`` / ``path_motions_valid`` of the whole
path. Each row gives microseconds per call and per state checked, in CPU time of this process
on a one-thread checker (the machine is shared: CPU time is what the call costs, whatever else
runs), best of ``reps``.

This file uses only calls that older checkouts have too, and is run as a script against any
checkout (``--against REF`` in ``pathmod bench validity``): before and after in one run. It
also measures OMPL's per-check cost with the same checker when OMPL is installed: OMPL's
``isValid`` through the Python callable ``benchmarks/support/ompl_runner.py`` gives it, and OMPL's
``checkMotion`` on the same edges.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np


#: each timed run repeats the call list until it lasts at least this long (CPU seconds)
MIN_RUN = 0.05


def _cpu(fn, reps: int) -> float:
    """Best CPU seconds of one ``fn()`` over ``reps`` runs (after a warm-up run that also
    decides how many times a run repeats it, so a run is long enough to time)."""
    t = time.process_time()
    fn()
    k = max(1, int(MIN_RUN / max(time.process_time() - t, 1e-6)))
    best = float("inf")
    for _ in range(reps):
        t = time.process_time()
        for _ in range(k):
            fn()
        best = min(best, (time.process_time() - t) / k)
    return best


def _row(checker, name: str, calls: int, fn, reps: int) -> dict:
    s0 = checker.stats.states
    fn()
    states = checker.stats.states - s0
    sec = _cpu(fn, reps)
    return {"call": name, "calls": calls, "states": states, "us_per_call": 1e6 * sec / calls,
            "us_per_state": 1e6 * sec / states if states else None}


def measure(name: str, reps: int = 5, variant: str | None = None) -> dict:
    """Rows for scene ``name``. ``variant="mj_collision"``: the C loop without its pair plan."""
    from pathmod.scenes import load_scene
    from pathmod.validity import motion
    scene = load_scene(name)
    checker = scene.checker("mujoco", nthread=1)
    if variant == "mj_collision":
        from pathmod.validity.cloop import CLoop
        c = checker._cloop
        checker._cloop = CLoop(c.model, c._adr, 1, None, scene.space.low, scene.space.high, scene.space.kind)
    rng = np.random.default_rng(0)
    Q = scene.space.sample_uniform(rng, 1000)
    P = scene.original_path().states
    edges = list(zip(P[:-1], P[1:]))
    rows = [
        _row(checker, "is_valid", len(Q), lambda: [checker.is_valid(q) for q in Q], reps),
        _row(checker, "valid_batch(8)", len(Q) // 8, lambda: [checker.valid_batch(Q[i:i + 8]) for i in range(0, len(Q), 8)], reps),
        _row(checker, "valid_batch(1000)", 1, lambda: checker.valid_batch(Q), reps),
        _row(checker, "segments (per edge)", len(edges), lambda: [checker.segments(a, b) for a, b in edges], reps),
        _row(checker, "edge_valid", len(edges), lambda: [checker.edge_valid(a, b) for a, b in edges], reps),
        _row(checker, "edge_last_valid", len(edges), lambda: [checker.edge_last_valid(a, b) for a, b in edges], reps),
        _row(checker, "motion_valid", len(edges), lambda: [motion.motion_valid(checker, a, b) for a, b in edges], reps),
        _row(checker, "quick_then_full", len(edges), lambda: [motion.quick_then_full(checker, a, b) for a, b in edges], reps),
        _row(checker, "edges_valid(path)", 1, lambda: checker.edges_valid(P), reps),
        _row(checker, "path_motions_valid(path)", 1, lambda: motion.path_motions_valid(checker, P), reps),
    ]
    out = {"scene": name, "engine": checker.engine, "edges": len(edges), "rows": rows,
           "mode": getattr(checker._cloop, "mode", "mj_collision") if checker._cloop is not None else checker.engine}
    ompl = _ompl_rows(scene, checker, Q, edges, reps)
    if ompl:
        out["ompl"] = ompl
    return out


def _ompl_rows(scene, checker, Q, edges, reps) -> list | None:
    """OMPL calling this checker: ``si.isValid`` per state and ``si.checkMotion`` per edge."""
    try:
        from ompl import base as ob, util as ou  # noqa: F401
    except ImportError:
        return None
    try:
        from benchmarks.support.ompl_runner import _setup
    except ImportError:  # measuring a checkout from before benchmarks/support/ (--against)
        from benchmarks.ompl_runner import _setup
    ou.setLogLevel(ou.LOG_ERROR)
    ss, si, space, to_q, from_q = _setup(scene, checker)

    def state(q):
        s = space.allocState()
        from_q(s, q)
        return s

    S = [state(q) for q in Q]
    E = [(state(a), state(b)) for a, b in edges]
    rows = [_row(checker, "OMPL isValid", len(S), lambda: [si.isValid(s) for s in S], reps),
            _row(checker, "OMPL checkMotion", len(E), lambda: [si.checkMotion(a, b) for a, b in E], reps)]
    return rows


def main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="walls,hook_rigid,arm_shelf")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--variant", default=None)
    args = ap.parse_args(argv)
    res = [measure(n, args.reps, args.variant) for n in args.scenes.split(",")]
    sys.stdout.write(json.dumps(res) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
