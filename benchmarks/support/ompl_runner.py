"""One seeded OMPL run in its own process: ``python -m benchmarks.support.ompl_runner SCENE PATH.npy SEED TIME [RUNS]``
(RUNS: comma-separated ``ompl-repair``, ``ompl-rrtconnect``; default both).

OMPL's ``RNG.setSeed`` only works before the first random draw, so each seed needs a fresh
process (FIELD_NOTES). The state validity checker is a plain Python callable around *our*
checker, the motion-check resolution is ours as a fraction of the space's extent, and the SO(3)
weight makes OMPL's distance equal ours (OMPL's SO(3) distance is half the rotation angle), so
both sides discretise edges the same way. Prints one JSON line: for "ompl-repair" (the input path
through ``PathSimplifier.simplify(path, TIME)``: simplifyMax's loop, which runs ``checkAndRepair``,
bounded by the time limit) and "ompl-rrtconnect"
(RRTConnect from start and goal, then ``simplifyMax``): the states, seconds and validity checks;
plus the OMPL space, its extent and the resolution it checks motions at (equal to ours). Joint
scenes (arms) get a ``RealVectorStateSpace`` with the joints' bounds: OMPL's Euclidean distance
and linear interpolation are ours, so the same resolution gives the same states on an edge.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np


def _setup(scene, checker):
    from ompl import base as ob, geometric as og
    sp = scene.space
    if sp.kind == "se3":
        space = ob.SE3StateSpace()
        b = ob.RealVectorBounds(3)
        for k in range(3):
            b.setLow(k, float(sp.low[k]))
            b.setHigh(k, float(sp.high[k]))
        space.setBounds(b)
        space.setSubspaceWeight(1, 2.0 * sp.rotation_weight)

        def to_q(s):
            r = s.rotation()
            return np.array([s.getX(), s.getY(), s.getZ(), r.w, r.x, r.y, r.z])

        def from_q(s, q):
            s.setXYZ(float(q[0]), float(q[1]), float(q[2]))
            r = s.rotation()
            r.w, r.x, r.y, r.z = (float(v) for v in q[3:])
    else:
        space = ob.RealVectorStateSpace(sp.dim)
        b = ob.RealVectorBounds(sp.dim)
        for k in range(sp.dim):
            b.setLow(k, float(sp.low[k]))
            b.setHigh(k, float(sp.high[k]))
        space.setBounds(b)

        def to_q(s):
            return np.array([s[k] for k in range(sp.dim)])

        def from_q(s, q):
            for k in range(sp.dim):
                s[k] = float(q[k])
    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(lambda s: checker.is_valid(to_q(s)))
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(checker.resolution / si.getMaximumExtent())
    si.setup()
    return ss, si, space, to_q, from_q


def _path(og, ob, si, space, from_q, states):
    p = og.PathGeometric(si)
    for q in states:
        s = space.allocState()
        from_q(s, q)
        p.append(s)
    return p


def _states(p, to_q):
    return np.array([to_q(p.getState(i)) for i in range(p.getStateCount())])


def main(argv) -> int:
    scene_name, path_file, seed, time_limit = argv[0], argv[1], int(argv[2]), float(argv[3])
    runs = set(argv[4].split(",")) if len(argv) > 4 else {"ompl-repair", "ompl-rrtconnect"}
    from ompl import base as ob, geometric as og, util as ou
    ou.RNG.setSeed(seed)  # before any draw: this process's whole OMPL RNG sequence follows
    ou.setLogLevel(ou.LOG_ERROR)
    from pathmod.scenes import load_scene
    scene = load_scene(scene_name)
    checker = scene.checker()
    states = np.load(path_file)
    checker.valid_batch(states)  # warm the batch checker, as the pathmod side does
    ss, si, space, to_q, from_q = _setup(scene, checker)
    # what OMPL was given, so the caller can verify it is our space at our resolution
    out = {"space": f"{type(space).__name__}({scene.space.dim})", "extent": si.getMaximumExtent(),
           "resolution": si.getStateValidityCheckingResolution() * si.getMaximumExtent()}
    # 1. OMPL repair + simplify of the operator's path: simplifyMax's loop (checkAndRepair
    # inside) bounded by the time limit, as simplify(path, maxTime) does; unbounded it took
    # minutes on some inputs here
    if "ompl-repair" in runs:
        p = _path(og, ob, si, space, from_q, states)
        c0, t0, u0 = checker.stats.states, time.perf_counter(), time.process_time()
        og.PathSimplifier(si).simplify(p, time_limit)
        out["ompl-repair"] = {"states": _states(p, to_q).tolist(), "seconds": time.perf_counter() - t0,
                              "cpu_seconds": time.process_time() - u0, "checks": checker.stats.states - c0}
    if "ompl-rrtconnect" not in runs:
        sys.stdout.write(json.dumps(out) + "\n")
        sys.stdout.flush()
        return 0
    # 2. OMPL RRTConnect from scratch, then simplifyMax
    start, goal = space.allocState(), space.allocState()
    from_q(start, scene.start)
    from_q(goal, scene.goal)
    ss.setStartAndGoalStates(start, goal)
    ss.setPlanner(og.RRTConnect(si))
    c0, t0, u0 = checker.stats.states, time.perf_counter(), time.process_time()
    solved = ss.solve(time_limit)
    exact = bool(solved) and ss.haveExactSolutionPath()
    res = {"solved": exact}
    if exact:
        p = ss.getSolutionPath()
        og.PathSimplifier(si).simplifyMax(p)
        res["states"] = _states(p, to_q).tolist()
    res["seconds"] = time.perf_counter() - t0
    res["cpu_seconds"] = time.process_time() - u0
    res["checks"] = checker.stats.states - c0
    out["ompl-rrtconnect"] = res
    sys.stdout.write(json.dumps(out) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    import os
    code = main(sys.argv[1:])
    os._exit(code)  # skip nanobind's leak report and slow teardown
