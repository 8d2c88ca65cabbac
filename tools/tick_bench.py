"""The whole teleop tick with the scripted operator, ``DeviceChannel.step`` paced at 1 kHz (its
read, the feedback step and feel, both encodings, the puts of the sample and of the feedback to a
loopback zenoh peer that subscribes to them, the history), for the online operator in floats
(recorder.devices.scripted.Operator) and its former numpy formulation
(tests/scripted_reference.py), alternating in one run. Prints p50/p99 of a step, the share of
frames whose step ended after its 1 ms deadline, and per phase (read; feedback + feel) p50/p99.

    PYTHONPATH=$PWD python tools/tick_bench.py [--frames 10000] [--rounds 2] [--cprofile]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pathmod.realtime import RealtimeLoop, RealtimeSettings  # noqa: E402
from pathmod.scenes import load_scene  # noqa: E402
from recorder.devices import make_device, scripted  # noqa: E402
from recorder.teleop import DeviceChannel  # noqa: E402
from services.procs import free_port  # noqa: E402
from tests.scripted_reference import ReferenceOperator  # noqa: E402

IMPLS = {"floats": scripted.Operator, "numpy": ReferenceOperator}


def _sessions():
    import zenoh
    port = free_port()
    a, b = zenoh.Config(), zenoh.Config()
    a.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    b.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    for c in (a, b):
        c.insert_json5("scouting/multicast/enabled", "false")
    pub = zenoh.open(a)
    sub_s = zenoh.open(b)
    got = [0]
    sub = sub_s.declare_subscriber("pathmod/**", lambda s: got.__setitem__(0, got[0] + 1))
    time.sleep(0.5)  # the link is up before the loop starts
    return pub, sub_s, sub, got


def measure(session, scene, impl: str, frames: int, seed: int, profile: cProfile.Profile | None = None) -> dict:
    scripted.Operator = IMPLS[impl]
    steps, reads, feels = [], [], []
    period, missed, done_frames = 1e-3, 0, 0
    try:
        with RealtimeLoop(period, RealtimeSettings()) as loop:
            while done_frames < frames:
                dev = make_device("scripted", scene, seed=seed, duration=4.0)
                seed += 1
                with dev:
                    ch = DeviceChannel(session, dev, f"tick{seed}")
                    read, feel = dev.read, ch._feel

                    def timed_read(read=read):
                        t = time.perf_counter(); c = read(); reads.append(time.perf_counter() - t); return c

                    def timed_feel(q, feel=feel):
                        t = time.perf_counter(); r = feel(q); feels.append(time.perf_counter() - t); return r

                    dev.read, ch._feel = timed_read, timed_feel
                    loop.t0 = time.perf_counter() + 0.002
                    k, more = 0, True
                    if profile:
                        profile.enable()
                    while more and done_frames < frames:
                        tick = loop.t0 + k * period
                        loop.wait(tick)
                        t = time.perf_counter()
                        more = ch.step()
                        end = time.perf_counter()
                        steps.append(end - t)
                        missed += end > tick + period
                        k += 1
                        done_frames += 1
                        if end > tick + period:  # behind: start again from now, as a late tick does
                            loop.t0, k = end, 0
                    if profile:
                        profile.disable()
                    ch.close()
    finally:
        scripted.Operator = IMPLS["floats"]
    us = lambda x: np.percentile(np.asarray(x) * 1e6, [50, 99])  # noqa: E731
    return {"scene": scene.name, "impl": impl, "frames": len(steps), "step": us(steps), "read": us(reads),
            "feel": us(feels), "missed": missed / len(steps)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--scenes", default="walls,arm_shelf")
    ap.add_argument("--cprofile", action="store_true", help="print the top functions of the float operator's steps")
    args = ap.parse_args()
    pub, sub_s, sub, got = _sessions()
    print(f"load average before: {os.getloadavg()}")
    print(f"{'scene':<11}{'operator':<9}{'frames':>7}{'step p50':>10}{'p99':>8}{'missed':>8}"
          f"{'read p50':>10}{'p99':>8}{'fb+feel p50':>13}{'p99':>8}   (us)")
    try:
        for name in args.scenes.split(","):
            scene = load_scene(name)
            for r in range(args.rounds):
                for impl in ("numpy", "floats"):
                    m = measure(pub, scene, impl, args.frames, seed=100 * r)
                    print(f"{m['scene']:<11}{m['impl']:<9}{m['frames']:>7}{m['step'][0]:>10.0f}{m['step'][1]:>8.0f}"
                          f"{100 * m['missed']:>7.2f}%{m['read'][0]:>10.0f}{m['read'][1]:>8.0f}"
                          f"{m['feel'][0]:>13.0f}{m['feel'][1]:>8.0f}", flush=True)
            if args.cprofile:
                prof = cProfile.Profile()
                measure(pub, scene, "floats", min(args.frames, 5000), seed=7, profile=prof)
                pstats.Stats(prof).sort_stats("tottime").print_stats(12)
        print(f"load average after: {os.getloadavg()}; samples received by the subscriber: {got[0]}")
    finally:
        sub.undeclare()
        sub_s.close()
        pub.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
