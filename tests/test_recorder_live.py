"""The recorder's live repair (recorder.service.live): each episode repaired while it records, the result
written and published at stop with repair_ready_ms; gaps filled first; a device that vanishes;
the hand-over order on the writer's side; off means off."""

from __future__ import annotations

import json
import os
import threading
import time

import numpy as np
import pytest
import zenoh

from _recorder_net import recorder_net
from pathmod.parts import Context
from pathmod.path import load_path
from pathmod.scenes import load_scene
from pathmod.standard_parts import strict_path
from services.net import capture as messages
from recorder.devices import make_device
from recorder.service.live import LiveRepairs
from recorder.service import Recorder, RecorderSettings
from recorder.teleop import DeviceChannel, run_loop, teleop
from _lossy import lossy
from services.net.keys import Keys
from _support import wait_until
from services.net.zenoh_config import loopback_config


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    with recorder_net(str(tmp_path_factory.mktemp("store")), replies=True, recovery_delay=0.01,
                      repair_source="raw") as n:
        yield n


def live_done(net, device, timeout=60):
    def ok():
        eps = [e for e in net["rec"].done.values() if e.get("device") == device]
        return eps if eps and all("live_repair" in e for e in eps) else None
    got = wait_until(ok, timeout, 0.05)
    assert got, f"no live repair for {device}"
    return got


def strict_ok(scene, path, start, goal) -> bool:
    ctx = Context(scene.checker(), np.random.default_rng(0), np.asarray(start), np.asarray(goal))
    return strict_path(path, ctx).accepted


def test_an_episode_is_repaired_while_it_records_and_published_at_stop(net):
    scene = load_scene("walls")
    sent = teleop(net["dev"], make_device("scripted", scene, seed=2, duration=3.0), "live-walls", linger=0.3)["samples"]
    (ep,) = live_done(net, "live-walls")
    d = os.path.join(net["store"], ep["episode"])
    with open(os.path.join(d, "summary.json")) as f:
        on_disk = json.load(f)
    assert on_disk["repair_ready_ms"] > 0 and on_disk["live_repaired"] == "live_repaired.msgpack"
    live = on_disk["live_repair"]
    assert live["accepted"] and live["strict_valid"] and live["stream"] == "raw"
    # finish()'s CPU time, at most its wall time (the rest off a core)
    assert 0 < live["finish_cpu_ms"] <= live["phases_ms"]["finish"] + 0.01
    assert live["nodes_in"] == on_disk["samples"] == sent and live["stretches"] >= 1
    # the live path, re-checked from scratch, runs from the recording's first to its last sample
    rec = load_path(os.path.join(d, "recorded.msgpack"), scene.space)
    path = load_path(os.path.join(d, "live_repaired.msgpack"), scene.space)
    assert np.load(os.path.join(d, "live_repaired.npy")).shape == path.states.shape
    assert path.metadata["repair"] == "streaming" and len(path) < len(rec)
    assert strict_ok(scene, path, rec.states[0], rec.states[-1])
    # published as a repair reply naming the recorder, which does not take it for the service's
    got = wait_until(lambda: [r for r in net["replies"] if ep["episode"].encode() in r], 10)
    m = messages.decode_repaired(got[0])
    assert m.service == "live:main" and m.accepted and np.allclose(m.path.states, path.states)
    assert m.summary.strategy == "streaming" and m.summary.before.nodes == sent and m.summary.after.connects
    assert m.summary.before.colliding_nodes > 0  # the operator clipped the windows; the repair did not
    assert not on_disk.get("repaired") and not os.path.exists(os.path.join(d, "repaired.msgpack"))
    # `pathmod recorder list` shows it
    listed = net["rec"].control._op_list({}, None)["episodes"]
    (row,) = [e for e in listed if e["episode"] == ep["episode"]]
    assert row["repair_ready_ms"] == on_disk["repair_ready_ms"]


def test_samples_lost_on_the_bus_are_fetched_before_the_live_repair_goes_on(net):
    scene = load_scene("hook_rigid")
    loss = lossy(drop=set(range(400, 450)) | {1200, 1201, 2500})
    sent = teleop(net["dev"], make_device("scripted", scene, seed=3, duration=3.0), "live-gaps", linger=0.5,
                  channel=loss)["samples"]
    (ep,) = live_done(net, "live-gaps")
    assert ep["lost"] == 0 and ep["samples"] == sent
    assert ep["live_repair"]["nodes_in"] == sent and ep["live_repair"]["accepted"]


def test_a_device_that_vanishes_mid_episode_still_gets_its_live_repair(net):
    scene = load_scene("walls")
    dev = make_device("scripted", scene, seed=4, duration=3.0).open()
    ch = DeviceChannel(net["dev"], dev, "live-vanish")
    stop = threading.Event()
    t = threading.Thread(target=run_loop, args=([ch], 1000.0, stop, 0.0))
    t.start()
    assert wait_until(lambda: ch.seq > 1500, 20, 0.01)
    stop.set()  # the operator's machine goes away: no stop event, the token disappears
    t.join()
    ch.close()
    (ep,) = live_done(net, "live-vanish", 60)
    assert ep["interrupted"] and ep["status"] == "interrupted"
    assert ep["live_repair"]["nodes_in"] == ep["samples"] and ep["repair_ready_ms"] > 0
    path = load_path(os.path.join(net["store"], ep["episode"], "live_repaired.msgpack"), scene.space)
    assert strict_ok(scene, path, path.states[0], path.states[-1])


