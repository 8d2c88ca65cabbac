"""``pathmod bench tick``: the whole 1 kHz teleop tick, phase by phase, with the host's floor.

For each scene (default walls, hook_rigid and the jointed arm arm_shelf) the scripted operator's
``DeviceChannel.step`` (its read, the feedback step and feel, the encodings of the sample and of
the feedback, their puts, the history) runs paced at 1 kHz for ``--seconds`` (default 10, in two
rounds) in a process of its own (benchmarks/support/tick_measure.py), publishing to a zenoh router in
another process that subscribes to the samples and the feedback, as a recorder and a viewer
would. The table gives per phase p50/p99/max, the share of frames whose step ended after its
1 ms deadline, and the floor: a bare loop paced the same way on the same CPU at the same time
(``benchmarks.support.feedback_loop.start_floor``, as ``pathmod bench feedback`` runs it), whose misses
are the host's, so the step's own share is the difference. It also checks that the router
received every sample the channels published (congestion control BLOCK).

``--against REF`` (a git ref of this repository or a checkout's folder) measures that code's
tick too, alternating with this code's in the same run: before and after.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from benchmarks.support.feedback_loop import misses, read_floor, release_floor, shared_with_floor, start_floor
from services.net.procs import ROOT, child_env, free_port

from benchmarks.support import tick_measure
from benchmarks.support.tick_measure import PERIOD, PHASES

from benchmarks.support import common_args

SCENES = ("walls", "hook_rigid", "arm_shelf")
ROUNDS = 2  # each code runs its scene twice, alternating: a minute's noise hits both (--quick: once)
LABELS = {"read": "read", "feel": "feedback + feel", "encode": "encode", "puts": "puts",
          "put_sample": "  put sample", "put_feedback": "  put feedback", "step": "whole step"}


def sink_main(port: int, out: str) -> None:
    """The router the channels publish to (``python -m benchmarks.tick sink PORT OUT``),
    subscribed to their samples and feedback. Once told on stdin how many samples were
    published, it waits (at most 30 s) until it has them all, then writes the counts to ``out``
    (SIGTERM: at once): a fixed wait lost the last samples' delivery race under load."""
    import zenoh

    from services.net.keys import Keys
    from services.net.zenoh_config import loopback_config
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    got = {"state": 0, "feedback": 0}

    def count(leaf):
        def cb(_sample):
            got[leaf] += 1
        return cb
    with zenoh.open(loopback_config(port, listen=True, mode="router")) as session:
        subs = [session.declare_subscriber(Keys().teleop_all(leaf), count(leaf)) for leaf in got]
        print("ready", flush=True)
        line = sys.stdin.readline()
        want = int(line) if line.strip() else 0
        deadline = time.monotonic() + 30.0
        while got["state"] < want and time.monotonic() < deadline and not stop.is_set():
            stop.wait(0.01)
        for s in subs:
            s.undeclare()
    with open(out, "w") as f:
        json.dump(got, f)


