"""Issue #12's attacks on an open network (no secure mode), each from its own real zenoh session
on loopback: the recorder must refuse them or make them harmless.

- 3, 4: forged samples (a newer ``run``, sequence numbers ahead of the device, a fake history
  queryable) for a live device: the stream is bound to the device's session, so they are counted
  as ``foreign`` and ignored; the episode completes with every real sample, none forged.
- 6: a flood of 1,000 device ids in one burst: a real operator still records.
- 7 (scene): a device's info naming ``/etc/passwd`` or ``../x``: a clear error, no file opened.
"""

from __future__ import annotations

import json
import os
import threading
import time

import numpy as np
import pytest
import zenoh

from conftest import free_port
from pathmod.scenes import load_scene
from services.net import capture as messages
from recorder.devices import make_device
from recorder.finalize import load_episode
from recorder.service import Recorder, RecorderSettings
from recorder.teleop import DeviceChannel, run_loop, teleop
from _lossy import lossy
from services.net.keys import Keys
from _support import wait_for, wait_until  # noqa: F401
from services.net.zenoh_config import loopback_config

BLOCK = zenoh.CongestionControl.BLOCK



@pytest.fixture
def net(tmp_path, request):
    """A router, the recorder on it, a device's session and an attacker's; ``indirect``
    parametrization passes more RecorderSettings."""
    port = free_port()
    with zenoh.open(loopback_config(port, listen=True, mode="router")) as srv, \
            zenoh.open(loopback_config(port)) as dev, zenoh.open(loopback_config(port)) as evil:
        rec = Recorder(srv, RecorderSettings(str(tmp_path), publish=False, spacing=None,
                                             **getattr(request, "param", {}))).start()
        wait_for(lambda: list(dev.liveliness().get(Keys().alive("main", "recorder"), timeout=1.0)))
        try:
            yield {"rec": rec, "dev": dev, "evil": evil, "store": str(tmp_path)}
        finally:
            rec.close()


def done(rec, device):
    return wait_for(lambda: [e for e in rec.done.values() if e.get("device") == device] or None)[0]


def test_forged_samples_neither_end_the_episode_nor_displace_real_ones(net):
    """Attacks 3 and 4: while a device records, another session puts a sample with ``run`` + 1,
    samples with sequence numbers ahead of the device (with and without a made-up attachment),
    and answers the device's history queries with forged samples. None of it acts."""
    rec, evil = net["rec"], net["evil"]
    name = "victim"
    d = make_device("scripted", load_scene("walls"), seed=3, duration=1.5).open()
    ch = lossy(drop=range(300, 340))(net["dev"], d, name)  # fetched from history
    forged_q = np.full(len(d.scene.start), 0.123)

    def forged(seq, run, events=()):
        return messages.encode_sample(name, seq, time.monotonic_ns(), time.time_ns(), forged_q, 0, list(events), run)

    fake_history = evil.declare_queryable(  # attack 4 through the history: forged samples for any range
        Keys().teleop(name, "history"),
        lambda q: q.reply(q.key_expr, messages.pack({"type": "history", "device": name,
                                                    "samples": [forged(s, ch.run) for s in range(300, 340)]})))
    stop = threading.Event()
    t = threading.Thread(target=run_loop, args=([ch], d.rate_hz, stop, 0.5), daemon=True)
    t.start()
    try:
        wait_for(lambda: rec.counters["stored"] >= 200)
        key = Keys().teleop(name, "state")
        evil.put(key, forged(ch.seq + 1, ch.run + 1), congestion_control=BLOCK)  # attack 3
        ahead = range(ch.seq + 5, ch.seq + 205)  # attack 4
        for i, s in enumerate(ahead):
            evil.put(key, forged(s, ch.run), congestion_control=BLOCK, attachment=None if i % 2 else os.urandom(16))
        evil.put(Keys().teleop(name, "info"), messages.pack({"type": "info", **ch.info, "run": ch.run + 1}),
                 congestion_control=BLOCK)
        t.join(30)
    finally:
        stop.set()
        t.join(5)
        ch.close()
        fake_history.undeclare()
    ep = done(rec, name)
    assert ep["status"] == "complete" and ep["lost"] == 0, ep
    got = load_episode(os.path.join(net["store"], ep["episode"], "episode.rec"))
    qs = np.asarray(got["states"])
    assert list(got["seqs"]) == list(range(ch.seq))
    assert ep["samples"] == ch.seq  # every real sample, the 40 dropped ones from the real history
    assert not np.any(np.all(np.isclose(qs, forged_q), axis=1))  # no forged one
    assert rec.counters["device_restarts"] == 0
    st = rec.status()
    assert st["foreign"] >= 202 and any("victim" in e and "bound" in e for e in st["errors"])


