"""``pathmod bench feedback``: the per-frame cost of the feedback step in a paced 1 kHz loop.

For each scene (default: walls, hook_rigid and the jointed arm arm_shelf) a device replays the
scene's original path (which runs through obstacles) back and forth, one pass per 10 s, with a
seeded hand tremor, for ``--seconds`` (default 30) at 1 kHz. Each frame waits for its tick, runs
``Feedback.step`` and is timed; a frame that finishes after the next tick missed its deadline.

The loop is paced as a haptic loop should be (``pathmod.realtime.RealtimeLoop``: SCHED_FIFO when
permitted, pinned to one CPU, memory locked, the collector off, sleep then spin to the tick; the
table says what was granted), because on a shared machine an ordinary process is preempted for
milliseconds at a time, which measures the machine, not the step. What the host does anyway is
measured in the same run: a second process runs the same loop with no step (the floor), on the
same CPU at the same priority, half a period after the step's ticks, so the table gives the
missed frames beside the floor's and their difference, the step's share. Targets (issue #10):
p99 at most 200 us, at most 0.1% of frames late.
"""
from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from ..feedback import Feedback
from ..path import arc_lengths, locate
from ..scenes import load_scene

TARGET_P99_US = 200.0
TARGET_MISSED = 0.001
PERIOD = 1e-3


def device_trajectory(scene, frames: int, seed: int = 0, pass_seconds: float = 10.0) -> np.ndarray:
    """The original path at constant speed, back and forth, plus a smooth seeded tremor."""
    orig = scene.original_path().states
    space = scene.space
    arc = arc_lengths(orig, space)
    per_pass = int(pass_seconds / PERIOD)
    phase = np.arange(frames) % (2 * per_pass)
    s = np.where(phase < per_pass, phase, 2 * per_pass - phase) / per_pass * arc[-1]
    idx, t = locate(arc, s)
    out = np.array([space.interpolate(orig[i], orig[i + 1], ti) for i, ti in zip(idx, t)])
    # tremor: low-passed noise, about a resolution in size, on the positions (SE(3)) or joints
    rng = np.random.default_rng(seed)
    k = 3 if space.kind == "se3" else space.dim
    noise = rng.normal(size=(frames, k))
    alpha = 0.02
    for i in range(1, frames):
        noise[i] = (1 - alpha) * noise[i - 1] + alpha * noise[i]
    noise *= scene.resolution / max(1e-12, noise.std())
    out[:, :k] += noise
    return np.array([space.enforce_bounds(q) for q in out])


# --- the paced loop and its floor ------------------------------------------------------------
def paced(loop, frames: int, work=None, offset: float = 0.0) -> dict:
    """Run ``frames`` ticks of ``loop`` (a RealtimeLoop), ``offset`` seconds after its ticks,
    calling ``work(k)`` in each (None: the bare loop). Per frame: the wake-up's lateness and the
    work's cost, in seconds. Ticks that had passed before the first one ran are skipped."""
    clock = time.perf_counter
    period, t0 = loop.period, loop.t0 + offset
    first = max(0, int((clock() - t0) / period) + 1)
    woke = np.zeros(frames)
    cost = np.zeros(frames)
    for k in range(first, frames):
        tick = t0 + k * period
        a = loop.wait(tick)
        if work is not None:
            work(k)
        b = clock()
        woke[k] = a - tick
        cost[k] = b - a
    return {"first": first, "woke": woke[first:], "cost": cost[first:]}


def _misses(woke: np.ndarray, cost: np.ndarray) -> dict:
    late = woke + cost > PERIOD  # finished after the next tick
    woke_late = woke > 0.5 * PERIOD  # started half a period late: the process was not running
    return {"missed": int(late.sum()), "missed_share": float(late.mean()) if len(late) else 0.0,
            "missed_woke_late": int((late & woke_late).sum()), "woke_p99_us": float(np.percentile(woke, 99) * 1e6),
            "woke_max_us": float(woke.max() * 1e6)}


def floor_main(t0: float, frames: int, out: str, settings: dict) -> None:
    """The floor (``python -m pathmod.bench.feedback floor T0 FRAMES OUT SETTINGS``): a bare
    loop with the step loop's priority, CPU and pacing, half a period after its ticks, at the
    same time; its misses are the host's."""
    from ..realtime import RealtimeLoop, RealtimeSettings
    with RealtimeLoop(PERIOD, RealtimeSettings(**settings), t0=t0) as loop:
        r = paced(loop, frames, None, offset=0.5 * PERIOD)
        granted = loop.describe()
    with open(out, "w") as f:
        json.dump({"frames": len(r["woke"]), "granted": granted, **_misses(r["woke"], r["cost"])}, f)


def _spawn_floor(t0: float, frames: int, out: str, settings) -> subprocess.Popen:
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return subprocess.Popen([sys.executable, "-m", "pathmod.bench.feedback", "floor", repr(t0), str(frames), out,
                             json.dumps(dataclasses.asdict(settings))], env=env)


