"""``pathmod bench validity``: configurations checked per second, per engine and thread count.

For each scene (default: walls, the cube, and hook_rigid), the same uniformly sampled
configurations go through:

- the per-configuration path: ``checker.is_valid(q)`` called once per configuration (what a
  strategy probing single states pays), MuJoCo and FCL;
- the batch path: ``checker.valid_batch(Q)`` with each MuJoCo engine (the C loop, ``mujoco.batch``
  as we configure it, and ``mujoco.batch`` persistent as first implemented) on 1 and 2 threads,
  the Python loop, and FCL.

Every row checks that its answers equal the Python loop's. Rates are the best of ``reps`` runs
(the machine is shared: the best run is the least disturbed one); the load average is printed.
Targets (issue #2): at least 1 M/s on 2 cores for the cube, 600 k/s for the hook.
"""

from __future__ import annotations

import json
import os
import platform
import time

import numpy as np

from pathmod.scenes import load_scene
from pathmod.validity.mujoco_checker import MujocoChecker, mjbatch

from benchmarks.support import common_args

TARGETS = {"walls": 1_000_000, "hook_rigid": 600_000}


class _PersistentBatch(MujocoChecker):
    """The first implementation, for comparison: mujoco.batch with persistent=True."""

    def _collision_free_batch(self, qs):
        if self._batch is None:
            self._batch = mjbatch.Batch(self.model, self.batch_size, self.nthread, persistent=True)
            self._qpos = self._batch.bind("qpos")
            self._qpos[:] = self.model.qpos0
            self._ncon = self._batch.bind("ncon").reshape(-1)
        return MujocoChecker._collision_free_batch(self, qs)


def _rate(fn, n: int, reps: int) -> tuple[float, object]:
    out = fn()  # warm-up: builds batches, BVHs, threads
    best = 0.0
    for _ in range(reps):
        t = time.perf_counter()
        out = fn()
        best = max(best, n / (time.perf_counter() - t))
    return best, out


def run_scene(name: str, n: int, reps: int) -> dict:
    scene = load_scene(name)
    rng = np.random.default_rng(0)
    Q = scene.space.sample_uniform(rng, n)
    res = scene.resolution
    rows = []
    ref = MujocoChecker(scene, res, engine="loop").valid_batch(Q)
    n_single = min(n, 20_000)

    def add(label, path, threads, fn, count, reference):
        rate, out = _rate(fn, count, reps)
        same = bool(np.array_equal(np.asarray(out, bool), reference))
        rows.append({"method": label, "path": path, "threads": threads, "rate": rate, "same_as_loop": same})

    mesh_scene = scene.default_checker == "fcl"
    if not mesh_scene:  # MuJoCo sees meshes as convex hulls: its rates would be meaningless
        c = MujocoChecker(scene, res, engine="loop")
        add("mujoco is_valid()", "per-config", 1,
            lambda: np.array([c.is_valid(q) for q in Q[:n_single]]), n_single, ref[:n_single])
        add("mujoco Python loop", "batch", 1, lambda: c.valid_batch(Q), n, ref)
        for engine in ("c", "c-mj_collision", "batch"):
            for threads in (1, 2):
                try:
                    ck = MujocoChecker(scene, res, engine=engine.split("-")[0], nthread=threads)
                except OSError as e:
                    rows.append({"method": f"mujoco {engine}", "path": "batch", "threads": threads,
                                 "rate": None, "same_as_loop": None, "error": str(e)})
                    continue
                if engine == "c-mj_collision":  # the C loop as it was: mj_collision per state
                    from pathmod.validity.cloop import CLoop
                    ck._cloop = CLoop(ck.model, ck.adr, threads, None, scene.space.low, scene.space.high, scene.space.kind)
                label = {"c": "mujoco C loop", "c-mj_collision": "mujoco C loop, mj_collision",
                         "batch": "mujoco.batch"}[engine]
                add(label, "batch", threads, lambda ck=ck: ck.valid_batch(Q), n, ref)
        if mjbatch is not None:
            for threads in (1, 2):
                ck = _PersistentBatch(scene, res, engine="batch", nthread=threads, batch_size=2048)
                add("mujoco.batch persistent (old)", "batch", threads, lambda ck=ck: ck.valid_batch(Q), n, ref)
    fc = scene.checker("fcl", res)
    fref = fc.valid_batch(Q) if mesh_scene else ref
    add("fcl is_valid()", "per-config", 1, lambda: np.array([fc.is_valid(q) for q in Q[:n_single]]),
        n_single, fref[:n_single])
    add("fcl valid_batch", "batch", 1, lambda: fc.valid_batch(Q[:n_single]), n_single, fref[:n_single])
    target = TARGETS.get(name)
    best2 = max((r["rate"] or 0 for r in rows if r["threads"] == 2), default=0)
    return {"scene": name, "configs": n, "free_fraction": float(np.mean(fref)), "rows": rows,
            "target": target, "best_2_threads": best2, "target_met": (best2 >= target) if target else None}


