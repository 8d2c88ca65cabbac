"""``pathmod bench feedback``: the per-frame cost of the feedback step in a paced 1 kHz loop.

For each scene (default: walls, hook_rigid and the jointed arm arm_shelf) a device replays the
scene's original path (which runs through obstacles) back and forth, one pass per 10 s, with a
seeded hand tremor, for ``--seconds`` (default 30) at 1 kHz. Each frame waits for its tick, runs
``Feedback.step`` and is timed; a frame that finishes after the next tick missed its deadline.

A haptic loop runs at real-time priority; the benchmark asks for SCHED_FIFO (best effort, the
table says what it got), because on a shared machine an ordinary process is preempted for
milliseconds at a time, which measures the machine, not the step. Targets (issue #10): p99 at
most 200 us, at most 0.1% of frames late.
"""

from __future__ import annotations

import json
import os
import platform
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


def _realtime() -> str:
    """Ask for SCHED_FIFO, else a higher nice priority; say what was granted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        return "SCHED_FIFO 10"
    except (AttributeError, PermissionError, OSError):
        pass
    try:
        os.nice(-10)
        return f"nice {os.nice(0)}"
    except (PermissionError, OSError):
        return f"normal (nice {os.nice(0)})"


def _normal_priority() -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, PermissionError, OSError):
        pass


def run_scene(name: str, seconds: float, seed: int = 0) -> dict:
    scene = load_scene(name)
    frames = max(1, int(round(seconds / PERIOD)))
    device = device_trajectory(scene, frames, seed)
    fb = Feedback(scene)
    for q in device[:200]:  # warm-up: caches, the library, branch predictors
        fb.step(q)
    fb.reset(None)
    cost = np.empty(frames)
    late = np.zeros(frames, dtype=bool)
    woke_late = np.zeros(frames, dtype=bool)  # started half a period after its tick: the machine, not the step
    contact = np.zeros(frames, dtype=bool)
    checks = np.empty(frames, dtype=np.int32)
    clock = time.perf_counter
    t0 = clock() + 0.01
    for k in range(frames):
        tick = t0 + k * PERIOD
        wait = tick - clock()
        if wait > 0:
            time.sleep(wait)
        a = clock()
        woke_late[k] = a > tick + 0.5 * PERIOD
        r = fb.step(device[k])
        b = clock()
        cost[k] = b - a
        late[k] = b > tick + PERIOD
        contact[k] = r.in_contact
        checks[k] = r.checks
    us = cost * 1e6
    return {"scene": name, "frames": frames, "contact_share": float(contact.mean()),
            "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()),
            "missed_share": float(late.mean()), "missed": int(late.sum()),
            "missed_woke_late": int((late & woke_late).sum()),
            "checks_p50": float(np.median(checks)), "checks_max": int(checks.max()),
            "target_met": bool(np.percentile(us, 99) <= TARGET_P99_US and late.mean() <= TARGET_MISSED)}


def format_table(results: list[dict]) -> str:
    head = (f"{'scene':<12}{'frames':>8}{'contact':>9}{'p50 us':>9}{'p99 us':>9}{'max us':>9}{'missed':>10}"
            f"{'woke late':>11}{'checks':>9}  target")
    lines = [head]
    for r in results:
        lines.append(f"{r['scene']:<12}{r['frames']:>8}{100 * r['contact_share']:>8.1f}%{r['p50_us']:>9.1f}"
                     f"{r['p99_us']:>9.1f}{r['max_us']:>9.0f}{100 * r['missed_share']:>9.2f}%{r['missed_woke_late']:>11d}"
                     f"{r['checks_p50']:>5.0f}/{r['checks_max']:<3d}  {'met' if r['target_met'] else 'NOT met'}")
    lines.append("woke late: missed frames whose step started more than half a period after its tick (the "
                 "process was not running: the machine's scheduling, not the step's cost)")
    return "\n".join(lines)


def run(args) -> int:
    """The step's cost (this module); ``pathmod bench feedback`` adds the scripted operator's
    table (recorder/feedback_bench.py) when the recorder package is installed."""
    return run_cost(args)


def run_cost(args, extra: dict | None = None) -> int:
    names = args.scenes.split(",") if args.scenes else ["walls", "hook_rigid", "arm_shelf"]
    seconds = args.seconds if getattr(args, "seconds", None) else (3.0 if args.quick else 30.0)
    priority = _realtime()
    load = os.getloadavg()
    print(f"feedback step at 1 kHz, {seconds:g} s per scene, priority {priority}, {os.cpu_count()} CPUs, "
          f"load average {load[0]:.2f}")
    print(f"targets: p99 <= {TARGET_P99_US:.0f} us, missed deadlines <= {100 * TARGET_MISSED:.1f}%\n")
    try:
        results = [run_scene(n, seconds) for n in names]
    finally:
        _normal_priority()
    print(format_table(results))
    out = args.json or "bench-feedback.json"
    with open(out, "w") as f:
        json.dump({"benchmark": "feedback", "date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.platform(),
                   "cpus": os.cpu_count(), "load_average": load, "priority": priority, "seconds": seconds,
                   "results": results, **(extra or {})}, f, indent=1)
    print(f"\nwrote {out}")
    return 0