@pytest.mark.parametrize("net", [{"live_repair": False}], indirect=True)  # 1,000 live feeds take 5 s to close
def test_a_flood_of_device_ids_does_not_lock_out_a_real_operator(net):
    """Attack 6: 1,000 tiny samples under different device ids as fast as one session sends
    them: from one session (each a started episode), with a fresh attachment each (no info:
    streams that record nothing), and 1,100 started episodes each under a fresh attachment (no
    liveliness token), which fill the table. Then a real operator records its whole episode: the
    full table ends the silent token-less recordings to make room."""
    rec, evil = net["rec"], net["evil"]
    sc = load_scene("walls")
    info = lambda dev: messages.device_info(dev, "walls", sc.space.describe(), 1000.0, "x", "x", run=1)  # noqa: E731
    t0 = time.monotonic()
    for i in range(1000):
        dev = f"flood-{i}"
        evil.put(Keys().teleop(dev, "state"), messages.encode_sample(
            dev, 0, 0, 0, sc.start, 0, [{"event": "start", "info": info(dev)}], 1), congestion_control=BLOCK)
    burst = time.monotonic() - t0
    for i in range(1000):
        dev = f"flood2-{i}"
        evil.put(Keys().teleop(dev, "state"), messages.encode_sample(dev, 0, 0, 0, sc.start, 0, [], 1),
                 attachment=os.urandom(16), congestion_control=BLOCK)
    for i in range(1100):  # started episodes, each under a fresh token: they fill the table
        dev = f"flood3-{i}"
        evil.put(Keys().teleop(dev, "state"), messages.encode_sample(
            dev, 0, 0, 0, sc.start, 0, [{"event": "start", "info": info(dev)}], 1),
            attachment=os.urandom(16), congestion_control=BLOCK)
    wait_for(lambda: rec.counters["received"] >= 3100, 60)  # every flood sample handled (BLOCK: none dropped)
    assert len(rec.streams) <= 1000
    assert sum(1 for d in rec.streams if d.startswith("flood-")) <= 64  # one session's share
    recording = sum(1 for st in list(rec.streams.values()) if st.episode is not None)
    assert recording >= 900, recording  # the table is full of started episodes
    stats = teleop(net["dev"], make_device("scripted", sc, seed=1, duration=1.0), "real-operator", linger=1.0)
    ep = done(rec, "real-operator")
    assert ep["samples"] == stats["samples"] and ep["lost"] == 0 and ep["status"] == "complete"
    # room was made by ending silent token-less recordings (finalised as interrupted, not discarded)
    assert rec.counters["evicted_episodes"] >= 1
    # (the longest silent go first: the first flood's, from one session, or the third's, whichever
    # the recorder drained sooner: both are started episodes of devices that hold no token)
    ended = wait_for(lambda: [e for e in list(rec.done.values())
                              if e.get("device", "").startswith(("flood-", "flood3-"))] or None)
    assert all(e["status"] == "interrupted" and e["samples"] == 1 for e in ended)  # the finisher wrote them
    print(f"flood of 1000 ids sent in {burst * 1000:.0f} ms; {rec.counters['evicted_episodes']} flood episodes ended")


@pytest.mark.parametrize("net", [{"live_repair": False, "device_expiry": 1.0}], indirect=True)
def test_a_flood_that_declares_tokens_too_gives_way_once_silent(net):
    """Attack 6 with a liveliness token declared for each flooding id: 1,100 started episodes
    fill the table and their tokens stay up. Once they have been silent ``device_expiry`` (1 s
    here, 60 s by default), a full table ends them to make room, and a real operator records its
    whole episode (what it sent before its stream was taken comes from its history)."""
    rec, evil = net["rec"], net["evil"]
    sc = load_scene("walls")
    tokens = [evil.liveliness().declare_token(Keys().alive(f"floodT-{i}", "teleop")) for i in range(1100)]
    try:
        wait_for(lambda: sum(1 for d in list(rec.table.tokens) if d.startswith("floodT-")) >= 1000)
        for i in range(1100):
            dev = f"floodT-{i}"
            info = messages.device_info(dev, "walls", sc.space.describe(), 1000.0, "x", "x", run=1)
            evil.put(Keys().teleop(dev, "state"), messages.encode_sample(
                dev, 0, 0, 0, sc.start, 0, [{"event": "start", "info": info}], 1),
                attachment=os.urandom(16), congestion_control=BLOCK)
        wait_for(lambda: rec.counters["received"] >= 1100)
        assert sum(1 for st in list(rec.streams.values()) if st.episode is not None) >= 990  # full of recordings
        stats = teleop(net["dev"], make_device("scripted", sc, seed=1, duration=2.5), "real-operator", linger=1.5)
        ep = done(rec, "real-operator")
        assert ep["samples"] == stats["samples"] and ep["lost"] == 0 and ep["status"] == "complete"
        assert rec.counters["evicted_episodes"] >= 1
    finally:
        for t in tokens:
            t.undeclare()


