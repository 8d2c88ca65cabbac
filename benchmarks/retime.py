"""``pathmod bench retime``: the timed repair's cost and how much of the operator's timing it keeps.

For each scene, a 60 s scripted operator recording at 1 kHz (recorder.devices.scripted) and its
repair (``pathmod.repair``, the default pipeline, the recording's own ends). Rows:

- ``nothing repaired``: the repaired path is the recording's own valid path (the repair's
  result, walked at a human pace with a 1 s pause and 0.2 mm tremor: benchmarks/support/human.py), so the timed result should take the recording's time: duration ratio (target at most
  1.05x) and the share of it at exactly the operator's pace;
- ``repaired``: the scripted recording through the obstacles and its repair;

each with the time to retime (``pathmod.trajectory.retime`` after the repaired path is ready,
without and with the validity check of every state; target at most 50 ms without; the median
of ``--repeat`` runs, wall clock and this process's CPU time, since on a shared machine the
wall clock also counts other processes' turns), the same retiming with toppra's Python passes
and numpy's sampling in place of pathmod.topp's C (``py ms``, interleaved in the same run, so
the ratio holds whatever the load), samples, limits used and whether every limit and state
held. Limits: ``--vmax/--amax`` are not flags here; each scene's row uses limits above what its
scripted operator does (printed).
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from benchmarks.support import common_args

TARGET_MS = 50.0
TARGET_RATIO = 1.05
SCENES = {"walls": ((6.0, 8.0), (60.0, 80.0)), "arm_shelf": ((2.0,), (12.0,))}


def add_args(p) -> None:
    common_args(p, scenes=", ".join(SCENES), seconds="recording length in seconds (default 60)")
    p.add_argument("--repeat", type=int, default=5, help="timed runs per row, median printed (default 5; --quick 2)")


def _timed(fn, repeat):
    """Median wall and CPU milliseconds of ``repeat`` calls, and the last result."""
    walls, cpus, out = [], [], None
    for _ in range(max(1, repeat)):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append((time.perf_counter() - t0) * 1e3)
        cpus.append((time.process_time() - c0) * 1e3)
    return float(np.median(walls)), float(np.median(cpus)), out


def _human(space, path, seconds, rng):
    from benchmarks.support.human import human_timing
    t, q, _ = human_timing(space, path, seconds, rng)
    return t, q


def run(args) -> int:
    from pathmod import topp
    from pathmod import trajectory as tj
    from pathmod.path import Path
    from pathmod.repair import make_settings, repair
    from pathmod.scenes import load_scene
    from recorder.devices.scripted import simulate
    from recorder.devices.routes import route_for
    seconds = getattr(args, "seconds", None) or (10.0 if args.quick else 60.0)
    names = args.scenes.split(",") if getattr(args, "scenes", None) else list(SCENES)
    repeat = 2 if args.quick and getattr(args, "repeat", 5) == 5 else getattr(args, "repeat", 5)
    rows = []
    print(f"passes: {'C (pathmod.topp)' if topp.available() else 'toppra (no C: ' + str(topp.error) + ')'}; "
          f"median of {repeat} runs")
    print(f"{'scene':<11}{'case':<18}{'samples':>8}{'retime ms':>11}{'cpu ms':>8}{'py ms':>8}{'+check ms':>11}"
          f"{'duration x':>12}{'at op pace':>11}{'v use':>7}{'a use':>7}  ok")
    for name in names:
        scene = load_scene(name)
        v, a = SCENES.get(name, (None, None))
        lim = tj.limits_for(scene, v, a)
        states, _ = simulate(route_for(scene), scene.space, 1e-3, seconds, 1)
        t = np.arange(len(states)) * 1e-3
        rep = repair(scene, Path(states, scene.space), make_settings(seed=1), query="path").path.states
        tj.retime(scene.space, rep[:3], lim)  # imports (toppra brings matplotlib) paid once
        checker = scene.checker()
        cases = [("nothing repaired", rep, _human(scene.space, rep, seconds, np.random.default_rng(0))),
                 ("repaired", rep, (t, states))]
        for case, path, (tt, qq) in cases:
            walls, cpus, pys = [], [], []
            for _ in range(max(1, repeat)):  # interleaved: both see the same load
                w, c, tr = _timed(lambda: tj.retime(scene.space, path, lim, operator=(tt, qq)), 1)
                walls.append(w)
                cpus.append(c)
                with topp.disabled():
                    pys.append(_timed(lambda: tj.retime(scene.space, path, lim, operator=(tt, qq)), 1)[0])
            ms, cpu, py = float(np.median(walls)), float(np.median(cpus)), float(np.median(pys))
            ms_c, _, trc = _timed(lambda: tj.retime(scene.space, path, lim, operator=(tt, qq), checker=checker), 1)
            m = trc.metadata
            ratio = trc.duration / (tt[-1] - tt[0])
            pace = sum(s["kept_s"] for s in trc.stretches if s["kind"] == "operator") / (tt[-1] - tt[0])
            ok = m["within_limits"] and m.get("valid")
            rows.append({"scene": name, "case": case, "samples": len(trc.t), "retime_ms": ms, "retime_cpu_ms": cpu,
                         "python_passes_ms": py, "with_check_ms": ms_c, "repeat": repeat,
                         "duration_ratio": ratio, "operator_pace_share": pace, "velocity_use": m["velocity_use"],
                         "acceleration_use": m["acceleration_use"], "within_limits": m["within_limits"],
                         "valid": m.get("valid"), "limits": lim.describe(), "seconds": seconds})
            print(f"{name:<11}{case:<18}{len(trc.t):>8}{ms:>11.0f}{cpu:>8.0f}{py:>8.0f}{ms_c:>11.0f}{ratio:>11.3f}x{pace:>10.1%}"
                  f"{m['velocity_use']:>7.2f}{m['acceleration_use']:>7.2f}  {'yes' if ok else 'NO'}")
        print(f"{'':<11}limits {lim.describe()['vmax']} / {lim.describe()['amax']}")
    worst = max(r["retime_ms"] for r in rows)
    worst_cpu = max(r["retime_cpu_ms"] for r in rows)
    speedup = min(r["python_passes_ms"] / r["retime_ms"] for r in rows)
    same = [r["duration_ratio"] for r in rows if r["case"] == "nothing repaired"]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"targets: retime <= {TARGET_MS:.0f} ms after the repaired path is ready: worst {worst:.0f} ms wall, "
          f"{worst_cpu:.0f} ms CPU at load {load:.1f} on {os.cpu_count()} cores "
          f"({'met' if worst <= TARGET_MS else 'NOT met'}; at least {speedup:.1f}x the Python passes); "
          f"nothing repaired <= {TARGET_RATIO}x: "
          f"worst {max(same):.3f}x ({'met' if max(same) <= TARGET_RATIO else 'NOT met'})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0 if all(r["within_limits"] and r["valid"] for r in rows) else 1