def _start(cmd: list[str], cwd: str, env: dict) -> subprocess.Popen:
    p = subprocess.Popen(cmd, cwd=cwd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    if line.strip() != "ready":
        p.kill()
        raise RuntimeError(f"{' '.join(cmd[:4])} did not start (it said {line!r})")
    return p


def run_once(folder: str, scene: str, frames: int, seed: int, settings, tmp: str) -> dict:
    """One paced run of ``scene`` on the code in ``folder``, with its router and its floor."""
    port = free_port()
    sink_out, meas_out, floor_out = (os.path.join(tmp, n) for n in ("sink.json", "tick.npz", "floor.json"))
    sink = _start([sys.executable, "-m", "benchmarks.tick", "sink", str(port), sink_out], ROOT, child_env())
    meas = floor = None
    try:
        code = ("import runpy, sys; sys.argv = ['tick_measure'] + sys.argv[1:];"
                f"runpy.run_path({tick_measure.__file__!r}, run_name='__main__')")
        meas = _start([sys.executable, "-c", code, scene, str(port), str(frames), str(seed), meas_out,
                       json.dumps(dataclasses.asdict(settings))], folder, dict(os.environ, PYTHONPATH=folder))
        floor = start_floor(frames, floor_out, settings)
        t0 = time.perf_counter() + 0.2  # both are ready: only their loops' setup comes before it
        release_floor(floor, t0)
        meas.stdin.write(f"{t0!r}\n")
        meas.stdin.close()
        if meas.wait(timeout=frames * PERIOD * 3 + 120) != 0:
            raise RuntimeError(f"measuring {scene} in {folder} failed (exit {meas.returncode})")
        fl = read_floor(floor, floor_out, frames * PERIOD)
        with np.load(meas_out) as z:
            sink.stdin.write(f"{int(z['published'])}\n")  # it waits until it has them all
        sink.stdin.close()
        sink.wait(timeout=60)
        with open(sink_out) as f:
            got = json.load(f)
    finally:
        for p in (meas, floor, sink):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    with np.load(meas_out) as z:
        r = {"rows": z["rows"], "published": int(z["published"]), "episodes": int(z["episodes"]),
             "granted": str(z["granted"])}
    return {**r, "floor": fl, "received": got}


def summarize(runs: list[dict]) -> dict:
    """The runs of one code on one scene, merged: per phase p50/p99/max (us), the missed frames,
    the floor's, the ones they share, and what the router received of what was published."""
    out = {"frames": 0, "phases": {}, "missed": 0, "floor_frames": 0, "floor_missed": 0, "shared": 0,
           "published": 0, "received": 0, "episodes": 0}
    cols = {p: [] for p in PHASES}
    for r in runs:
        rows = r["rows"]
        for i, p in enumerate(PHASES):
            cols[p].append(rows[:, 2 + i])
        woke, step = rows[:, 1], rows[:, 2 + PHASES.index("step")]
        m = misses(woke, step)
        late = rows[woke + step > PERIOD, 0].astype(int)
        out["frames"] += len(rows)
        out["missed"] += m["missed"]
        out["floor_frames"] += r["floor"]["frames"]
        out["floor_missed"] += r["floor"]["missed"]
        out["shared"] += shared_with_floor(late.tolist(), r["floor"]["missed_frames"])
        out["published"] += r["published"]
        out["received"] += r["received"]["state"]
        out["episodes"] += r["episodes"]
        out["granted"], out["floor_granted"] = r["granted"], r["floor"]["granted"]
    for p, c in cols.items():
        us = np.concatenate(c) * 1e6
        out["phases"][p] = {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}
    out["missed_share"] = out["missed"] / max(1, out["frames"])
    out["floor_share"] = out["floor_missed"] / max(1, out["floor_frames"])
    out["step_share"] = out["missed_share"] - out["floor_share"]
    return out


def format_table(scene: str, by_code: dict[str, dict]) -> str:
    """One scene: a row per phase, p50/p99/max per code; then the missed shares."""
    codes = list(by_code)
    w = 24
    lines = [f"{scene}: " + ", ".join(f"{c}: {s['frames']} frames, {s['episodes']} episodes" for c, s in by_code.items())
             + "; microseconds",
             f"  {'phase':<18}" + "".join(f"{c[:w - 2]:>{w}}" for c in codes),
             f"  {'':<18}" + "".join(f"{'p50    p99    max':>{w}}" for _ in codes)]
    for p in PHASES:
        cells = "".join(f"{s['phases'][p]['p50']:>{w - 14}.1f}{s['phases'][p]['p99']:>7.0f}{s['phases'][p]['max']:>7.0f}"
                        for s in by_code.values())
        lines.append(f"  {LABELS[p]:<18}{cells}")
    rows = (("missed deadline", lambda s: f"{100 * s['missed_share']:.2f}% ({s['missed']})"),
            ("floor missed", lambda s: f"{100 * s['floor_share']:.2f}% ({s['floor_missed']})"),
            ("shared with floor", lambda s: f"{s['shared']} of {s['missed']}"),
            ("step's own share", lambda s: f"{100 * s['step_share']:.2f}%"),
            ("router received", lambda s: f"{s['received']} of {s['published']}"))
    for label, cell in rows:
        lines.append(f"  {label:<18}" + "".join(f"{cell(s):>{w}}" for s in by_code.values()))
    return "\n".join(lines)


NOTES = ("missed deadline: frames whose step ended after the next tick (a late tick is caught up, as run_loop does); "
         "floor: a bare loop, same CPU and pacing, one priority lower, at the same time, half a period after the "
         "step's ticks: the share of its ticks the host delayed past the deadline anyway; shared: the step's missed "
         "frames the floor missed too (its frame just before or after); step's own share = missed - floor. Phases "
         "are timed around the calls (about 0.2 us each added); puts = sample + feedback (+ events).")


def add_args(p) -> None:
    common_args(p, scenes=",".join(SCENES), seconds="per scene and code (default 10; --quick 1)", against=True)


def run(args) -> int:
    from benchmarks.support.checkout import checkout
    from pathmod.realtime import RealtimeSettings
    names = args.scenes.split(",") if args.scenes else list(SCENES)
    seconds = args.seconds if getattr(args, "seconds", None) else (1.0 if args.quick else 10.0)
    rounds = 1 if args.quick else ROUNDS
    frames = max(10, int(round(seconds / rounds / PERIOD)))  # per round
    against = getattr(args, "against", None)
    settings = RealtimeSettings()
    load = os.getloadavg()
    print(f"teleop tick at 1 kHz, scripted operator, {seconds:g} s per scene and code in {rounds} round(s), "
          f"{os.cpu_count()} CPUs, load average {load[0]:.2f}", flush=True)
    tmp = tempfile.mkdtemp(prefix="pathmod-bench-tick-")
    results = {}
    ok = True
    try:
        with checkout(against) if against else contextlib.nullcontext() as other:
            codes = {"this": ROOT, **({against: other} if against else {})}
            for name in names:
                runs = {c: [] for c in codes}
                for rnd in range(rounds):
                    for c, folder in codes.items():
                        runs[c].append(run_once(folder, name, frames, 100 * rnd, settings, tmp))
                results[name] = {c: summarize(r) for c, r in runs.items()}
                ok &= all(s["received"] == s["published"] for s in results[name].values())
                print(format_table(name, results[name]) + "\n", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    first = next(iter(next(iter(results.values())).values()))
    print(f"loop: {first['granted']}; floor: {first['floor_granted']}")
    print(NOTES)
    after = os.getloadavg()
    print(f"load average (1, 5, 15 min): before {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, "
          f"after {after[0]:.2f} {after[1]:.2f} {after[2]:.2f}")
    out = args.json or "bench-tick.json"
    with open(out, "w") as f:
        json.dump({"benchmark": "tick", "date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.platform(),
                   "cpus": os.cpu_count(), "load_average": load, "load_average_after": after, "seconds": seconds,
                   "rounds": rounds, "against": against, "realtime": dataclasses.asdict(settings),
                   "results": results}, f, indent=1)
    print(f"wrote {out}")
    return 0 if ok else 1


if __name__ == "__main__":  # python -m benchmarks.tick sink PORT OUT (the router the channels publish to)
    if len(sys.argv) == 4 and sys.argv[1] == "sink":
        sink_main(int(sys.argv[2]), sys.argv[3])
    else:
        sys.exit("usage: python -m benchmarks.tick sink PORT OUT.json (run by `pathmod bench tick`)")
