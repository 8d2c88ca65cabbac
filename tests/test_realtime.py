"""pathmod.realtime: a paced loop asks for what a haptic loop needs, says what it got, and gives
it all back when it ends."""

from __future__ import annotations

import gc
import os
import sys
import time

import numpy as np
import pytest

from pathmod.realtime import RealtimeLoop, RealtimeSettings


def test_the_loop_restores_what_it_changed():
    affinity, gc_on = os.sched_getaffinity(0), gc.isenabled()
    policy, switch, rss = os.sched_getscheduler(0), sys.getswitchinterval(), _status_kb("VmRSS")
    with RealtimeLoop(1e-3) as loop:
        g = loop.granted
        assert g["cpu"] == max(affinity) and os.sched_getaffinity(0) == {g["cpu"]}
        assert g["gc_off"] and not gc.isenabled() and gc.get_freeze_count() > 0
        if g["priority"].startswith("SCHED_FIFO"):
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
        assert "CPU" in loop.describe() and "spin 200 us" in loop.describe()
        # a thread holding the GIL hands it over within 100 us, not Python's 5 ms
        assert sys.getswitchinterval() == pytest.approx(1e-4) and g["switch_interval_us"] == 100
        if g["memory_locked"]:  # locked as touched: nothing was faulted in up front
            assert _status_kb("VmLck") > 0 and _status_kb("VmRSS") < rss + 50_000
    assert os.sched_getaffinity(0) == affinity and gc.isenabled() == gc_on and gc.get_freeze_count() == 0
    assert os.sched_getscheduler(0) == policy and sys.getswitchinterval() == switch
    assert _status_kb("VmLck") == 0


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ":"))


def test_a_plain_loop_changes_nothing():
    affinity = os.sched_getaffinity(0)
    switch = sys.getswitchinterval()
    plain = RealtimeSettings(priority=0, cpu=None, lock_memory=False, gc_off=False, spin=0.0, switch_interval=None)
    with RealtimeLoop(1e-3, plain) as loop:
        assert loop.granted["cpu"] is None and not loop.granted["memory_locked"] and not loop.granted["gc_off"]
        assert loop.granted["priority"].startswith("normal") and os.sched_getaffinity(0) == affinity
        assert gc.isenabled() and sys.getswitchinterval() == switch and "GIL" not in loop.describe()


def test_wait_returns_at_each_tick_never_before_it():
    with RealtimeLoop(1e-3, RealtimeSettings(priority=0, lock_memory=False)) as loop:
        back = [loop.wait(loop.t0 + k * loop.period) for k in range(100)]
    assert all(b >= loop.t0 + k * loop.period for k, b in enumerate(back))
    late = time.perf_counter() - 1.0
    with RealtimeLoop(1e-3, RealtimeSettings(priority=0, lock_memory=False)) as loop:
        assert loop.wait(late) >= late  # a tick already past returns at once


def test_bad_settings_are_clear_errors():
    for kw in ({"priority": 100}, {"spin": -1.0}, {"gc_interval": -1.0}, {"switch_interval": 0.0}):
        with pytest.raises(ValueError):
            RealtimeSettings(**kw)
    with pytest.raises(ValueError, match="period"):
        RealtimeLoop(0.0)
    with pytest.raises(ValueError, match="CPU"):
        with RealtimeLoop(1e-3, RealtimeSettings(priority=0, lock_memory=False, cpu=10 ** 6)):
            pass


def test_the_teleop_loop_paced_as_a_haptic_loop(monkeypatch):
    """recorder.teleop.run_loop with ``realtime``: every channel stepped once per tick until it
    is done, the granted pacing reported, and the process left as it was."""
    from recorder.teleop import run_loop

    class Channel:  # what run_loop needs of a DeviceChannel
        def __init__(self, n):
            self.n, self.times = n, []

        def step(self):
            self.times.append(time.perf_counter())
            return len(self.times) < self.n

        def _heartbeat(self):
            pass

    chans = [Channel(200), Channel(120)]
    waits = []  # (ticks stepped so far, the tick waited for): what the loop asked of the pacer
    wait = RealtimeLoop.wait
    monkeypatch.setattr(RealtimeLoop, "wait", lambda loop, tick: waits.append((len(chans[0].times), tick))
                        or wait(loop, tick))
    affinity = os.sched_getaffinity(0)
    stats = run_loop(chans, 1000.0, linger=0.0, realtime=RealtimeSettings(lock_memory=False))
    assert [len(c.times) for c in chans] == [200, 120] and stats["ticks"] == 200
    assert "CPU" in stats["realtime"] and os.sched_getaffinity(0) == affinity and gc.isenabled()
    # the pacer waited after each tick except those already a period late (which it counts), each
    # time for the next tick of one absolute schedule 1 ms apart (not 1 ms after the last step)
    assert len(waits) + stats["late_ticks"] == 200 and len(waits) > 0, (len(waits), stats)
    k, tick = np.array(waits).T
    t0 = tick - k * 1e-3
    assert np.allclose(t0, t0[0], rtol=0, atol=1e-9), t0 - t0[0]
    # and no tick ran before its time, however late others were (a loaded machine only delays)
    t = np.array(chans[0].times)
    assert np.all(t[1:] >= t0[0] + np.arange(1, 200) * 1e-3), t[1:] - t0[0] - np.arange(1, 200) * 1e-3


def test_the_teleop_command_paces_its_loop_by_default():
    from pathmod.cli import build_parser
    ap = build_parser()
    base = ["teleop", "--device", "scripted", "--scene", "walls"]
    assert ap.parse_args(base).realtime is True and ap.parse_args(base + ["--realtime"]).realtime is True
    assert ap.parse_args(base + ["--no-realtime"]).realtime is False


def test_steal_time_is_read_or_none():
    from pathmod.realtime import steal_seconds
    total, cpu0 = steal_seconds(), steal_seconds(0)
    if total is not None:  # Linux: the sum over CPUs is at least one CPU's
        assert total >= cpu0 >= 0
    assert steal_seconds(10 ** 6) is None
