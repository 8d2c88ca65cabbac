"""Operators as their own processes, as real sessions run them: one ``pathmod teleop`` per device.

A benchmark that steps several devices in one loop of its own process measures a session
nobody runs: with collision feedback on, three scripted operators in one Python loop fell
behind 1 kHz (60 s recorded in 81-102 s, over 12,000 late ticks). Here each device is a
``pathmod teleop`` subprocess, paced as that command paces it by default (``--realtime``),
publishing over loopback zenoh to whatever recorder is on the router at ``port``; each one
writes its loop's numbers (``--stats-json``: samples, seconds, rate_hz, late_ticks, realtime) for
the caller to report beside what the recorder stored.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass

from services.net.procs import ROOT, child_env


@dataclass(frozen=True)
class OperatorRun:
    """One operator process: ``device`` (a registered kind) on ``scene``, published as
    ``device_id``; ``options``: its ``--opt KEY=VALUE`` items (seed, duration, ...)."""

    scene: str
    device_id: str
    device: str = "scripted"
    options: tuple = ()
    #: collision feedback in the device loop (``pathmod teleop``'s default; False: --no-feedback)
    feedback: bool = True
    #: ``--realtime`` pacing (the default of ``pathmod teleop``)
    realtime: bool = True
    #: the CPU the paced loop is pinned to; "any": not pinned. teleop's own default pins to the
    #: last CPU, which suits one device per machine; several operators sharing a 2-core machine
    #: would stack their spin-waits (200 us a tick each) on that one CPU
    cpu: str = "any"
    #: microseconds the paced loop spins before each tick (teleop's default: 200, 20% of a CPU
    #: at 1 kHz, which on a real set-up is the operator's own machine's; three operators
    #: spinning on this 2-CPU machine starved the recorder's live worker: hook_rigid's repaired
    #: path ready 3.9 s after stop, the arm's 12.8 s). 0: sleep to each tick, still SCHED_FIFO
    spin_us: float = 200.0
    #: seconds the process keeps serving its history after the device is done
    linger: float = 0.5
    #: seconds of samples the process keeps for a recorder that missed some
    history: float = 60.0


def _command(run: OperatorRun, port: int, stats_json: str) -> list[str]:
    cmd = [sys.executable, "-m", "pathmod.cli", "teleop", "--device", run.device, "--scene", run.scene,
           "--device-id", run.device_id, "--linger", str(run.linger), "--history", str(run.history),
           "--stats-json", stats_json,
           "--realtime" if run.realtime else "--no-realtime", "--cpu", str(run.cpu), "--spin-us", str(run.spin_us),
           "-m", "client", "-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"]
    if not run.feedback:
        cmd.append("--no-feedback")
    for k, v in run.options:
        cmd += ["--opt", f"{k}={json.dumps(v)}"]
    return cmd


def run_operators(runs: list[OperatorRun], port: int, workdir: str, timeout: float) -> list[dict]:
    """Start one process per run at once, wait for all (``timeout`` seconds in all), and return
    each one's ``--stats-json`` numbers plus ``process_s`` (start to exit, imports included).
    Raises RuntimeError, with the end of its stderr, for a process that fails or overstays; the
    others are stopped then too."""
    os.makedirs(workdir, exist_ok=True)
    procs = []
    try:
        for r in runs:
            base = os.path.join(workdir, r.device_id)
            err = open(base + ".stderr", "w")
            p = subprocess.Popen(_command(r, port, base + ".json"), stdout=subprocess.DEVNULL, stderr=err,
                                 env=child_env(), cwd=ROOT)
            err.close()  # the child has its own copy
            procs.append((r, p, base, time.monotonic()))
        end, took = time.monotonic() + timeout, {}
        while len(took) < len(procs):  # polled, so each one's exit is seen when it happens
            for r, p, _, t0 in procs:
                if r.device_id not in took and p.poll() is not None:
                    took[r.device_id] = time.monotonic() - t0
            if time.monotonic() > end:
                late = [r.device_id for r, *_ in procs if r.device_id not in took]
                raise RuntimeError(f"operator(s) {', '.join(late)} still running after {timeout:g} s")
            time.sleep(0.02)
        out = []
        for r, p, base, _ in procs:
            if p.returncode != 0 or not os.path.isfile(base + ".json"):
                with open(base + ".stderr") as f:
                    tail = f.read()[-2000:]
                raise RuntimeError(f"operator {r.device_id} exited with {p.returncode}: {tail}")
            with open(base + ".json") as f:
                out.append({**json.load(f), "process_s": took[r.device_id]})
        return out
    finally:
        for _, p, _, _ in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