@pytest.mark.parametrize("scene", ["/etc/passwd", "../x", "walls/../../etc/passwd"])
def test_a_device_info_naming_a_file_opens_nothing(net, monkeypatch, scene):
    """Attack 7's last part: the scene a device's info names is resolved through the scene
    registry (built-in names and the configured directory): a path is a clear error, never opened."""
    import pathmod.scenes
    opened = []
    real = pathmod.scenes.load_scene
    monkeypatch.setattr(pathmod.scenes, "load_scene", lambda n, *a, **k: (opened.append(n), real(n, *a, **k))[1])
    rec = net["rec"]
    object.__setattr__(rec.s, "spacing", "auto")  # the scene's resolution: the path that loads it
    sc = load_scene("walls")
    info = messages.device_info("bad-scene", scene, sc.space.describe(), 1000.0, "test", "x", run=1)
    key = Keys().teleop("bad-scene", "state")
    for seq in range(5):
        ev = [{"event": "start", "info": info}] if seq == 0 else [{"event": "stop"}] if seq == 4 else []
        net["dev"].put(key, messages.encode_sample("bad-scene", seq, time.monotonic_ns(), time.time_ns(),
                                                   sc.start + 0.01 * seq, 0, ev, 1), congestion_control=BLOCK)
    ep = done(rec, "bad-scene")
    assert ep["samples"] == 5
    wait_for(lambda: any(repr(scene) in e and "invalid scene name" in e for e in rec.errors))
    assert scene not in opened


def test_a_repair_result_is_stored_only_when_it_answers_the_recorders_request(tmp_path):
    """Attack 5: a bare path put on ``repaired/<episode>``, a repair reply with a made-up request
    id and an error reply for the episode change nothing; the real service's answer (its
    request id echoes the nonce of the path the recorder published) is stored."""
    from services.net.protocol import ErrorReply, PathMessage, RepairReply, decode, encode
    from services.repair_service import RepairService, RepairServiceSettings
    port = free_port()
    sc = load_scene("walls")
    with zenoh.open(loopback_config(port, listen=True, mode="router")) as srv, \
            zenoh.open(loopback_config(port)) as dev, zenoh.open(loopback_config(port)) as evil:
        real = []
        tap = evil.declare_subscriber(Keys().repaired_all, lambda s: real.append(s.payload.to_bytes()))
        svc = RepairService(RepairServiceSettings(workers=1, log=lambda s: None), srv).start()
        rec = Recorder(srv, RecorderSettings(str(tmp_path))).start()
        try:
            wait_for(lambda: list(dev.liveliness().get(Keys().alive("main", "recorder"), timeout=1.0)))
            probe = dev.declare_publisher(Keys().paths("probe"))
            wait_for(lambda: probe.matching_status.matching)
            probe.undeclare()
            teleop(dev, make_device("scripted", sc, seed=1, duration=0.3), "to-repair", linger=0.2)
            ep = wait_for(lambda: [e for e in rec.done.values() if e.get("repaired")] or None)[0]
            d = os.path.join(str(tmp_path), ep["episode"])
            before = np.load(os.path.join(d, "repaired.npy"))
            wait_for(lambda: real)
            genuine = decode(real[-1], expect="repair_reply")
            assert isinstance(genuine, RepairReply) and genuine.request_id.startswith(f"auto:{ep['episode']}:")
            two = np.array([sc.start, sc.goal], dtype=float)
            fake_reply = RepairReply(f"auto:{ep['episode']}:{'0' * 64}", genuine.service,
                                     PathMessage(two, ep["episode"], "walls", sc.space.describe()), genuine.summary)
            # the last: the genuine reply's own request id, seen in clear, with a 2-node path, sent
            # after the genuine reply (issue 23: it replaced repaired.npy, 47 nodes became 2)
            reused = RepairReply(genuine.request_id, genuine.service,
                                 PathMessage(two, ep["episode"], "walls", sc.space.describe()), genuine.summary)
            forged = [encode(PathMessage(two, ep["episode"], "walls", sc.space.describe())), encode(fake_reply),
                      encode(ErrorReply("internal", "forged", None, "fake")),
                      encode(ErrorReply("internal", "forged", "auto:x:y", "fake")), encode(reused)]
            for b in forged:
                evil.put(Keys().repaired(ep["episode"]), b, congestion_control=BLOCK)
            wait_for(lambda: rec.counters["unrequested"] >= len(forged))
            handled = threading.Event()  # queued behind every forged put (one identity's jobs run in order)
            assert rec.publisher.finisher.submit("repaired", handled.set) and handled.wait(10)
            assert np.array_equal(np.load(os.path.join(d, "repaired.npy")), before)
            with open(os.path.join(d, "summary.json")) as f:
                s = json.load(f)
            assert s["repaired_nodes"] == len(before) and not s.get("repair_error")
            assert rec.status()["unrequested"] == len(forged) and rec.counters["repaired"] == 1
        finally:
            tap.undeclare()
            rec.close()
            svc.close()