def format_scene(res: dict) -> str:
    loop = next((r["rate"] for r in res["rows"] if r["method"] == "mujoco Python loop"), None)
    lines = [f"{res['scene']}: {res['configs']} uniform configurations, {100 * res['free_fraction']:.0f}% free",
             f"  {'method':<32}{'path':<12}{'threads':>8}{'configs/s':>14}{'vs loop':>9}  same"]
    for r in res["rows"]:
        if r["rate"] is None:
            lines.append(f"  {r['method']:<32}{r['path']:<12}{r['threads']:>8}{'n/a':>14}  ({r.get('error', '')})")
            continue
        ratio = f"{r['rate'] / loop:.2f}x" if loop else "-"
        lines.append(f"  {r['method']:<32}{r['path']:<12}{r['threads']:>8}{r['rate']:>14,.0f}{ratio:>9}"
                     f"  {'yes' if r['same_as_loop'] else 'NO'}")
    if res["target"]:
        lines.append(f"  target >= {res['target']:,}/s on 2 threads: best {res['best_2_threads']:,.0f}/s "
                     f"-> {'met' if res['target_met'] else 'NOT met'}")
    return "\n".join(lines)


def _calls(names: list[str], reps: int, against: str | None) -> list[dict]:
    """``validity_calls`` on this code (pair loop, and the C loop on mj_collision), and on the
    git ref ``against`` in a subprocess (its code, this file's measurements)."""
    from benchmarks.support import validity_calls
    runs = []
    for name in names:
        runs.append({"code": "this", **validity_calls.measure(name, reps)})
        runs.append({"code": "this, C loop on mj_collision", **validity_calls.measure(name, reps, "mj_collision")})
    if against:
        for r in _calls_at(against, names, reps):
            runs.append({"code": against, **r})
    return runs


def _calls_at(ref: str, names: list[str], reps: int) -> list[dict]:
    """``validity_calls`` run on other code: ``ref`` is a checkout's folder, or a git ref of this
    repository (exported to a temporary folder)."""
    from benchmarks.support.checkout import checkout
    with checkout(ref) as folder:
        return _calls_in(folder, ref, names, reps)


def _calls_in(folder: str, label: str, names: list[str], reps: int) -> list[dict]:
    import subprocess
    import sys
    from benchmarks.support import validity_calls
    code = ("import runpy, sys; sys.argv = ['validity_calls'] + sys.argv[1:];"
            f"runpy.run_path({validity_calls.__file__!r}, run_name='__main__')")
    r = subprocess.run([sys.executable, "-c", code, "--scenes", ",".join(names), "--reps", str(reps)],
                       capture_output=True, text=True, cwd=folder, env=dict(os.environ, PYTHONPATH=folder))
    if r.returncode != 0:
        raise RuntimeError(f"measuring {label} failed: {r.stderr.strip()[-800:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def format_calls(runs: list[dict]) -> str:
    """One table per scene: a column per code version, microseconds per call (per state)."""
    lines = []
    for name in dict.fromkeys(r["scene"] for r in runs):
        mine = [r for r in runs if r["scene"] == name]
        lines.append(f"{name}: CPU microseconds per call (per state checked), one thread")
        head = f"  {'call':<26}" + "".join(f"{r['code'][:24]:>26}" for r in mine)
        lines.append(head)
        calls = [row["call"] for row in mine[0]["rows"]] + [row["call"] for row in mine[0].get("ompl", [])]
        for call in calls:
            cells = []
            for r in mine:
                row = next((x for x in r["rows"] + r.get("ompl", []) if x["call"] == call), None)
                per = f"{row['us_per_state']:>8.3f}" if row and row["us_per_state"] is not None else f"{'':>8}"
                cells.append(f"{row['us_per_call']:>11.2f} ({per})" if row else f"{'-':>26}")
            lines.append(f"  {call:<26}" + "".join(f"{c:>26}" for c in cells))
        lines.append("")
    return "\n".join(lines)


def add_args(p) -> None:
    common_args(p, scenes="walls,hook_rigid,arm_shelf", against=True)


def run(args) -> int:
    names = args.scenes.split(",") if args.scenes else ["walls", "hook_rigid", "arm_shelf"]
    n = 20_000 if args.quick else 200_000
    reps = 2 if args.quick else 5
    load = os.getloadavg()
    print(f"validity throughput, {os.cpu_count()} CPUs, load average {load[0]:.2f} (shared machine: "
          f"best of {reps} runs)\n")
    results = []
    for name in names:
        res = run_scene(name, n, reps)
        results.append(res)
        print(format_scene(res))
        print()
    calls = _calls([n for n in names if load_scene(n).default_checker == "mujoco"], 2 if args.quick else 5,
                   getattr(args, "against", None))
    print(format_calls(calls))
    out = args.json or "bench-validity.json"
    with open(out, "w") as f:
        json.dump({"benchmark": "validity", "date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.platform(),
                   "cpus": os.cpu_count(), "load_average": load, "load_average_end": os.getloadavg(),
                   "results": results, "calls": calls}, f, indent=1)
    print(f"wrote {out}")
    bad = [r for res in results for r in res["rows"] if r["same_as_loop"] is False]
    return 1 if bad else 0
