"""The feedback's proxy stream over real zenoh sessions: on the wire beside the raw samples, in
the episode (proxy.npy beside recorded.npy), repaired by default, published on
``.../feedback``; a device that disconnects mid-episode; the wire messages' validation."""

from __future__ import annotations

import math
import os
import threading

import numpy as np
import pytest
import zenoh

from _recorder_net import recorder_seen
from conftest import free_port
from pathmod.feedback import Feedback
from pathmod.path import load_path
from pathmod.scenes import load_scene
from services.net import capture as messages
from recorder.devices import make_device
from benchmarks.feedback import drive
from recorder.finalize import load_episode
from recorder.service import Recorder, RecorderSettings
from recorder.teleop import DeviceChannel, run_loop, teleop
from services.net.keys import Keys
from services.net.zenoh_config import loopback_config
from test_recorder import finished, net, summary, wait_for  # noqa: F401  (net: the module's router, repair service, recorder)


def truth(scene, seed, duration):
    """What the teleop loop computes, in process: (raw states, proxies)."""
    return drive(scene, make_device("scripted", scene, seed=seed, duration=duration))


def test_proxy_stream_end_to_end(net):  # noqa: F811
    scene = load_scene("walls")
    got = []
    sub = net["srv"].declare_subscriber(Keys().teleop("fb-walls", "feedback"), lambda s: got.append(bytes(s.payload)))
    try:
        stats = teleop(net["dev"], make_device("scripted", scene, seed=1, duration=1.0), "fb-walls", linger=0.3)
        raw, proxy = truth(scene, 1, 1.0)
        assert stats["samples"] == len(raw)
        (ep,) = finished(net, "fb-walls")
    finally:
        sub.undeclare()
    d = os.path.join(net["store"], ep["episode"])
    for f in ("recorded.npy", "proxy.npy", "proxy.msgpack", "repaired.msgpack"):
        assert os.path.exists(os.path.join(d, f)), f
    s = summary(net, ep["episode"])
    assert s["proxy"] == "proxy.msgpack" and s["repair_source"] == "proxy.msgpack"
    # both streams, sample by sample, exactly as the loop computed them
    stored = load_episode(os.path.join(d, "episode.rec"))
    assert np.array_equal(stored["states"], raw) and np.array_equal(stored["proxy"], proxy)
    assert not scene.checker().valid_batch(raw).all()  # the hand did touch (not a trivial episode)...
    # ...the proxy path beside the raw one never did: 0 colliding nodes, every edge valid
    p = load_path(os.path.join(d, "proxy.msgpack"), scene.space)
    assert p.metadata["kind"] == "proxy" and len(p) == s["proxy_nodes"] == len(np.load(os.path.join(d, "proxy.npy")))
    checker = scene.checker()
    assert checker.valid_batch(p.states).all() and checker.edges_valid(p.states).all()
    assert np.array_equal(p.states, proxy)  # every sample's proxy (resampling would cut corners)
    assert checker.__class__(scene, scene.resolution / 4).edges_valid(p.states).all()  # the strict re-check too
    # the proxy is what was repaired (the default)
    rep = load_path(os.path.join(d, "repaired.msgpack"), scene.space)
    assert rep.metadata["repaired_from"] == "proxy.msgpack"
    # the feedback on the bus: each message decodes and matches the loop's (DROP may lose some)
    assert len(got) > 0.5 * len(raw)
    seqs = []
    for blob in got:
        m = messages.decode_feedback(blob)
        seqs.append(m["seq"])
        assert m["device"] == "fb-walls" and np.array_equal(m["proxy"], proxy[m["seq"]])
        assert m["margin"] > 0 and (m["distance"] is None or m["distance"] >= 0)
        assert m["gradient"].shape == m["pull"].shape == (6,)
    assert seqs == sorted(seqs) and any(messages.decode_feedback(b)["in_contact"] for b in got)