def test_the_writer_hands_samples_over_in_sequence_order():
    live = LiveRepairs("raw")
    sent = []
    live._proc, live._put = object(), sent.append  # no worker: look at what would be sent
    missing = {5, 6}
    live.open("e", "walls", 0, {"type": "se3"})
    for seq in (0, 1, 2, 3, 4, 7, 8):  # 5 and 6 are being fetched
        live.add("e", seq, np.full(2, seq), missing.__contains__)
    live.tick(time.monotonic() + 1)
    missing.discard(5)
    live.add("e", 5, np.full(2, 5), missing.__contains__)  # filled from history
    missing.discard(6)
    live.skip("e", 6, 6, missing.__contains__)  # declared lost
    live.add("e", 12, np.full(2, 12), missing.__contains__)  # 9..11 never come (a pause)
    live.add("e", 6, np.full(2, 6), missing.__contains__)  # too late: skipped already
    assert live.close_feed("e")
    fed = np.concatenate([m[2] for m in sent if m[0] == "extend"])[:, 0].tolist()
    assert fed == [0, 1, 2, 3, 4, 5, 7, 8, 12]
    assert [m[0] for m in sent] == ["open", "extend", "extend", "finish"]
    # the proxy stream when the sample carries one, else q
    m = {"q": np.zeros(7), "proxy": np.ones(7)}
    assert LiveRepairs("proxy").state_of(m) is m["proxy"] and LiveRepairs("raw").state_of(m) is m["q"]
    assert LiveRepairs("proxy").state_of({"q": m["q"]}) is m["q"]
    with pytest.raises(ValueError):
        LiveRepairs("both")


def test_off_means_no_worker_and_no_live_fields(tmp_path):
    with recorder_net(str(tmp_path), live_repair=False) as n:  # waits for the recorder's token, no sleep
        rec = n["rec"]
        assert rec.live._proc is None and not rec.live.enabled
        teleop(n["dev"], make_device("scripted", load_scene("walls"), seed=5, duration=0.5), "no-live", linger=0.2)
        (ep,) = wait_until(lambda: [e for e in rec.done.values() if e.get("device") == "no-live"], 20)
        assert "live_repair" not in ep and "repair_ready_ms" not in ep and "live_repaired" not in ep
        assert not os.path.exists(os.path.join(n["store"], ep["episode"], "live_repaired.msgpack"))


def test_the_live_worker_loads_each_scene_once_and_keeps_a_bounded_few(monkeypatch):
    """Episodes of one scene share the worker's loaded scene and checker (loaded per episode, a
    scene cost ~1.6 MB each: 1,000 fake episodes took the worker to 1.8 GB, issue 23), and each
    result is what a repairer of its own gives, check count included, though their feeds
    interleave. Scenes beyond ``SCENE_CACHE`` push out the least recently used."""
    import io
    import pickle

    import pathmod.scenes
    from pathmod.streaming import StreamingRepairer, StreamingSettings
    from recorder.service import live
    loads = []
    real_load = pathmod.scenes.load_scene
    monkeypatch.setattr(pathmod.scenes, "load_scene", lambda name, **kw: loads.append(name) or real_load(name, **kw))
    monkeypatch.setattr(live, "SCENE_CACHE", 2, raising=False)
    sc = real_load("walls")
    rng = np.random.default_rng(3)
    base = sc.original_path().states[:500]
    paths = {f"e{i}": base + rng.normal(0, 0.02, base.shape) * [1, 1, 1, 0, 0, 0, 0] for i in range(3)}
    msgs = [("open", eid, "walls", 7) for eid in paths]
    for k in range(0, len(base), 20):  # the four feeds interleaved, as episodes recorded at once
        msgs += [("extend", eid, p[k:k + 20]) for eid, p in paths.items()]
    msgs += [("finish", eid, 0) for eid in paths]
    msgs += [("open", f"o-{i}", name, 7) for i, name in enumerate(("narrow", "walls", "hook_rigid", "walls", "narrow"))]
    msgs.append(("quit",))
    inp, out = io.BytesIO(b"".join(pickle.dumps(m) for m in msgs)), io.BytesIO()
    live.worker(inp, out)
    out.seek(0)
    got = {}
    while True:
        try:
            kind, eid, res = pickle.load(out)
        except EOFError:
            break
        if kind == "result":
            got[eid] = res
    # walls once for three episodes and again after (kept: used last); hook_rigid pushes narrow out
    assert loads == ["walls", "narrow", "hook_rigid", "narrow"], loads
    for eid, p in paths.items():
        alone = StreamingRepairer(real_load("walls"), StreamingSettings(seed=7))
        for k in range(0, len(p), 20):
            alone.extend(p[k:k + 20])
        want = alone.finish()
        assert np.allclose(got[eid]["states"], want.path.states), eid
        # the checks its own feed made, though the checker served two other feeds between them
        assert got[eid]["repair_summary"]["checks"] == want.checks > 0, eid
        timeless = lambda m: {k: v for k, v in m.items() if k not in ("stream_seconds", "finish_seconds", "stretches")}  # noqa: E731
        assert timeless(got[eid]["summary"]) == timeless(want.summary()), eid
        assert [{k: v for k, v in st.items() if k != "seconds"} for st in got[eid]["summary"]["stretches"]] == \
            [{k: v for k, v in st.items() if k != "seconds"} for st in want.summary()["stretches"]], eid