def test_a_forged_answer_sent_before_the_genuine_one_is_flagged_when_it_comes(tmp_path):
    """The limit of an open router: a sniffer of ``paths/<episode>`` computes the recorder's request
    id and answers at once with a 2-node path, before the real service has repaired anything. The
    recorder cannot tell the two apart (nothing on the wire is secret from a sniffer): the first
    is kept, and when the genuine answer comes, different, the episode's summary says the repair
    was contested (``repair_conflict``) and ``conflicting`` counts it; before, the genuine answer
    was dropped as ``unrequested`` and nothing said so. In secure mode only the repair identity
    may publish ``repaired/`` (tests/test_secure.py), so no forged answer arrives first."""
    from services.net.keys import digest
    from services.net.protocol import PathMessage, RepairReply, decode, encode
    from services.repair_service import RepairService, RepairServiceSettings
    port = free_port()
    sc = load_scene("walls")
    two = np.array([sc.start, sc.goal], dtype=float)
    from pathmod.repair import make_settings, repair
    summary = repair(sc, sc.original_path(), make_settings(seed=1, time_budget=2)).summary()  # a real one's shape
    with zenoh.open(loopback_config(port, listen=True, mode="router")) as srv, \
            zenoh.open(loopback_config(port)) as dev, zenoh.open(loopback_config(port)) as evil:
        svc = RepairService(RepairServiceSettings(workers=1, log=lambda s: None), srv).start()
        rec = Recorder(srv, RecorderSettings(str(tmp_path))).start()
        real, forged = [], []
        tap = evil.declare_subscriber(Keys().repaired_all, lambda s: real.append(s.payload.to_bytes()))

        def forge(sample):  # answer every recorded path at once, under the id the recorder will expect
            pid = Keys.chunk(sample.key_expr)
            rid = f"auto:{pid}:{digest(sample.payload.to_bytes()).hex()}"
            evil.put(Keys().repaired(pid), encode(RepairReply(rid, "repair-forged", PathMessage(
                two, pid, "walls", sc.space.describe()), summary)), congestion_control=BLOCK)
            forged.append(rid)
        spy = evil.declare_subscriber(Keys().paths_all, forge)
        try:
            wait_for(lambda: list(dev.liveliness().get(Keys().alive("main", "recorder"), timeout=1.0)))
            for k in (Keys().paths("probe"), Keys().repaired("probe")):
                probe = dev.declare_publisher(k)
                wait_for(lambda: probe.matching_status.matching)
                probe.undeclare()
            teleop(dev, make_device("scripted", sc, seed=1, duration=0.3), "contested", linger=0.2)
            ep = wait_for(lambda: [e for e in rec.done.values() if e.get("device") == "contested"
                                   and e.get("repair_conflict")] or None, 60)[0]
            # the same request, answered twice: the real service's answer came after the forged one
            wait_for(lambda: [b for b in real if (m := decode(b, expect="repair_reply")).request_id == forged[0]
                              and m.service == svc.sid])
            assert rec.counters["conflicting"] == 1 and rec.status()["conflicting"] == 1
            assert forged[0] in ep["repair_conflict"] and "either may be forged" in ep["repair_conflict"]
            # what the limit means: the first answer is the one kept
            assert len(np.load(os.path.join(str(tmp_path), ep["episode"], "repaired.npy"))) == 2
        finally:
            spy.undeclare()
            tap.undeclare()
            rec.close()
            svc.close()


