"""Crash recovery with a real ``kill -9`` of a recorder subprocess.

While a scripted device records, the recorder process is killed. Its episode file keeps every
record up to the last flush; a torn record at the end is dropped; the restarted recorder marks
the episode interrupted and, as the device is still publishing, fetches what it missed from the
device's history, so the finished episode has no gap, and repairs it live (a new repairer fed
the samples on disk first). If the device is gone by then, the episode is finalised from what
was on disk.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
import zenoh

from conftest import ROOT, child_env, free_port
from pathmod.parts import Context
from pathmod.path import load_path
from pathmod.scenes import load_scene
from pathmod.standard_parts import strict_path
from recorder import episode_file as ef
from recorder.devices import make_device
from recorder.finalize import load_episode
from recorder.teleop import DeviceChannel, run_loop
from _support import wait_for, wait_until  # noqa: F401
from services.net.zenoh_config import loopback_config


def spawn_recorder(port, store, *extra):
    env = child_env()
    return subprocess.Popen([sys.executable, "-m", "pathmod.cli", "serve", "recorder", "--store", store,
                             "--spacing", "0", "--resume-timeout", "1.5", "-m", "peer", "-e",
                             f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=ROOT)



def recorder_alive(session):
    return bool(list(session.liveliness().get("pathmod/alive/recorder/main", timeout=1.0)))


def episode_dirs(store):
    return [d for d in os.listdir(store) if os.path.isfile(os.path.join(store, d, "episode.rec"))]


def read_summary(store, eid):
    try:
        with open(os.path.join(store, eid, "summary.json")) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


@pytest.fixture
def bus():
    port = free_port()
    with zenoh.open(loopback_config(port, listen=True, mode="router")) as router, \
            zenoh.open(loopback_config(port)) as dev:
        yield port, dev


def start_device(session, name, seconds, seed=7, hold=None):
    """A scripted device publishing in a thread; ``hold``: (n, event): it pauses after ``n``
    samples until ``event`` is set."""
    d = make_device("scripted", load_scene("walls"), seed=seed, duration=seconds).open()
    ch = DeviceChannel(session, d, name, feedback=False)  # the planned motion: known sample counts
    ch.stop = threading.Event()
    on_tick = None if hold is None else (lambda k: k < hold[0] or hold[1].wait())
    t = threading.Thread(target=run_loop, args=([ch], 1000.0, ch.stop, 1.0, on_tick), daemon=True)
    t.start()
    return ch, t


def samples_on_disk(store) -> int:
    eids = episode_dirs(store)
    if not eids:
        return 0
    return sum(1 for k, _ in ef.read_records(os.path.join(store, eids[0], "episode.rec")).records if k == ef.SAMPLE)


def record_then_kill(port, session, store, name, seconds, after):
    """A recorder records device ``name`` (a ``seconds`` route) and is SIGKILLed once ``after``
    samples are in its episode file (written while it records, not at its end: the wait is for
    that, with no bound on how late); returns the device's (channel, thread), still publishing,
    the samples the file had before the kill and those published by then. The device pauses
    500 samples on if the file is not there yet, so that it is mid-route at the kill however
    slow the machine (on a quiet one it never pauses)."""
    p = spawn_recorder(port, store)
    killed, ch = threading.Event(), None
    try:
        wait_for(lambda: recorder_alive(session))
        ch, t = start_device(session, name, seconds, hold=(after + 500, killed))
        seen = wait_for(lambda: (lambda n: n if n >= after else None)(samples_on_disk(store)), 60, 0.01)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
        published = ch.seq if ch else 0
        killed.set()
    return ch, t, seen, published


def test_kill9_mid_episode_then_restart_recovers_everything(bus, tmp_path):
    port, session = bus
    store = str(tmp_path / "store")
    ch, t, seen, published = record_then_kill(port, session, store, "crash-dev", 3.0, 1200)
    p = None
    try:
        (eid,) = episode_dirs(store)
        rec = os.path.join(store, eid, "episode.rec")
        on_disk = ef.read_records(rec)
        samples = sum(1 for k, _ in on_disk.records if k == ef.SAMPLE)
        # what was in the file before the kill is still there (how much the last flush interval
        # and the bus hold back, in ms, is measured by `pathmod bench recorder`, not here); the
        # device is mid-route
        assert on_disk.records[0][0] == ef.HEADER
        assert seen <= samples <= published < 3001, (seen, samples, published)
        # simulate a write torn by the crash: half a record at the end
        torn = ef.frame(ef.SAMPLE, b"z" * 120)[:57]
        with open(rec, "ab") as f:
            f.write(torn)
        p = spawn_recorder(port, store)
        t.join(10)  # the device finishes its route meanwhile
        s = wait_for(lambda: read_summary(store, eid), 30)
        ch.close()
        assert s["status"] == "interrupted" and s["interrupted"] is True
        assert s["samples"] == 3001 and s["lost"] == 0 and s["gaps"] == []  # the history filled the hole
        # what was published while no recorder ran came from the device's history, the rest live
        assert 0 < s["recovered"] <= 3001 - samples
        ep = load_episode(rec)
        assert ep["torn_bytes"] == 0 and list(ep["seqs"]) == list(range(3001))
        (recovery,) = ep["recoveries"]
        assert recovery["dropped_bytes"] == len(torn) and recovery["samples"] == samples
        assert ep["footer"]["status"] == "interrupted"
        # the resumed episode was repaired live too: the samples on disk, then those the history
        # and the device brought, all of them, into one strict-valid path from start to goal
        s = wait_for(lambda: (lambda x: x if x and ("live_repaired" in x or "live_error" in x) else None)(
            read_summary(store, eid)), 30)
        assert "live_error" not in s and s["live_repair"]["nodes_in"] == 3001, s.get("live_repair")
        assert s["live_repair"]["accepted"] and s["live_repair"]["stretches"] >= 1  # the planned motion collides
        scene = load_scene("walls")
        live = load_path(os.path.join(store, eid, "live_repaired.msgpack"), scene.space)
        ctx = Context(scene.checker(), np.random.default_rng(0), ep["states"][0], ep["states"][-1])
        assert strict_path(live, ctx).accepted
    finally:
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGINT)
            p.wait(10)


def test_kill9_and_the_device_is_gone(bus, tmp_path):
    port, session = bus
    store = str(tmp_path / "store")
    ch, t, _, _ = record_then_kill(port, session, store, "gone-dev", 3.0, 800)
    p = None
    try:
        ch.stop.set()  # the device goes away with the recorder down: nothing to replay
        t.join(10)
        ch.close()
        (eid,) = episode_dirs(store)
        samples = sum(1 for k, _ in ef.read_records(os.path.join(store, eid, "episode.rec")).records if k == ef.SAMPLE)
        p = spawn_recorder(port, store)
        s = wait_for(lambda: read_summary(store, eid), 30)
        assert s["status"] == "interrupted" and s["samples"] == samples
        assert os.path.exists(os.path.join(store, eid, "recorded.npy"))
    finally:
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGINT)
            p.wait(10)
        t.join(10)


def test_kill9_and_the_device_finishes_before_the_restart(bus, tmp_path):
    """The device ends its route while no recorder runs, and keeps serving its history while no
    recorder answers (run_loop's reconnect_wait): the restarted recorder asks it for its last
    sequence number and fetches the rest, so nothing is lost although no live sample ever comes
    again; once heard, the device finishes."""
    port, session = bus
    store = str(tmp_path / "store")
    ch, t, _, _ = record_then_kill(port, session, store, "done-dev", 2.0, 600)
    p = None
    try:
        wait_for(lambda: ch.seq == 2001, 20)  # the route is over before the recorder is back
        t.join(3)
        assert t.is_alive()  # nobody has heard the tail yet: the device waits instead of exiting
        (eid,) = episode_dirs(store)
        p = spawn_recorder(port, store)
        s = wait_for(lambda: read_summary(store, eid), 30)
        t.join(15)
        assert not t.is_alive()  # heard: it lingers its second and ends
        ch.close()
        assert s["status"] == "interrupted" and s["samples"] == 2001 and s["lost"] == 0, s
        assert list(load_episode(os.path.join(store, eid, "episode.rec"))["seqs"]) == list(range(2001))
    finally:
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGINT)
            p.wait(10)