def test_leader_arm_operator_through_the_recorder(net):  # noqa: F811
    """The scripted operator on the jointed arm (joint-space route) in the live loop: the
    recorder stores both streams exactly as the loop computed them, the proxy path is valid and
    is what was repaired."""
    scene = load_scene("arm_shelf")
    stats = teleop(net["dev"], make_device("scripted", scene, seed=3, duration=1.5), "fb-arm", linger=0.3)
    raw, proxy = truth(scene, 3, 1.5)
    assert stats["samples"] == len(raw) and raw.shape[1] == 4
    (ep,) = finished(net, "fb-arm")
    d = os.path.join(net["store"], ep["episode"])
    stored = load_episode(os.path.join(d, "episode.rec"))
    assert np.array_equal(stored["states"], raw) and np.array_equal(stored["proxy"], proxy)
    checker = scene.checker()
    assert checker.valid_batch(proxy).all() and checker.edges_valid(proxy).all()
    assert summary(net, ep["episode"])["repair_source"] == "proxy.msgpack"


@pytest.fixture
def local():
    """A router and a recorder (no repair service) of the test's own."""
    port = free_port()
    with zenoh.open(loopback_config(port, listen=True, mode="router")), zenoh.open(loopback_config(port)) as srv, \
            zenoh.open(loopback_config(port)) as dev:
        yield srv, dev


def test_feedback_gradient_on_the_bus(local):
    """The distance's gradient rides on ``.../feedback`` (a real session on loopback) exactly as
    the loop computed it: pull's dimension (6 on walls, the joints on the arm), zeros beyond the
    margin, the field's direction within it."""
    srv, dev = local
    for name, seed, dim in (("walls", 1, 6), ("arm_shelf", 3, 4)):
        scene = load_scene(name)
        raw, _ = truth(scene, seed, 1.0)
        fb = Feedback(scene)
        want = [fb.step(q).gradient for q in raw]  # the same inputs, the same results
        got = []
        sub = srv.declare_subscriber(Keys().teleop(f"grad-{name}", "feedback"), lambda s: got.append(bytes(s.payload)))
        try:
            # the subscriber's declaration has reached the device's session (matched, not slept on)
            probe = dev.declare_publisher(Keys().teleop(f"grad-{name}", "feedback"))
            wait_for(lambda: probe.matching_status.matching)
            probe.undeclare()
            teleop(dev, make_device("scripted", scene, seed=seed, duration=1.0), f"grad-{name}", linger=0.2)
        finally:
            sub.undeclare()
        ms = [messages.decode_feedback(b) for b in got]
        assert len(ms) > 0.5 * len(raw)  # DROP may lose a few
        for m in ms:
            assert m["gradient"].dtype == np.float64 and m["gradient"].shape == (dim,)
            assert np.array_equal(m["gradient"], want[m["seq"]])
            if m["distance"] is None:
                assert not m["gradient"].any()  # beyond the margin: no field
        near = [m for m in ms if m["distance"] is not None and m["distance"] > 0]
        assert near and all(np.linalg.norm(m["gradient"]) > 0 for m in near)


def test_raw_repair_source_and_no_feedback(local, tmp_path):
    srv, dev = local
    scene = load_scene("walls")
    with Recorder(srv, RecorderSettings(str(tmp_path), repair_source="raw", publish=False)) as rec:
        recorder_seen(dev)  # its subscribers reach the device's first puts
        teleop(dev, make_device("scripted", scene, seed=2, duration=0.5), "src-raw", linger=0.2)
        teleop(dev, make_device("scripted", scene, seed=2, duration=0.5), "no-fb", linger=0.2, feedback=False)
        eps = wait_for(lambda: {e["device"]: e for e in rec.done.values()} if len(rec.done) == 2 else None)
    assert eps["src-raw"]["repair_source"] == "recorded.msgpack" and eps["src-raw"]["proxy"] == "proxy.msgpack"
    assert eps["no-fb"]["proxy"] is None and eps["no-fb"]["repair_source"] == "recorded.msgpack"
    assert not os.path.exists(os.path.join(str(tmp_path), eps["no-fb"]["episode"], "proxy.npy"))
    assert eps["no-fb"]["samples"] == 501  # without feedback: the planned motion
    with pytest.raises(ValueError, match="repair_source"):
        RecorderSettings(str(tmp_path), repair_source="both")