def run_scene(name: str, seconds: float, seed: int = 0, settings=None, floor: bool = True) -> dict:
    """One scene's paced run, with its floor measured by a concurrent bare loop."""
    from ..realtime import RealtimeLoop, RealtimeSettings
    settings = settings or RealtimeSettings()
    scene = load_scene(name)
    frames = max(1, int(round(seconds / PERIOD)))
    device = device_trajectory(scene, frames, seed)
    fb = Feedback(scene)
    for q in device[:200]:  # warm-up: caches, the library, branch predictors
        fb.step(q)
    fb.reset(None)
    contact = np.zeros(frames, dtype=bool)
    checks = np.zeros(frames, dtype=np.int32)

    def work(k):
        r = fb.step(device[k])
        contact[k] = r.in_contact
        checks[k] = r.checks

    tmp = tempfile.mkdtemp(prefix="pathmod-floor-")
    t0 = time.perf_counter() + 2.0  # time for the floor process to start
    child = _spawn_floor(t0, frames, os.path.join(tmp, "floor.json"), settings) if floor else None
    try:
        with RealtimeLoop(PERIOD, settings, t0=t0) as loop:
            r = paced(loop, frames, work)
            granted = loop.describe()
        fl = None
        if child is not None:
            child.wait(timeout=seconds + 60)
            with open(os.path.join(tmp, "floor.json")) as f:
                fl = json.load(f)
    finally:
        if child is not None and child.poll() is None:
            child.kill()
        shutil.rmtree(tmp, ignore_errors=True)
    us = r["cost"] * 1e6
    sl = slice(r["first"], frames)
    m = _misses(r["woke"], r["cost"])
    out = {"scene": name, "frames": len(us), "contact_share": float(contact[sl].mean()),
           "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()),
           **m, "checks_p50": float(np.median(checks[sl])), "checks_max": int(checks[sl].max()), "granted": granted,
           "floor": fl}
    out["excess_share"] = m["missed_share"] - (fl["missed_share"] if fl else 0.0)
    out["target_met"] = bool(out["p99_us"] <= TARGET_P99_US and m["missed_share"] <= TARGET_MISSED)
    return out


def format_table(results: list[dict]) -> str:
    head = (f"{'scene':<12}{'frames':>8}{'contact':>9}{'p50 us':>9}{'p99 us':>9}{'max us':>9}{'missed':>9}"
            f"{'woke late':>11}{'floor':>9}{'step share':>12}{'checks':>9}  target")
    lines = [head]
    for r in results:
        fl = r.get("floor")
        floor = f"{100 * fl['missed_share']:>8.2f}%" if fl else f"{'-':>9}"
        share = f"{100 * r['excess_share']:>11.2f}%" if fl else f"{'-':>12}"
        lines.append(f"{r['scene']:<12}{r['frames']:>8}{100 * r['contact_share']:>8.1f}%{r['p50_us']:>9.1f}"
                     f"{r['p99_us']:>9.1f}{r['max_us']:>9.0f}{100 * r['missed_share']:>8.2f}%{r['missed_woke_late']:>11d}"
                     f"{floor}{share}{r['checks_p50']:>5.0f}/{r['checks_max']:<3d}  {'met' if r['target_met'] else 'NOT met'}")
    lines += ["missed: frames that ended after the next tick; woke late: of those, frames that started more than half a "
              "period after their tick (the process was not running: the host, not the step)",
              "floor: a bare loop, same priority, CPU and pacing, no step, run at the same time half a period after the "
              "step's ticks: the share of its ticks the host delayed past the deadline anyway; step share = missed - floor"]
    return "\n".join(lines)


def run(args) -> int:
    """The step's cost (this module); ``pathmod bench feedback`` adds the scripted operator's
    table (recorder/feedback_bench.py) when the recorder package is installed."""
    return run_cost(args)


def run_cost(args, extra: dict | None = None) -> int:
    from ..realtime import RealtimeSettings
    names = args.scenes.split(",") if args.scenes else ["walls", "hook_rigid", "arm_shelf"]
    seconds = args.seconds if getattr(args, "seconds", None) else (3.0 if args.quick else 30.0)
    settings = RealtimeSettings()
    load = os.getloadavg()
    print(f"feedback step at 1 kHz, {seconds:g} s per scene, {os.cpu_count()} CPUs, load average {load[0]:.2f}")
    print(f"targets: p99 <= {TARGET_P99_US:.0f} us, missed deadlines <= {100 * TARGET_MISSED:.1f}%\n")
    results = [run_scene(n, seconds, settings=settings) for n in names]
    print(f"loop: {results[0]['granted']}" + (f"; floor: {results[0]['floor']['granted']}" if results[0]["floor"] else ""))
    print(format_table(results))
    out = args.json or "bench-feedback.json"
    with open(out, "w") as f:
        json.dump({"benchmark": "feedback", "date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.platform(),
                   "cpus": os.cpu_count(), "load_average": load, "load_average_after": os.getloadavg(),
                   "realtime": dataclasses.asdict(settings), "seconds": seconds, "results": results, **(extra or {})},
                  f, indent=1)
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":  # the floor's process (see floor_main)
    if len(sys.argv) == 6 and sys.argv[1] == "floor":
        floor_main(float(sys.argv[2]), int(sys.argv[3]), sys.argv[4], json.loads(sys.argv[5]))
    else:
        sys.exit("usage: python -m pathmod.bench.feedback floor T0 FRAMES OUT.json SETTINGS_JSON "
                 "(run by `pathmod bench feedback`)")
