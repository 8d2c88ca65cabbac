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

from pathmod.feedback import Feedback
from pathmod.path import arc_lengths, locate
from pathmod.scenes import load_scene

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


def misses(woke: np.ndarray, cost: np.ndarray) -> dict:
    if len(woke) == 0:  # a loop that ran no frame (it started after its last tick): nothing to count
        return {"missed": 0, "missed_share": 0.0, "missed_woke_late": 0, "woke_p99_us": float("nan"),
                "woke_max_us": float("nan"), "stalls": 0, "stalled_ms": 0.0}
    late = woke + cost > PERIOD  # finished after the next tick
    woke_late = woke > 0.5 * PERIOD  # started half a period late: the process was not running
    # a stall: a run of frames that woke late (after one, the loop catches up: each frame of the
    # run starts late); its length is its first frame's lateness
    starts = woke_late & ~np.r_[False, woke_late[:-1]]
    return {"missed": int(late.sum()), "missed_share": float(late.mean()),
            "missed_woke_late": int((late & woke_late).sum()), "woke_p99_us": float(np.percentile(woke, 99) * 1e6),
            "woke_max_us": float(woke.max() * 1e6), "stalls": int(starts.sum()),
            "stalled_ms": float(woke[starts].sum() * 1e3)}


def floor_main(t0: float | None, frames: int, out: str, settings: dict) -> None:
    """The floor (``python -m benchmarks.support.feedback_loop floor T0 FRAMES OUT SETTINGS``): a bare
    loop with the step loop's CPU and pacing, half a period after its ticks, at the same time;
    its misses are the host's. ``missed_frames``: the frame numbers it missed (frame k's tick is
    half a period after the step's frame k). T0 ``-``: print ``ready`` once started, then read
    T0 from stdin (``start_floor``), so a slow start cannot eat the frames."""
    from pathmod.realtime import RealtimeLoop, RealtimeSettings, steal_seconds
    if t0 is None:
        print("ready", flush=True)
        t0 = float(sys.stdin.readline())
    with RealtimeLoop(PERIOD, RealtimeSettings(**settings), t0=t0 if t0 > 0 else None) as loop:  # 0: when ready
        cpu = loop.granted.get("cpu")
        steal = steal_seconds(cpu)
        r = paced(loop, frames, None, offset=0.5 * PERIOD)
        steal = _delta_ms(steal, steal_seconds(cpu))
        granted = loop.describe()
    late = np.flatnonzero(r["woke"] + r["cost"] > PERIOD) + r["first"]
    with open(out, "w") as f:
        json.dump({"frames": len(r["woke"]), "granted": granted, "steal_ms": steal, **misses(r["woke"], r["cost"]),
                   "missed_frames": late.tolist()}, f)


def _delta_ms(a, b):
    return None if a is None or b is None else round((b - a) * 1e3)


def spawn_floor(t0: float | None, frames: int, out: str, settings, below: bool = True) -> subprocess.Popen:
    """Start the floor's process (``floor_main``): ``frames`` ticks from ``t0`` (0: when ready;
    None: the handshake of ``start_floor``), writing its JSON to ``out``; ``read_floor`` waits
    for it."""
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    # ``below``: one priority below the step's loop, so that on the shared CPU the floor never
    # delays the step (after a stall, while both catch up, the step's loop goes first)
    floor = dataclasses.replace(settings, priority=settings.priority - 1) if below and settings.priority > 1 else settings
    handshake = t0 is None
    return subprocess.Popen([sys.executable, "-m", "benchmarks.support.feedback_loop", "floor", "-" if handshake else repr(t0),
                             str(frames), out, json.dumps(dataclasses.asdict(floor))], env=env,
                            stdin=subprocess.PIPE if handshake else None,
                            stdout=subprocess.PIPE if handshake else None, text=handshake)


def start_floor(frames: int, out: str, settings, below: bool = True) -> subprocess.Popen:
    """A concurrent floor's process, started and waiting for its T0 (``release_floor``): the
    caller picks T0 once every loop is ready, so none loses frames to a slow start (a fixed
    head start did under load: the floor ran 0 frames). Used by ``pathmod bench tick`` too."""
    child = spawn_floor(None, frames, out, settings, below)
    line = child.stdout.readline()
    if line.strip() != "ready":
        child.kill()
        raise RuntimeError(f"the floor's process did not start (it said {line!r}, exit {child.wait()})")
    return child


