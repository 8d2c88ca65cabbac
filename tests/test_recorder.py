"""(About 600 lines: the tests share one module-scoped bus with a recorder and a repair service,
which costs seconds to start; split by topic below.)

The recorder over real zenoh sessions: scripted operators end to end through the real repair
service, several devices at once, gaps (recovered and lost), duplicates and out-of-order
samples, malformed input, control requests, exports, and the keyboard through a pty."""

from __future__ import annotations

import json
import os
import pty
import signal
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from _recorder_net import recorder_net, recorder_seen, run_channels  # noqa: F401  (recorder_seen: for the modules that import it from here)
from conftest import ROOT, child_env, free_port
from pathmod.metrics import evaluate
from pathmod.path import load_path
from pathmod.scenes import load_scene
from recorder import episode_file as ef
from services.net import capture as messages
from services.net.keys import Keys, check_id
from services.net.protocol import decode
from recorder.client import ControlError, control, status
from recorder.devices import make_device
from recorder.service import Recorder, RecorderSettings
from recorder.teleop import DeviceChannel, run_loop, teleop
from _lossy import lossy
from _support import wait_for, wait_until  # noqa: F401
from services.net.zenoh_config import loopback_config



@pytest.fixture(scope="module")
def net(tmp_path_factory):
    with recorder_net(str(tmp_path_factory.mktemp("store")), repair_service=True, recovery_delay=0.01) as n:
        yield n


def summary(net, eid):
    with open(os.path.join(net["store"], eid, "summary.json")) as f:
        return json.load(f)


def episodes_of(net, device):
    return [e for e in net["rec"].done.values() if e.get("device") == device]


def finished(net, device, n=1, repaired=True):
    def ok():
        eps = episodes_of(net, device)
        if len(eps) >= n and all(e.get("repaired") or not repaired for e in eps):
            return eps
    return wait_for(ok, 30)


# --- end to end ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def e2e(net):
    """A scripted operator's episode in walls, recorded and repaired: (teleop's stats, the
    episode). Module-scoped, so each test that reads it also runs alone."""
    scene = load_scene("walls")
    # the raw stream only (feedback off): the recording is the planned motion, compared below
    stats = teleop(net["dev"], make_device("scripted", scene, seed=1, duration=1.0), "e2e-walls", linger=0.3,
                   feedback=False)
    (ep,) = finished(net, "e2e-walls")
    return stats, ep


def test_scripted_operator_end_to_end(net, e2e):
    scene = load_scene("walls")
    stats, ep = e2e
    assert stats["samples"] == 1001
    d = os.path.join(net["store"], ep["episode"])
    for f in ("episode.rec", "recorded.msgpack", "recorded.npy", "repaired.msgpack", "repaired.npy", "summary.json"):
        assert os.path.exists(os.path.join(d, f)), f
    rec = load_path(os.path.join(d, "recorded.msgpack"), scene.space)
    rep = load_path(os.path.join(d, "repaired.msgpack"), scene.space)
    meta = rec.metadata
    assert meta["samples"] == 1001 and meta["lost"] == 0 and meta["gaps"] == []
    assert meta["scene"] == "walls" and meta["device"] == "e2e-walls" and meta["device_kind"] == "scripted"
    assert meta["operator"] == "scripted-seed1" and meta["rate_nominal_hz"] == 1000.0
    assert 0.8 < meta["rate_ratio"] < 1.2
    assert meta["interrupted"] is False and [m["label"] for m in meta["marks"]] == [f"wall{i}" for i in range(5)]
    assert meta["resampled_spacing"] == scene.resolution and len(rec) == meta["nodes"] < 1001
    # the recorded path is what the device sent, resampled: ends kept exactly
    with make_device("scripted", scene, seed=1, duration=1.0) as dev:
        truth = np.array([dev.read().q for _ in range(dev.ticks)])
    assert np.allclose(rec.states[0], truth[0]) and np.allclose(rec.states[-1], truth[-1])
    # the repair service's answer, stored beside it
    assert "accepted" in rep.metadata and rep.metadata["service"].startswith("repair-")
    c = scene.checker()
    before, after = evaluate(rec, c), evaluate(rep, c)
    assert after.colliding_nodes <= before.colliding_nodes
    assert summary(net, ep["episode"])["repaired"] == "repaired.msgpack"


def test_several_devices_at_once(net):
    walls, hook = load_scene("walls"), load_scene("hook_rigid")
    devs = [("multi-a", walls, 2), ("multi-b", hook, 3), ("multi-c", walls, 4)]
    chans = []
    for name, scene, seed in devs:
        d = make_device("scripted", scene, seed=seed, duration=1.0).open()
        chans.append(DeviceChannel(net["dev"], d, name, feedback=False))
    run_channels(chans)
    for name, scene, _ in devs:
        (ep,) = finished(net, name)
        s = summary(net, ep["episode"])
        assert s["samples"] == 1001 and s["lost"] == 0 and s["scene"] == scene.name and s["status"] == "complete"