def test_the_client_takes_only_the_asked_services_answer_to_its_request(tmp_path):
    """Attack 5, the client's side: a stranger's queryable on the real service's own key gets
    every request (the client asks all queryables there, QueryTarget.ALL, so it cannot take the
    query away from the service either) and answers first, with a made-up "accepted" 2-node path
    under another service's name, under the right name with another request id, and under
    another name with the request's id. The client ignores and counts all three (``ignored``)
    and returns the real service's repair."""
    from services.client import RepairClient
    from services.net.protocol import PathMessage, RepairReply, decode, encode
    from services.repair_service import RepairService, RepairServiceSettings
    from pathmod.summary import RepairSummary
    port = free_port()
    sc = load_scene("narrow")
    two = np.array([sc.start, sc.goal], dtype=float)
    with zenoh.open(loopback_config(port, listen=True, mode="router")) as router, \
            zenoh.open(loopback_config(port, mode="client")) as rep, \
            zenoh.open(loopback_config(port, mode="client")) as evil, \
            zenoh.open(loopback_config(port, mode="client")) as cli:
        svc = RepairService(RepairServiceSettings(service_id="real", workers=1, log=lambda s: None), rep).start()
        answered = threading.Event()  # the real service starts on a request only once the stranger has answered it
        real_on_query = svc._on_query
        svc._on_query = lambda q, key: (answered.wait(30), real_on_query(q, key))
        asked = []

        def forge(q):
            req = decode(q.payload.to_bytes(), expect="repair_request")
            asked.append(req.request_id)
            fake = lambda rid, sid: RepairReply(rid, sid, PathMessage(two, None, "narrow", sc.space.describe()),  # noqa: E731
                                                RepairSummary.from_plain({**real_summary, "accepted": True}))
            for rid, sid in ((req.request_id, "fake"), ("forged-id", "real"), (req.request_id, "real-2")):
                q.reply(q.key_expr, encode(fake(rid, sid)))
            answered.set()

        stranger = None
        try:
            with RepairClient(cli, discovery_timeout=2.0) as c:
                wait_for(lambda: c.services(refresh=True) == ["real"])
                answered.set()  # a first request, before the stranger: a real summary to forge from
                first = c.repair("narrow", np.linspace(sc.start, sc.goal, 30), timeout=60, seed=1, time_budget=5)
                real_summary = first.summary.to_plain()
                assert c.stats.get("ignored", 0) == 0
                answered.clear()
                # on every key the client may ask the real service on (it names its identity after it)
                stranger = evil.declare_queryable(f"{Keys().repair_at('real')}/**", forge, complete=True)
                # declarations travel in order: once the client sees a token declared after the
                # queryable, the router knows the queryable
                mark = evil.liveliness().declare_token("pathmod/test/stranger")
                wait_for(lambda: list(cli.liveliness().get("pathmod/test/stranger", timeout=1.0)))
                mark.undeclare()
                got = c.repair("narrow", np.linspace(sc.start, sc.goal, 30), timeout=60, seed=2, time_budget=5)
                assert asked == [got.request_id]  # the stranger did receive the request
                assert got.service == "real" and not np.array_equal(got.path.states, two)
                assert c.stats["ignored"] == 3
        finally:
            if stranger is not None:
                stranger.undeclare()
            svc.close()


def test_ids_with_a_trailing_newline_are_refused():
    """``$`` matches before a final newline: with ``match`` "alice\\n" passed check_id (issue 23)."""
    from services.net.keys import KeyExprError, check_id
    from services.net.scene_registry import SceneRegistry
    for bad in ("alice\n", "walls\n", "a\nb"):
        with pytest.raises(KeyExprError):
            check_id(bad)
    assert check_id("alice.arm-1_2") == "alice.arm-1_2"
    with pytest.raises(Exception, match="scene"):
        SceneRegistry(None).get("walls\n")


def test_a_replay_after_the_device_is_forgotten_makes_no_new_episode(tmp_path):
    """A recorded episode's samples put again once the recorder has forgotten the device
    (device_expiry) used to make a second, duplicate complete episode (issue 23)."""
    from _recorder_net import recorder_net
    from test_store_faults import Raw
    with recorder_net(str(tmp_path), live_repair=False, device_expiry=0.5) as net:
        rec, d = net["rec"], Raw(net["dev"], "replayed")
        for _ in range(2):
            for seq in range(5):
                d.put(seq, [{"event": "start"}] if seq == 0 else [{"event": "stop"}] if seq == 4 else [])
            wait_for(lambda: [e for e in rec.done.values() if e.get("device") == "replayed"])
            wait_for(lambda: "replayed" not in rec.streams)  # forgotten
        wait_for(lambda: rec.counters["replayed_starts"] >= 1)
        assert len([e for e in rec.done.values() if e.get("device") == "replayed"]) == 1
        assert not [b for b in rec.status()["episodes_active"] if b["device"] == "replayed"]