def release_floor(child: subprocess.Popen, t0: float) -> None:
    """Give a floor from ``start_floor`` its first tick's time (``time.perf_counter`` seconds)."""
    child.stdin.write(f"{t0!r}\n")
    child.stdin.close()


def read_floor(child: subprocess.Popen, out: str, seconds: float) -> dict:
    """Wait for a floor's process (at most ``seconds`` + 60 s) and return what it wrote."""
    try:
        child.wait(timeout=seconds + 60)
    finally:
        if child.poll() is None:
            child.kill()
    with open(out) as f:
        return json.load(f)


def shared_with_floor(late_frames, floor_missed_frames) -> int:
    """How many of the step's late frames the floor missed too (its frame just before or after,
    or the same): the host stalled both."""
    shared = set(floor_missed_frames)
    return int(sum(1 for k in late_frames if shared & {k - 1, k, k + 1}))


def run_floor(seconds: float, settings) -> dict:
    """A floor on its own (no step running): for a floor measured before and after a scene."""
    frames = max(1, int(round(seconds / PERIOD)))
    tmp = tempfile.mkdtemp(prefix="pathmod-floor-")
    try:
        child = spawn_floor(0.0, frames, os.path.join(tmp, "floor.json"), settings, below=False)
        out = read_floor(child, os.path.join(tmp, "floor.json"), seconds)
        out.pop("missed_frames")
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run_scene(name: str, seconds: float, seed: int = 0, settings=None, floor: str | None = "concurrent") -> dict:
    """One scene's paced run, with its floor: ``"concurrent"`` (a bare loop in another process
    at the same time, on the same CPU: it sees the same host stalls), ``"apart"`` (half the
    frames just before the scene and half just after, with nothing else of ours running) or None."""
    from pathmod.realtime import RealtimeLoop, RealtimeSettings, steal_seconds
    if floor not in ("concurrent", "apart", None):
        raise ValueError(f"floor must be 'concurrent', 'apart' or None, got {floor!r}")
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

    before = run_floor(seconds / 2, settings) if floor == "apart" else None
    tmp = tempfile.mkdtemp(prefix="pathmod-floor-")
    child = start_floor(frames, os.path.join(tmp, "floor.json"), settings) if floor == "concurrent" else None
    t0 = time.perf_counter() + 0.2  # both loops' setup (scheduling, memory lock) comes before it
    if child is not None:
        release_floor(child, t0)
    try:
        with RealtimeLoop(PERIOD, settings, t0=t0) as loop:
            cpu = loop.granted.get("cpu")
            steal = steal_seconds(cpu)
            r = paced(loop, frames, work)
            steal = _delta_ms(steal, steal_seconds(cpu))
            granted = loop.describe()
        fl = read_floor(child, os.path.join(tmp, "floor.json"), seconds) if child is not None else None
    finally:
        if child is not None and child.poll() is None:
            child.kill()
        shutil.rmtree(tmp, ignore_errors=True)
    if floor == "apart":
        after = run_floor(seconds / 2, settings)
        fl = {"frames": before["frames"] + after["frames"], "granted": before["granted"], "before": before, "after": after,
              **{k: before[k] + after[k] for k in ("missed", "stalls", "stalled_ms")}}
        fl["missed_share"] = fl["missed"] / fl["frames"]
    us = r["cost"] * 1e6
    sl = slice(r["first"], frames)
    m = misses(r["woke"], r["cost"])
    out = {"scene": name, "frames": len(us), "contact_share": float(contact[sl].mean()),
           "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()),
           **m, "checks_p50": float(np.median(checks[sl])), "checks_max": int(checks[sl].max()), "granted": granted,
           "steal_ms": steal, "floor_mode": floor, "floor": fl}
    if fl is not None and "missed_frames" in fl:
        # a miss the floor shared (its frame just before or after missed too): the host stalled both
        late = np.flatnonzero(r["woke"] + r["cost"] > PERIOD) + r["first"]
        out["missed_with_floor"] = shared_with_floor(late, fl.pop("missed_frames"))
    out["excess_share"] = m["missed_share"] - (fl["missed_share"] if fl else 0.0)
    out["target_met"] = bool(out["p99_us"] <= TARGET_P99_US and m["missed_share"] <= TARGET_MISSED)
    return out