# --- gaps ----------------------------------------------------------------------------------
def test_dropped_samples_are_fetched_from_history(net):
    before = net["rec"].counters["recovered"]
    drop = set(range(100, 150)) | {500, 998, 999, 1000}  # including the tail and the stop event
    teleop(net["dev"], make_device("scripted", load_scene("walls"), seed=5, duration=1.0), "gap-recover",
           linger=1.0, channel=lossy(drop=drop), feedback=False)
    (ep,) = finished(net, "gap-recover")
    s = summary(net, ep["episode"])
    assert s["samples"] == 1001 and s["lost"] == 0 and s["gaps"] == []
    assert s["recovered"] == len(drop)
    assert net["rec"].counters["recovered"] - before == len(drop)


def test_a_gap_longer_than_one_history_reply_is_fetched_in_one_query(net, tmp_path):
    """The device answers a history query in replies of HISTORY_BATCH samples, all on one key;
    zenoh's default consolidation would deliver only the last of them (each retry then got one
    more batch, and a device that had finished before a recorder restart lost the first). With
    one query allowed, every reply must count."""
    from recorder.teleop import HISTORY_BATCH
    drop = set(range(10, 2001))  # all but the first ten: only the heartbeats reveal them
    assert len(drop) > 2 * HISTORY_BATCH
    s = RecorderSettings(str(tmp_path), prefix="gaplong", recovery_retries=1, publish=False)
    with Recorder(net["srv"], s) as rec:
        recorder_seen(net["dev"], "gaplong")
        teleop(net["dev"], make_device("scripted", load_scene("walls"), seed=8, duration=2.0), "gap-long",
               "gaplong", linger=1.0, channel=lossy(drop=drop), feedback=False)
        (ep,) = wait_for(lambda: [e for e in rec.done.values() if e.get("device") == "gap-long"])
    assert (ep["samples"], ep["lost"], ep["gaps"], ep["recovered"]) == (2001, 0, [], len(drop))


def test_samples_that_arrive_before_the_device_info_are_fetched_again(net):
    """A teleop session that starts publishing before the recorder's subscription reaches it
    loses its first puts on the way: the info and the sample with the start event. The samples
    after them arrive before any info, so they cannot be stored yet; once the info comes (the
    heartbeat), the recorder fetches all of them from the device's history."""
    teleop(net["dev"], make_device("scripted", load_scene("walls"), seed=3, duration=0.5), "late-info",
           linger=1.0, channel=lossy(drop={0, 1, 2}, info=False), feedback=False)
    (ep,) = finished(net, "late-info", repaired=False)
    s = summary(net, ep["episode"])
    assert (s["samples"], s["lost"], s["gaps"], s["status"]) == (501, 0, [], "complete")


def test_lost_samples_are_recorded_as_gaps(net):
    before = net["rec"].counters["lost"]
    forget = set(range(200, 210)) | {700}
    teleop(net["dev"], make_device("scripted", load_scene("walls"), seed=6, duration=1.0), "gap-lost",
           linger=1.0, channel=lossy(forget=forget), feedback=False)
    (ep,) = finished(net, "gap-lost")
    s = summary(net, ep["episode"])
    assert s["gaps"] == [[200, 209], [700, 700]] and s["lost"] == 11
    assert s["samples"] == 1001 - 11
    assert net["rec"].counters["lost"] - before == 11


# --- hand-made streams: duplicates, disorder, malformed samples ----------------------------
class RawDevice:
    """Publishes exactly the bytes a test gives, as a device called ``name`` would."""

    def __init__(self, session, name, scene="walls", scene_name=None, rate_hz=1000.0):
        sc = load_scene(scene)
        self.name, self.s = name, session
        self.info = messages.device_info(name, scene_name or scene, sc.space.describe(), rate_hz, "test", "tester", run=1)
        self.q = np.array(sc.start)

    def sample(self, seq, events=(), q=None):
        ev = [dict(e, info=self.info) if e.get("event") == "start" else e for e in events]
        return messages.encode_sample(self.name, seq, time.monotonic_ns(), time.time_ns(),
                                      self.q if q is None else q, 0, ev)

    def put(self, payload, key=None):
        self.s.put(key or Keys().teleop(self.name, "state"), payload,
                   congestion_control=zenoh.CongestionControl.BLOCK)