def test_device_that_disconnects_mid_episode(local, tmp_path):
    """The device vanishes after 600 samples (no stop event, its token gone): the recorder
    finalises the episode as interrupted, and the proxy stream is kept as far as it came."""
    srv, dev = local
    scene = load_scene("walls")
    raw, proxy = truth(scene, 5, 2.0)
    settings = RecorderSettings(str(tmp_path), publish=False, spacing=None, resume_timeout=1.0)
    with Recorder(srv, settings) as rec:
        recorder_seen(dev)  # its subscribers reach the device's first puts
        d = make_device("scripted", scene, seed=5, duration=2.0).open()
        ch = DeviceChannel(dev, d, "vanishing")
        stop = threading.Event()
        run_loop([ch], 1000.0, stop, linger=0.0, on_tick=lambda k: stop.set() if k >= 600 else None)
        ch.close()  # gone: the liveliness token is undeclared, no "stop" was ever sent
        d.close()
        (ep,) = wait_for(lambda: [e for e in rec.done.values() if e.get("device") == "vanishing"], 30)
    assert ep["status"] == "interrupted" and ep["samples"] == 600 and ep["lost"] == 0
    folder = os.path.join(str(tmp_path), ep["episode"])
    rec_states, prox = np.load(os.path.join(folder, "recorded.npy")), np.load(os.path.join(folder, "proxy.npy"))
    assert np.array_equal(rec_states, raw[:600]) and np.array_equal(prox, proxy[:600])
    assert scene.checker().valid_batch(prox).all()


def test_feedback_and_proxy_messages_are_validated():
    scene = load_scene("walls")
    r = Feedback(scene).step(scene.start)
    blob = messages.encode_feedback("dev", 3, 10, r)
    m = messages.decode_feedback(blob)
    assert m["seq"] == 3 and np.array_equal(m["proxy"], r.proxy) and m["distance"] is None  # nothing near the start
    assert np.array_equal(m["gradient"], r.gradient) and m["gradient"].shape == m["pull"].shape
    for bad in (b"\xff", b"", messages.pack({"type": "feedback"}), blob[:-3]):
        with pytest.raises(messages.ProtocolError):
            messages.decode_feedback(bad)
    # the gradient is strict too: pull's dimension, finite, and present (nil when there is none)
    good = messages.unpack(blob)
    for grad, msg in ((messages.encode_array(np.zeros(5)), "dimension 5"),
                      (messages.encode_array(np.full(6, math.inf)), "NaN")):
        with pytest.raises(messages.ProtocolError, match=msg):
            messages.decode_feedback(messages.pack({**good, "gradient": grad}))
    with pytest.raises(messages.ProtocolError):
        messages.decode_feedback(messages.pack({k: v for k, v in good.items() if k != "gradient"}))
    assert messages.decode_feedback(messages.pack({**good, "gradient": None}))["gradient"] is None
    q = scene.start
    s = messages.decode_sample(messages.encode_sample("d", 0, 1, 2, q, proxy=q))
    assert np.array_equal(s["proxy"], q)
    assert "proxy" not in messages.decode_sample(messages.encode_sample("d", 0, 1, 2, q))
    for proxy, msg in ((q[:6], "dimension"), (np.full(7, math.nan), "NaN")):
        with pytest.raises(messages.ProtocolError, match=msg):
            messages.decode_sample(messages.encode_sample("d", 0, 1, 2, q, proxy=proxy))


def test_teleop_has_no_feedback_switch():
    from pathmod.cli import build_parser
    ap = build_parser()
    assert ap.parse_args(["teleop", "--device", "scripted", "--scene", "walls"]).no_feedback is False
    assert ap.parse_args(["teleop", "--device", "scripted", "--scene", "walls", "--no-feedback"]).no_feedback is True