def format_table(results: list[dict]) -> str:
    head = (f"{'scene':<12}{'frames':>8}{'contact':>9}{'p50 us':>9}{'p99 us':>9}{'max us':>9}{'missed':>9}"
            f"{'woke late':>11}{'stalls/ms':>11}{'steal ms':>10}{'floor':>9}{'shared':>8}{'step share':>12}{'checks':>9}  target")
    lines = [head]
    for r in results:
        fl = r.get("floor")
        floor = f"{100 * fl['missed_share']:>8.2f}%" if fl else f"{'-':>9}"
        share = f"{100 * r['excess_share']:>11.2f}%" if fl else f"{'-':>12}"
        shared = f"{r['missed_with_floor']:>8d}" if "missed_with_floor" in r else f"{'-':>8}"
        steal = f"{r['steal_ms']:>10d}" if r.get("steal_ms") is not None else f"{'-':>10}"
        lines.append(f"{r['scene']:<12}{r['frames']:>8}{100 * r['contact_share']:>8.1f}%{r['p50_us']:>9.1f}"
                     f"{r['p99_us']:>9.1f}{r['max_us']:>9.0f}{100 * r['missed_share']:>8.2f}%{r['missed_woke_late']:>11d}"
                     f"{r['stalls']:>6d}/{r['stalled_ms']:<4.0f}{steal}{floor}{shared}{share}"
                     f"{r['checks_p50']:>5.0f}/{r['checks_max']:<3d}  {'met' if r['target_met'] else 'NOT met'}")
    mode = next((r.get("floor_mode") for r in results if r.get("floor")), None)
    lines += ["missed: frames that ended after the next tick; woke late: of those, frames that started more than half a "
              "period after their tick (the process was not running: the host, not the step)",
              "stalls/ms: runs of frames that woke late, and the time lost in them; steal ms: the host's steal time on "
              "the loop's CPU during the run (/proc/stat, 10 ms resolution)",
              ("floor: a bare loop, same CPU and pacing, one priority lower, no step, run at the same time half a period "
               "after the step's ticks: the share of its ticks the host delayed past the deadline anyway; shared: "
               "missed frames of the step the floor missed too (its frame just before or after)"
               if mode == "concurrent" else
               "floor: a bare loop, same priority, CPU and pacing, run for half the frames before the scene and half "
               "after it (not at the same time: the host's stalls differ from one minute to the next)")
              + "; step share = missed - floor"]
    return "\n".join(lines)


def run(args) -> int:
    """The step's cost (this module); ``pathmod bench feedback`` adds the scripted operator's
    table (benchmarks/feedback.py) when the recorder package is installed."""
    return run_cost(args)


def run_cost(args, extra: dict | None = None) -> int:
    from pathmod.realtime import RealtimeSettings
    names = args.scenes.split(",") if args.scenes else ["walls", "hook_rigid", "arm_shelf"]
    seconds = args.seconds if getattr(args, "seconds", None) else (3.0 if args.quick else 30.0)
    settings = RealtimeSettings()
    load = os.getloadavg()
    print(f"feedback step at 1 kHz, {seconds:g} s per scene, {os.cpu_count()} CPUs, load average {load[0]:.2f}")
    print(f"targets: p99 <= {TARGET_P99_US:.0f} us, missed deadlines <= {100 * TARGET_MISSED:.1f}%\n")
    results = []
    for n in names:
        before = os.getloadavg()[0]
        results.append({**run_scene(n, seconds, settings=settings), "load_average": [before, os.getloadavg()[0]]})
    print(f"loop: {results[0]['granted']}" + (f"; floor: {results[0]['floor']['granted']}" if results[0]["floor"] else ""))
    print(format_table(results))
    print("load average (1 min) before/after each scene: "
          + ", ".join(f"{r['scene']} {r['load_average'][0]:.2f}/{r['load_average'][1]:.2f}" for r in results))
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
        floor_main(None if sys.argv[2] == "-" else float(sys.argv[2]), int(sys.argv[3]), sys.argv[4],
                   json.loads(sys.argv[5]))
    else:
        sys.exit("usage: python -m benchmarks.support.feedback_loop floor T0 FRAMES OUT.json SETTINGS_JSON "
                 "(run by `pathmod bench feedback`)")