def test_duplicates_and_out_of_order(net):
    r = RawDevice(net["dev"], "raw-order")
    c0 = dict(net["rec"].counters)
    for seq in (0, 1, 2, 2, 4, 3, 1, 5):
        r.put(r.sample(seq, [{"event": "start"}] if seq == 0 else [{"event": "stop"}] if seq == 5 else []))
    (ep,) = finished(net, "raw-order", repaired=False)
    s = summary(net, ep["episode"])
    assert s["samples"] == 6 and s["lost"] == 0
    assert s["duplicates"] == 2 and s["out_of_order"] == 1
    c = net["rec"].counters
    assert c["duplicates"] - c0.get("duplicates", 0) == 2 and c["out_of_order"] - c0.get("out_of_order", 0) == 1


def test_a_sample_declared_lost_that_comes_late_is_stored_and_its_stop_honoured(net):
    """The stop's sample is lost on the bus, and with no history to fetch it from it is declared
    lost; then it comes after all: it is stored and the episode ends there (it was dropped as a
    duplicate, and the episode recorded on forever), lost goes back down; a genuine duplicate
    stays one. Once its episode is finalised, a late sample stays lost (too_late)."""
    rec = net["rec"]
    c0 = dict(rec.counters)
    delta = lambda k: rec.counters[k] - c0.get(k, 0)  # noqa: E731
    r = RawDevice(net["dev"], "raw-late")
    r.put(r.sample(0, [{"event": "start"}]))
    for seq in [*range(1, 10), *range(11, 16)]:  # 10, the stop, never reaches the recorder
        r.put(r.sample(seq))
    wait_for(lambda: delta("lost") == 1)
    r.put(r.sample(5))
    r.put(r.sample(10, [{"event": "stop"}]))
    (ep,) = finished(net, "raw-late", repaired=False)
    s = summary(net, ep["episode"])
    # what came after the stop (11..15) was the device's between episodes, not the episode's
    assert (s["samples"], s["seq_last"], s["lost"], s["gaps"], s["status"]) == (11, 10, 0, [], "complete")
    assert s["out_of_order"] == 1 and s["duplicates"] == 1
    assert (delta("lost"), delta("recovered_late"), delta("duplicates")) == (0, 1, 1)
    r2 = RawDevice(net["dev"], "raw-sealed")
    for seq, ev in ((0, [{"event": "start"}]), (1, []), (2, []), (4, [])):
        r2.put(r2.sample(seq, ev))
    wait_for(lambda: delta("lost") == 1)
    r2.put(r2.sample(5, [{"event": "stop"}]))
    (ep2,) = finished(net, "raw-sealed", repaired=False)
    assert (summary(net, ep2["episode"])["gaps"], ep2["lost"]) == ([[3, 3]], 1)
    r2.put(r2.sample(3))
    wait_for(lambda: delta("too_late") == 1)
    assert (delta("lost"), delta("recovered_late"), delta("duplicates")) == (1, 1, 1)


def test_malformed_samples_are_counted_and_never_stored(net):
    r = RawDevice(net["dev"], "raw-bad")
    rec = net["rec"]
    rejected0 = rec.counters["rejected"]
    r.put(r.sample(0, [{"event": "start"}]))
    good = msgpack.unpackb(r.sample(1))
    bad = [b"\x00\xffgarbage", msgpack.packb([1, 2, 3]), msgpack.packb({**good, "v": 9}),
           r.sample(1, q=np.full(7, np.nan)), r.sample(1, q=np.zeros(3)),  # NaN, wrong dimension
           msgpack.packb({**good, "seq": -4}), msgpack.packb({**good, "events": "start"}),
           msgpack.packb({**good, "device": "someone-else"}),  # not the device of its key
           b"\x93" + b"x" * 200_000,  # huge
           r.sample(10**12)]  # an implausible jump in the sequence
    for b in bad:
        r.put(b)
    r.put(r.sample(1))
    r.put(r.sample(2, [{"event": "stop"}]))
    (ep,) = finished(net, "raw-bad", repaired=False)
    s = summary(net, ep["episode"])
    assert s["samples"] == 3 and s["lost"] == 0
    assert rec.counters["rejected"] - rejected0 == len(bad)
    st = status(net["dev"])
    assert st["rejected"] >= len(bad) and any("raw-bad" in e for e in st["errors"])


