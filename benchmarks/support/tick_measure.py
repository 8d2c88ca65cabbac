"""One scene's paced teleop ticks, phase by phase: the measurement of ``pathmod bench tick``.

The scripted operator's ``DeviceChannel.step`` runs at 1 kHz (``pathmod.realtime.RealtimeLoop``,
absolute deadlines from a given ``T0``: a late tick is caught up, as ``recorder.teleop.run_loop``
does), one 4 s episode after another (the ticks that pass while the next device and channel are
made are skipped), publishing to a subscriber in another process. Each phase is timed from
outside, by wrapping what the step calls: the device's ``read``, the channel's ``_feel`` (the
feedback step and the device's ``feel``), the encoders (``services.net.capture.encode_sample`` and
``encode_feedback``, or the channel's ``_encoder`` when it has one) and the publishers' ``put``.
Only these calls are used, which every checkout since the tick was first measured has, so the
file runs as a script on other code too (``--against REF``: its code, these timings).

    python tick_measure.py SCENE PORT FRAMES SEED OUT.npz SETTINGS_JSON

It prints ``ready`` once warmed up, then reads ``T0`` (``time.perf_counter`` seconds, which is
CLOCK_MONOTONIC and so shared with the floor's process) from stdin. ``OUT.npz``: per stepped
frame its tick number, wake-up lateness and the phases' seconds; and what was published.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

PERIOD = 1e-3
#: per-frame columns of OUT.npz, seconds (``puts`` is every put of the step: sample, feedback, events)
PHASES = ("read", "feel", "encode", "puts", "put_sample", "put_feedback", "step")
_READ, _FEEL, _ENCODE, _PUTS, _PUT_SAMPLE, _PUT_FEEDBACK = range(6)


class _TimedPublisher:
    """A publisher whose ``put`` adds its time to ``acc[slot]`` and ``acc[_PUTS]``."""

    def __init__(self, pub, acc: list, slot: int):
        self._p, self._acc, self._slot = pub, acc, slot

    def put(self, *a, **k):
        t = time.perf_counter()
        self._p.put(*a, **k)
        dt = time.perf_counter() - t
        self._acc[self._slot] += dt
        self._acc[_PUTS] += dt

    def __getattr__(self, name):  # undeclare, matching_status, ...
        return getattr(self._p, name)


def _timed(fn, acc: list, slot: int):
    def call(*a, **k):
        t = time.perf_counter()
        r = fn(*a, **k)
        acc[slot] += time.perf_counter() - t
        return r
    return call


def _instrument(ch, messages, acc: list) -> None:
    ch.device.read = _timed(ch.device.read, acc, _READ)
    ch._feel = _timed(ch._feel, acc, _FEEL)
    enc = getattr(ch, "_encoder", None)
    if enc is not None:  # a channel that encodes with a layout made once
        for name in ("sample", "feedback"):
            setattr(enc, name, _timed(getattr(enc, name), acc, _ENCODE))
    for name, slot in (("_pub", _PUT_SAMPLE), ("_feedback_pub", _PUT_FEEDBACK), ("_events", _PUT_SAMPLE)):
        if getattr(ch, name, None) is not None:
            setattr(ch, name, _TimedPublisher(getattr(ch, name), acc, slot))


def measure(scene_name: str, port: int, frames: int, seed: int, out: str, settings: dict) -> None:
    import zenoh

    from pathmod.realtime import RealtimeLoop, RealtimeSettings
    from pathmod.scenes import load_scene
    from services.net import capture as messages
    from recorder.devices import make_device
    from recorder.teleop import DeviceChannel
    from services.net.zenoh_config import loopback_config

    scene = load_scene(scene_name)
    acc = [0.0] * 6
    for name in ("encode_sample", "encode_feedback"):  # the step calls them as messages.<name>
        setattr(messages, name, _timed(getattr(messages, name), acc, _ENCODE))
    clock = time.perf_counter
    rows = np.zeros((frames, 2 + len(PHASES)))  # tick, woke, phases
    n, episodes = 0, 0
    with zenoh.open(loopback_config(port)) as session:
        with make_device("scripted", scene, seed=seed + 1000, duration=4.0) as dev:  # warm-up, unpaced
            ch = DeviceChannel(session, dev, "tickwarm")
            for _ in range(300):
                if not ch.step():
                    break
            ch.close()
            published = ch.published  # the subscriber counts these too
        print("ready", flush=True)
        t0 = float(sys.stdin.readline())
        with RealtimeLoop(PERIOD, RealtimeSettings(**settings), t0=t0) as loop:
            granted = loop.describe()
            k = max(0, int((clock() - t0) / PERIOD) + 1)
            while k < frames:
                with make_device("scripted", scene, seed=seed + episodes, duration=4.0) as dev:
                    ch = DeviceChannel(session, dev, f"tick{seed + episodes}")
                    _instrument(ch, messages, acc)
                    episodes += 1
                    k = max(k, int((clock() - t0) / PERIOD) + 1)  # the ticks making it took are skipped
                    more = True
                    while more and k < frames:
                        tick = t0 + k * PERIOD
                        a = loop.wait(tick)
                        acc[:] = (0.0,) * 6
                        more = ch.step()
                        b = clock()
                        rows[n, :2] = k, a - tick
                        rows[n, 2:8] = acc
                        rows[n, 8] = b - a
                        n += 1
                        k += 1
                    ch.close()
                    published += ch.published
    np.savez(out, rows=rows[:n], published=published, episodes=episodes, granted=granted)


if __name__ == "__main__":
    if len(sys.argv) != 7:
        sys.exit("usage: tick_measure.py SCENE PORT FRAMES SEED OUT.npz SETTINGS_JSON (run by `pathmod bench tick`)")
    measure(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5], json.loads(sys.argv[6]))