# --- control ---------------------------------------------------------------------------------
class PacedDevice(RawDevice):
    """A hand-driven 500 Hz device for the control tests: its info comes first (the recorder
    then knows it, with no episode yet), its samples carry exact stamps 2 ms apart, and
    :meth:`send` returns once the recorder has seen them, so every control request lands between
    known sequence numbers, and counts and rates are exact however slow the machine is."""

    def __init__(self, net, name):
        super().__init__(net["dev"], name, rate_hz=500.0)
        self.rec, self.seq, self.t0 = net["rec"], 0, time.monotonic_ns()
        self.put(messages.pack({"type": "info", **self.info}), Keys().teleop(name, "info"))
        wait_for(lambda: name in self.rec.streams and self.rec.streams[name].info)

    def send(self, n):
        for _ in range(n):
            q = np.array(self.q)
            q[0] += 1e-3 * self.seq  # a path with a length
            self.put(messages.encode_sample(self.name, self.seq, self.t0 + 2_000_000 * self.seq, time.time_ns(), q))
            self.seq += 1
        wait_for(lambda: self.rec.streams[self.name].max_seq == self.seq - 1)

    def control(self, op, **kw):
        return control(self.s, op, device=self.name, **kw)

    def live(self, eid):
        return control(self.s, "get", episode=eid)["episode"]


def test_control_start_records_from_the_next_sample(net):
    d = PacedDevice(net, "ctl-start")
    d.send(10)  # before any episode: not recorded
    r = d.control("start")
    assert r["s0"] == 10
    with pytest.raises(ControlError, match="already recording"):
        d.control("start")
    d.send(5)
    assert d.live(r["episode"])["samples"] == 5
    d.control("stop")
    (ep,) = finished(net, "ctl-start", repaired=False)
    s = summary(net, r["episode"])
    assert (s["samples"], s["seq_first"], s["seq_last"], s["lost"], s["status"]) == (5, 10, 14, 0, "complete")


def test_control_pause_and_resume_skip_samples_without_a_gap(net):
    d = PacedDevice(net, "ctl-pause")
    eid = d.control("start")["episode"]
    d.send(20)
    d.control("pause")
    with pytest.raises(ControlError, match="already paused"):
        d.control("pause")
    d.send(10)  # while paused: seen, not stored
    got = d.live(eid)
    assert got["status"] == "paused" and got["samples"] == 20
    d.control("resume")
    with pytest.raises(ControlError, match="already recording"):
        d.control("resume")
    d.send(20)
    d.control("stop")
    finished(net, "ctl-pause", repaired=False)
    s = summary(net, eid)
    assert s["samples"] == 40 and s["lost"] == 0 and s["gaps"] == []  # pausing is not a gap
    assert s["rate_ratio"] == pytest.approx(1.0)  # nor slowness


def test_control_mark_is_stored_with_its_label(net):
    d = PacedDevice(net, "ctl-mark")
    eid = d.control("start")["episode"]
    d.send(5)
    assert d.control("mark", label="here")["seq"] == 4  # at the last sample seen
    d.send(5)
    d.control("stop")
    finished(net, "ctl-mark", repaired=False)
    assert summary(net, eid)["marks"] == [{"seq": 4, "label": "here"}]


def test_control_get_shows_the_live_episode(net):
    d = PacedDevice(net, "ctl-get")
    eid = d.control("start")["episode"]
    d.send(50)
    got = d.live(eid)
    assert got["status"] == "recording" and got["samples"] == 50 and got["device"] == "ctl-get"
    assert got["rate_nominal_hz"] == 500.0 and got["rate_achieved_hz"] == pytest.approx(500.0)
    assert any(e["episode"] == eid and e["status"] == "recording" for e in control(d.s, "list")["episodes"])
    d.control("stop")


def test_control_stop_finalises_the_episode(net):
    d = PacedDevice(net, "ctl-stop")
    eid = d.control("start")["episode"]
    d.send(30)
    r = d.control("stop")
    assert (r["episode"], r["seq"]) == (eid, 29)  # at the last sample seen
    with pytest.raises(ControlError, match="no episode recording"):
        d.control("stop")
    (ep,) = finished(net, "ctl-stop", repaired=False)
    assert ep["status"] == "complete" and ep["samples"] == 30
    assert any(e["episode"] == eid and e["status"] == "complete" for e in control(d.s, "list")["episodes"])
    full = control(d.s, "get", episode=eid, states=True)
    # relative to the store: a reply never discloses where the store is (issue 23)
    assert full["dir"] == eid and full["recorded"]["shape"][1] == 7


def test_the_longest_device_id_still_makes_a_valid_episode_id(net):
    name = "L" * 128  # the longest id the one rule allows
    d = PacedDevice(net, name)
    errors0 = net["rec"].counters["internal_errors"]
    eid = d.control("start")["episode"]
    assert check_id(eid) == eid and eid.startswith("L" * 80 + "-")
    d.send(5)
    d.control("stop")
    (ep,) = finished(net, name, repaired=False)
    assert ep["status"] == "complete" and ep["samples"] == 5
    # published on paths/<episode id> (a key the one rule accepts), not failed on the way
    wait_for(lambda: summary(net, eid) and os.path.exists(os.path.join(net["store"], eid, "recorded.msgpack")))
    assert net["rec"].counters["internal_errors"] == errors0


def test_control_discard_never_finalises(net):
    d = PacedDevice(net, "ctl-discard")
    eid = d.control("start")["episode"]
    d.send(5)
    d.control("discard")
    with pytest.raises(ControlError, match="no episode recording"):
        d.control("stop")
    # the summary is written before the reply; no path, now or later
    assert summary(net, eid)["status"] == "discarded"
    d.send(5)
    assert not os.path.exists(os.path.join(net["store"], eid, "recorded.msgpack"))
    assert net["rec"].done[eid]["status"] == "discarded"


def test_bad_control_requests_get_clear_errors(net):
    s = net["dev"]
    n0 = net["rec"].counters["bad_control"]
    key = Keys().recorder("main", "control")
    cases = [(b"\xffnot msgpack", "not msgpack"), (msgpack.packb({"v": 1, "op": "explode"}), "unknown control op"),
             (msgpack.packb({"v": 1, "op": "start"}), "needs a 'device'"),
             (msgpack.packb({"v": 1, "op": "start", "device": "nobody"}), "unknown device"),
             (msgpack.packb({"v": 1, "op": "start", "device": "bad/key*"}), "must be 1-128 characters"),
             # ids are one safe path segment: '..' cannot reach the store's parent
             (msgpack.packb({"v": 1, "op": "get", "episode": ".."}), "not '.' or '..'"),
             (msgpack.packb({"v": 1, "op": "export", "episode": ".."}), "not '.' or '..'"),
             (msgpack.packb({"v": 1, "op": "get", "episode": "no-such"}), "no episode"),
             (msgpack.packb({"v": 1, "op": "export", "episode": "no-such"}), "no episode"),
             (msgpack.packb({"v": 2, "op": "list"}), "version"), (b"", "not msgpack")]
    codes = ["bad_message", "invalid_field", "invalid_field", "not_found", "invalid_field", "invalid_field",
             "invalid_field", "not_found", "not_found", "unsupported_version", "bad_message"]
    for (payload, msg), code in zip(cases, codes, strict=True):
        replies = list(s.get(key, payload=payload, timeout=5))
        # the network's one error shape, as the repair service sends it: an error message
        assert len(replies) == 1 and replies[0].ok is not None, payload
        err = decode(replies[0].ok.payload.to_bytes(), expect="error")
        assert (err.code, err.service) == (code, "main") and msg in err.message, (payload, err)
    assert net["rec"].counters["bad_control"] - n0 == len(cases)
    assert status(s)["bad_control"] >= len(cases)


# --- exports -------------------------------------------------------------------------------
def test_mcap_and_npy_export(net, e2e):
    from mcap.reader import make_reader
    ep = e2e[1]
    out = control(net["dev"], "export", episode=ep["episode"], format="mcap")["file"]
    assert not os.path.isabs(out)  # relative to the store (issue 23)
    out = os.path.join(net["store"], out)
    topics = {}
    with open(out, "rb") as f:
        reader = make_reader(f)
        for schema, channel, msg in reader.iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            topics.setdefault(channel.topic, []).append(json.loads(msg.data))
    assert len(topics["/pathmod/e2e-walls/sample"]) == 1001
    assert len(topics["/pathmod/e2e-walls/pose"]) == 1001
    pose = topics["/pathmod/e2e-walls/pose"][0]
    assert pose["frame_id"] == "world" and set(pose["pose"]["orientation"]) == set("xyzw")
    ev = [e["event"] for e in topics["/pathmod/e2e-walls/events"]]
    assert ev.count("mark") == 5 and "stop" in ev
    npy = os.path.join(net["store"], control(net["dev"], "export", episode=ep["episode"], format="npy")["file"])
    assert np.load(npy).shape == (1001, 7)
    assert np.load(npy.replace(".npy", ".timestamps.npy")).shape == (1001, 3)


# --- the keyboard, through a pty, as a real `pathmod teleop` process -----------------------
def test_keyboard_teleop_through_a_pty(net):
    master, slave = pty.openpty()
    env = child_env()
    p = subprocess.Popen([sys.executable, "-m", "pathmod.cli", "teleop", "--device", "keyboard", "--scene", "walls",
                          "--device-id", "kbd", "--linger", "0.5", "-e", f"tcp/127.0.0.1:{net['port']}",
                          "--no-multicast-scouting"], stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env=env, cwd=ROOT)
    os.close(slave)
    try:
        wait_for(lambda: "kbd" in net["rec"].streams and net["rec"].streams["kbd"].info, 30)
        os.write(master, b" ")
        for _ in range(20):  # hold w for ~0.5 s, as key repeat does
            os.write(master, b"w")
            time.sleep(0.025)
        os.write(master, b"m")
        time.sleep(0.1)
        os.write(master, b"q")  # quit stops the episode
        out, err = p.communicate(timeout=20)
    finally:
        os.close(master)
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    (ep,) = finished(net, "kbd")
    s = summary(net, ep["episode"])
    assert s["device_kind"] == "keyboard" and s["lost"] == 0 and s["samples"] > 30
    assert len(s["marks"]) == 1
    path = load_path(os.path.join(net["store"], ep["episode"], "recorded.msgpack"), load_scene("walls").space)
    assert path.states[-1, 0] > path.states[0, 0] + 0.2  # it moved along +x
    assert np.allclose(path.states[:, 1:3], 0)


# --- the command line --------------------------------------------------------------------------
def run_cli(*args, timeout=60):
    env = child_env()
    return subprocess.run([sys.executable, "-m", "pathmod.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=ROOT)


def test_recorder_command_line(net):
    z = ["-e", f"tcp/127.0.0.1:{net['port']}", "--no-multicast-scouting"]
    r = run_cli("recorder", "status", *z)
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)
    assert st["type"] == "status" and "latency_p99_ms" in st
    r = run_cli("recorder", "list", *z)
    assert r.returncode == 0 and "episodes" in json.loads(r.stdout)
    r = run_cli("recorder", "stop", "--device", "nobody", *z)
    assert r.returncode == 2 and "pathmod: error: not_found: unknown device 'nobody'" in r.stderr
    r = run_cli("teleop", "--device", "scripted", "--scene", "nowhere", *z)
    assert r.returncode == 2 and "unknown scene 'nowhere'" in r.stderr
    r = run_cli("teleop", "--device", "keyboard", "--scene", "walls", *z)  # stdin is not a terminal
    assert r.returncode == 2 and "needs a terminal" in r.stderr


# --- the hand-off to the repair service ----------------------------------------------------------
def test_repair_errors_are_stored_and_garbage_answers_rejected(net):
    r = RawDevice(net["dev"], "raw-noscene", scene_name="atlantis")  # a scene the repair service lacks
    rec = net["rec"]
    n0 = rec.counters["rejected"]
    for seq in range(5):
        q = np.array(r.q)
        q[0] += 0.1 * seq
        r.put(r.sample(seq, [{"event": "start"}] if seq == 0 else [{"event": "stop"}] if seq == 4 else [], q=q))
    (ep,) = wait_for(lambda: [e for e in episodes_of(net, "raw-noscene") if e.get("repair_error")], 30)
    assert "unknown_scene" in ep["repair_error"] and not ep.get("repaired")
    assert summary(net, ep["episode"])["repair_error"] == ep["repair_error"]
    put = lambda k, b: net["dev"].put(k, b, congestion_control=zenoh.CongestionControl.BLOCK)  # noqa: E731
    put(Keys().repaired(ep["episode"]), b"\x00garbage")
    put(Keys().repaired("no-such-episode"), messages.encode_path_message("x", "walls", {}, np.zeros((2, 7))))
    put(Keys().teleop("raw-noscene", "info"), b"\xffnot an info")
    wait_for(lambda: rec.counters["rejected"] - n0 >= 3)


def test_path_is_republished_until_a_repair_service_answers(tmp_path):
    from services.repair_service import RepairService, RepairServiceSettings
    port = free_port()
    with zenoh.open(loopback_config(port, listen=True, mode="router")) as router, \
            zenoh.open(loopback_config(port)) as s:
        with Recorder(s, RecorderSettings(str(tmp_path), republish_interval=0.5, republish_count=20)) as rec:
            recorder_seen(s)
            teleop(s, make_device("scripted", load_scene("walls"), seed=9, duration=0.5), "late", linger=0.2)
            (ep,) = wait_for(lambda: [e for e in rec.done.values() if e.get("device") == "late"], 20)
            assert ep["status"] == "complete" and not ep.get("repaired")  # nobody repairs yet
            svc = RepairService(RepairServiceSettings(workers=1, log=lambda m: None), s).start()
            try:
                wait_for(lambda: rec.done[ep["episode"]].get("repaired"), 30)
            finally:
                svc.close()
            assert rec.counters["published"] >= 2


def test_a_restarted_device_gets_a_new_episode(net):
    for _ in range(2):  # same device id, sequence restarting at 0, within the same second
        teleop(net["dev"], make_device("scripted", load_scene("walls"), seed=1, duration=0.2), "restarted", linger=0.1, feedback=False)
    eps = finished(net, "restarted", n=2, repaired=False)
    assert len({e["episode"] for e in eps}) == 2 and all(e["samples"] == 201 and e["lost"] == 0 for e in eps)


@pytest.mark.parametrize("each_batch", [True, False])
def test_samples_reach_the_file_after_each_batch_or_at_the_flush_interval(tmp_path, each_batch):
    """With write-each-batch (the default) a sample is in the file as soon as the recorder has
    handled its batch; without, it waits for the flush interval (10 s here), and close() still writes it."""
    port = free_port()
    store = str(tmp_path)
    with zenoh.open(loopback_config(port, listen=True)) as srv, zenoh.open(loopback_config(port)) as dev:
        rec = Recorder(srv, RecorderSettings(store, flush_interval=10.0, write_each_batch=each_batch)).start()
        try:
            recorder_seen(dev)
            r = RawDevice(dev, f"flush-{int(each_batch)}")
            for seq in range(5):
                r.put(r.sample(seq, [{"event": "start"}] if seq == 0 else []))
            wait_for(lambda: sum(e["samples"] for e in rec.status()["episodes_active"]) >= 5)  # handled
            (d,) = [e for e in os.listdir(store) if os.path.isdir(os.path.join(store, e))]
            fn = os.path.join(store, d, "episode.rec")

            def on_disk():
                return sum(1 for k, _ in ef.read_records(fn).records if k == ef.SAMPLE)
            if each_batch:
                # well within the 10 s interval (slack for a loaded machine)
                assert wait_until(lambda: on_disk() == 5, 8.0)
                assert rec.latency_ms(100) < 8000  # measured at the write, not at the 10 s interval
            else:
                # two control round trips through the writer's queue, one after the other: the
                # second is handled in a later batch than the samples', so the write that batch
                # would have done has happened if it was going to; all five are still in memory
                for _ in range(2):
                    control(dev, "list")
                assert on_disk() == 0
                # "stored" counts what is in the file, not what waits in memory (issue 23: a full
                # disk had it count 302,162 samples that never reached the disk)
                assert rec.counters["stored"] == 0
        finally:
            rec.close()
        assert on_disk() == 5 and rec.counters["stored"] == 5


def test_the_writer_visits_only_episodes_with_something_to_write(tmp_path, monkeypatch):
    """The writer's flush loop goes over the episodes with something buffered, not over every
    open one: 1,000 episodes held open by a flood cost its loop a fifth of a core, the time an
    operator's live repair waited for (issue 23). Old code: every open writer asked each pass."""
    port = free_port()
    store = str(tmp_path)
    with zenoh.open(loopback_config(port, listen=True)) as srv, zenoh.open(loopback_config(port)) as dev:
        rec = Recorder(srv, RecorderSettings(store, flush_interval=0.005)).start()
        try:
            recorder_seen(dev)
            devs = [RawDevice(dev, f"held-{i}") for i in range(40)]
            for r in devs:
                r.put(r.sample(0, [{"event": "start"}]))
            wait_for(lambda: sum(e["samples"] for e in rec.status()["episodes_active"]) >= 40)
            wait_for(lambda: rec.counters["stored"] >= 40)  # all on disk: nothing buffered
            asked = []
            real = ef.EpisodeWriter.pending
            monkeypatch.setattr(ef.EpisodeWriter, "pending", property(lambda w: asked.append(w) or real.fget(w)))
            time.sleep(0.3)  # many passes of the writer's loop (it polls every few ms)
            assert len(asked) == 0
            devs[7].put(devs[7].sample(1, []))
            wait_for(lambda: rec.counters["stored"] >= 41)
            assert {w.filename for w in asked} <= {next(e for e in rec.book.writers()
                                                         if e.device == "held-7").writer.filename}
        finally:
            rec.close()
    held7 = [d for d in os.listdir(store) if d.startswith("held-7")]
    recs = ef.read_records(os.path.join(store, held7[0], "episode.rec")).records
    assert sum(1 for k, _ in recs if k == ef.SAMPLE) == 2


def _nice_of_threads(pid):
    """Niceness of each thread of ``pid``, the main thread first."""
    out = []
    for tid in sorted(os.listdir(f"/proc/{pid}/task"), key=lambda t: (int(t) != pid, int(t))):
        with open(f"/proc/{pid}/task/{tid}/stat") as f:
            out.append(int(f.read().rsplit(")", 1)[1].split()[16]))
    return out


@pytest.mark.parametrize("nice", [5, -3])
def test_serve_recorder_runs_at_the_niceness_asked(tmp_path, nice):
    """--nice applies before zenoh starts its threads, so they (and the writer) inherit it; a
    niceness the process may not take (below 0 without root) is reported, not fatal."""
    port = free_port()
    env = child_env()
    with zenoh.open(loopback_config(port, listen=True)) as s:
        p = subprocess.Popen([sys.executable, "-m", "pathmod.cli", "serve", "recorder", "--store", str(tmp_path / "st"),
                              "--nice", str(nice), "-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"],
                             env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert wait_until(lambda: list(s.liveliness().get("pathmod/alive/recorder/main", timeout=1.0)), 60)
            allowed = nice >= 0 or os.geteuid() == 0
            expect = nice if allowed else os.getpriority(os.PRIO_PROCESS, 0)
            threads = _nice_of_threads(p.pid)
            # the main thread and every thread started after it (zenoh's, the writer) run at it
            assert threads[0] == expect and threads.count(expect) >= 3, threads
        finally:
            p.send_signal(2)
            out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert ("cannot run at nice" in err) == (not allowed)


def test_serve_recorder_stops_cleanly_on_a_sigint_the_moment_its_token_appears(tmp_path):
    """The token is declared last in Recorder.start(), so a SIGINT sent as soon as it is seen
    (as the niceness test does) can land inside start() or before the serve loop: it once
    escaped there as a KeyboardInterrupt, skipped Recorder.close() and exited 130 (half of the
    tries did, on a quiet machine). Sent from the liveliness callback itself, three times.
    The recorder's id is this test's own: a recorder of another run on this machine, still
    retrying a router port the kernel has since handed to this test, once connected here and its
    "main" token made the SIGINT land while this one was still importing (CI, 2026-12-25)."""
    for i in range(3):
        port = free_port()
        rid = f"sigint{os.getpid()}x{i}"
        with zenoh.open(loopback_config(port, listen=True)) as s:
            p = subprocess.Popen([sys.executable, "-m", "pathmod.cli", "serve", "recorder", "--store",
                                  str(tmp_path / f"st{i}"), "--no-live-repair", "-e", f"tcp/127.0.0.1:{port}",
                                  "--no-multicast-scouting", "--id", rid], env=child_env(), cwd=ROOT,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            seen = threading.Event()

            def on_token(smp, p=p, seen=seen):
                if not seen.is_set():
                    seen.set()
                    p.send_signal(signal.SIGINT)
            sub = s.liveliness().declare_subscriber(f"pathmod/alive/recorder/{rid}", on_token)
            try:
                assert seen.wait(60), "the recorder's token did not appear"
                out, err = p.communicate(timeout=30)
            finally:
                sub.undeclare()
                if p.poll() is None:
                    p.kill()
                    p.communicate()
        assert p.returncode == 0, (i, p.returncode, err)


def test_teleop_waits_for_a_recorder_or_says_there_is_none(tmp_path):
    port = free_port()
    with zenoh.open(loopback_config(port, listen=True)):
        r = run_cli("teleop", "--device", "scripted", "--scene", "walls", "--duration", "0.2", "--wait-recorder", "1",
                    "-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", timeout=60)
    assert r.returncode == 2 and "no recorder reachable under 'pathmod' within 1 s" in r.stderr


# --- `pathmod serve recorder`'s options ------------------------------------------------------
#: the command's flags that set a RecorderSettings field (argparse dest -> field), and --no-publish
SERVE_FLAGS = {"id": "recorder_id", "flush_interval": "flush_interval", "write_each_batch": "write_each_batch",
               "fsync": "fsync", "spacing": "spacing", "resume_timeout": "resume_timeout", "prefix": "prefix",
               "repair_source": "repair_source", "live_repair": "live_repair", "live_seed": "live_seed"}


def test_the_serve_commands_defaults_are_the_settings_classs(monkeypatch):
    """RecorderSettings is the one place the defaults live: `pathmod serve recorder` with no flags
    runs with them, and a changed default shows up in the command without touching it."""
    import dataclasses
    from pathmod.cli import build_parser

    def parsed(*argv):
        return build_parser(benchmarks=False).parse_args(["serve", "recorder", *argv])
    fields = {f.name: f for f in dataclasses.fields(RecorderSettings)}
    changed = {"recorder_id": "other", "flush_interval": 0.25, "write_each_batch": False, "fsync": True,
               "spacing": "auto-not", "resume_timeout": 7.5, "prefix": "elsewhere", "repair_source": "raw",
               "live_repair": False, "live_seed": 9, "publish": False}
    for name, value in changed.items():
        assert fields[name].default != value
        monkeypatch.setattr(fields[name], "default", value)
    a = parsed()
    assert {f: getattr(a, dest) for dest, f in SERVE_FLAGS.items()} == {k: v for k, v in changed.items() if k != "publish"}
    assert a.no_publish is True
    assert parsed("--no-fsync").fsync is False and parsed("--spacing", "0.1").spacing == "0.1"
    monkeypatch.undo()
    from recorder.cli import settings_from_args
    assert settings_from_args(parsed()) == RecorderSettings(store="recordings")


def test_a_bad_spacing_is_one_line(tmp_path, capsys):
    from pathmod.cli import main
    assert main(["serve", "recorder", "--store", str(tmp_path), "--spacing", "fine"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["pathmod: error: --spacing takes 'auto' or a number, got 'fine'"], err
