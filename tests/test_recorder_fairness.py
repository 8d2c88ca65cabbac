"""Fair under load (issue 23): one identity's backlog of episodes does not hold up another's, a
stop under a backlog is prompt and loses nothing, and the live worker dies with its recorder.

(About 400 lines: the fairness cases share the episode and footer helpers of one recorder.)"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from _recorder_net import recorder_net
from conftest import ROOT, child_env
from recorder.service.fair import FairPool
from services.net.procs import wait_until
from test_store_faults import Raw, wait_for


def test_fair_pool_takes_identities_in_turn():
    gate, order = threading.Event(), []
    pool = FairPool(1, "t")
    pool.submit("a", gate.wait)  # holds the one worker while the queues fill
    for i in range(20):
        pool.submit("a", order.append, f"a{i}")
    pool.submit("b", order.append, "b0")
    pool.submit("b", order.append, "b1")
    gate.set()
    assert wait_until(lambda: len(order) == 22, 10)
    # b's first goes before a's next (a just had the worker), then they alternate until b is done
    assert order[:4] == ["b0", "a0", "b1", "a1"] and order[4:] == [f"a{i}" for i in range(2, 20)]
    pool.shutdown()
    capped = FairPool(1, "c", max_queued=2)
    g2 = threading.Event()
    assert capped.submit("x", g2.wait) and wait_until(lambda: capped.running == 1, 10)
    assert capped.submit("x", g2.wait) and capped.submit("x", g2.wait)
    assert not capped.submit("x", g2.wait) and capped.submit("y", g2.wait)  # a cap per identity
    g2.set()
    capped.shutdown(cancel=False)


def _episodes(dev, n, start_seq=0):
    seq = start_seq
    for _ in range(n):
        dev.put(seq, [{"event": "start"}])
        dev.put(seq + 1, [{"event": "stop"}])
        seq += 2
    return seq


def _footers(store, device):
    """Episode files of ``device`` that end in a footer (the writer queues them for the finisher then)."""
    from recorder import episode_file as ef
    n = 0
    for e in os.listdir(store):
        f = os.path.join(store, e, "episode.rec")
        if e.startswith(device + "-") and os.path.isfile(f):
            recs = ef.read_records(f).records
            n += bool(recs) and recs[-1][0] == ef.FOOTER
    return n


def test_another_identitys_backlog_does_not_delay_an_episode(tmp_path):
    """30 short episodes of one device session queue for the finisher, then another session's
    one: it is finalised among the first few, not after the backlog (a single FIFO finisher
    finalised it 19 min after its stop)."""
    with recorder_net(str(tmp_path / "s"), live_repair=False) as net:
        rec = net["rec"]
        gate, order = threading.Event(), []
        orig = rec.publisher._finalise

        def slow(d, brief):  # every finisher thread waits until the whole backlog is queued
            gate.wait(30)
            orig(d, brief)
            order.append(brief.get("device"))
        rec.publisher._finalise = slow
        flood, legit = Raw(net["dev"], "flood"), Raw(net["dev"], "legit")
        _episodes(flood, 30)
        _episodes(legit, 1)
        wait_for(lambda: rec.counters["received"] >= 62)
        wait_for(lambda: _footers(net["store"], "legit") == 1)  # its stop handled: queued behind the flood's
        time.sleep(0.2)
        gate.set()
        wait_for(lambda: order.count("flood") + order.count("legit") == 31, 60)
        # in completion order: the two held by the gate, the one taken before it in turn, and one
        # or two more the other thread finished while it ran; FIFO put it last (index 30)
        assert order.index("legit") <= 5, order


def test_another_identitys_tiny_episodes_skip_the_live_worker_and_wait_for_an_operators_live_result(
        tmp_path, monkeypatch):
    """An operator's live repair is out (its result held back here) when another session sends
    10 two-sample episodes: none of them reaches the live worker (their summaries say skipped),
    and none is finalised before the operator's live result is published: the finishers yield
    to it (they shared the cores with the worker's finish: 2-3x repair_ready_ms, issue 23)."""
    from recorder.service import publishing
    monkeypatch.setattr(publishing, "LIVE_YIELD_S", 60.0)  # the yield's bound is not what is tested
    with recorder_net(str(tmp_path / "s")) as net:
        rec, pub = net["rec"], net["rec"].publisher
        gate, order = threading.Event(), []
        result, finalise, publish = rec.live.result, pub._finalise, pub._publish_live_result

        def held(eid):
            if eid.startswith("legit-"):
                gate.wait(30)
            return result(eid)

        def finalised(d, brief):
            finalise(d, brief)
            order.append(("finalised", brief["device"]))

        def published(d, pid, scene, stamps):
            publish(d, pid, scene, stamps)
            order.append(("live", pid.split("-")[0]))
        rec.live.result, pub._finalise, pub._publish_live_result = held, finalised, published
        legit, flood = Raw(net["dev"], "legit"), Raw(net["dev"], "flood")
        legit.put(0, [{"event": "start"}])
        for seq in range(1, 40):
            legit.put(seq)
        legit.put(40, [{"event": "stop"}])
        wait_for(lambda: _footers(net["store"], "legit") == 1)  # its feed closed: its live result is out
        _episodes(flood, 10)
        wait_for(lambda: _footers(net["store"], "flood") == 10)
        time.sleep(0.5)  # (without the yield the finishers take the flood meanwhile)
        gate.set()
        wait_for(lambda: [k for k, _ in order].count("finalised") == 11 and ("live", "legit") in order, 60)
        assert order[0] == ("live", "legit") and len(order) == 12, order
        flood_done = [e for e in rec.done.values() if e["device"] == "flood"]
        assert len(flood_done) == 10 and all("skipped" in e["live_repair"] and "repair_ready_ms" not in e
                                             for e in flood_done), flood_done[:1]
        assert rec.live.opened == 1  # the operator's repairer only
        lone = Raw(net["dev"], "lone")  # one sample, held open past LIVE_MIN_S: nothing to repair yet
        lone.put(0, [{"event": "start"}])
        wait_for(lambda: any(e["device"] == "lone" for e in rec.book.active_briefs()))
        time.sleep(0.4)
        assert rec.live.opened == 1
        legit_done = next(e for e in rec.done.values() if e["device"] == "legit")
        assert legit_done["live_repair"]["nodes_in"] == 41 and legit_done["repair_ready_ms"] > 0


def test_a_stop_under_a_backlog_is_prompt_and_the_backlog_is_finished_at_the_next_start(tmp_path):
    store = str(tmp_path / "s")
    with recorder_net(store, live_repair=False) as net:
        rec = net["rec"]
        gate, finished = threading.Event(), []
        orig = rec.publisher._finalise

        def slow(d, brief):
            gate.wait(30)
            orig(d, brief)
            finished.append(brief["episode"])
        rec.publisher._finalise = slow
        flood = Raw(net["dev"], "backlog")
        _episodes(flood, 20)
        wait_for(lambda: rec.counters["received"] >= 40)
        wait_for(lambda: len(os.listdir(store)) >= 20)
        time.sleep(0.3)
        closer = threading.Thread(target=rec.close)
        closer.start()
        time.sleep(0.3)
        gate.set()  # the running finalisings end; the queued ones are left for the next start
        closer.join(30)
        assert not closer.is_alive()
        assert len(finished) < 20, len(finished)
    with recorder_net(store, live_repair=False) as net:
        rec = net["rec"]
        wait_for(lambda: len([e for e in rec.done.values() if e.get("status") == "complete"]) == 20, 60)
        assert all(e["samples"] == 2 for e in rec.done.values())


def test_the_live_worker_exits_when_its_recorder_is_killed(tmp_path):
    """A live worker whose recorder got SIGKILL exits even while something still holds its pipe
    (a busy worker never reads the pipe's end): it watches its parent."""
    code = (
        "import os, subprocess, sys, time\n"
        "r, w = os.pipe()\n"
        # a bystander keeps the pipe's write end open, as a busy worker's unread pipe would be
        "keep = subprocess.Popen(['sleep', '120'], pass_fds=[w])\n"
        "p = subprocess.Popen([sys.executable, '-m', 'recorder.service.live'], stdin=r, stdout=subprocess.PIPE)\n"
        "import pickle; assert pickle.load(p.stdout)[0] == 'ready'\n"  # up, and waiting for work
        "print(p.pid, keep.pid, flush=True)\n"
        "time.sleep(120)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                              env=child_env())
    worker, keeper = map(int, parent.stdout.readline().split())
    try:
        assert os.path.exists(f"/proc/{worker}")
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)

        def gone():
            try:
                with open(f"/proc/{worker}/stat") as f:
                    return f.read().split()[2] == "Z"  # a zombie: exited, not reaped yet
            except FileNotFoundError:
                return True
        assert wait_until(gone, 15), "the live worker outlived its recorder"
    finally:
        for pid in (worker, keeper):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_history_queries_are_rate_limited_and_bounded():
    """A flood of history queries gets ``busy`` beyond the device's rate (400 viewer queries made a
    device send 2 GB in 20 s, issue 23), and one query returns at most MAX_HISTORY_QUERY samples."""
    import zenoh
    from conftest import free_port
    from pathmod.scenes import load_scene
    from services.net import capture as messages
    from recorder.devices import make_device
    from recorder.teleop import MAX_HISTORY_QUERY, DeviceChannel
    from services.net.keys import Keys
    from services.net.zenoh_config import loopback_config
    port = free_port()
    with zenoh.open(loopback_config(port, listen=True, mode="router")), \
            zenoh.open(loopback_config(port, mode="client")) as a, zenoh.open(loopback_config(port, mode="client")) as b:
        dev = make_device("scripted", load_scene("walls"), seed=1, duration=1.0)
        ch = DeviceChannel(a, dev, "hist", feedback=False)
        try:
            for seq in range(60_000):
                ch._history.append((seq, messages.pack({"seq": seq})))
            key = Keys().teleop("hist", "history")
            assert wait_until(lambda: list(b.get(f"{key}?from=0;to=0", timeout=2.0)), 20)

            def ask(sel, done=None):
                got = {"samples": 0, "busy": 0}

                def on_reply(r):
                    m = messages.unpack(r.ok.payload.to_bytes(), "reply", messages.MAX_PATH_BYTES)
                    if m.get("type") == "history":
                        got["samples"] += len(m["samples"])
                    elif m.get("code") == "busy":
                        got["busy"] += 1
                ended = threading.Event()
                b.get(sel, zenoh.handlers.Callback(on_reply, lambda: (ended.set(), done is not None and done.append(1))),
                      timeout=10.0, consolidation=zenoh.ConsolidationMode.NONE)
                return got, ended
            wide, ended = ask(f"{key}?from=0;to=59999")
            assert ended.wait(30) and wide["samples"] == MAX_HISTORY_QUERY
            # all 100 out at once: asked one after another, each waiting for its answer, on a
            # loaded machine they came slower than the bucket refills (20 a second) and none was busy
            done: list = []
            t0 = time.monotonic()
            results = [ask(f"{key}?from=5;to=9", done)[0] for _ in range(100)]
            assert wait_until(lambda: len(done) == 100, 60)
            elapsed = time.monotonic() - t0
            served = sum(r["samples"] == 5 for r in results)
            # a burst of 40, then 20 a second for as long as the 100 took to arrive
            assert served + sum(r["busy"] for r in results) == 100, results
            assert served <= 40 + 20 * elapsed + 1 and sum(r["busy"] for r in results) >= 1, (served, elapsed)
        finally:
            ch.close()
            dev.close()


def test_one_user_holds_at_most_its_share_of_devices_and_idle_episodes_end(tmp_path):
    """Under a `pathmod secure` router (identity "owner") one user's ids beyond 64 are refused, so
    another user still records (1,000 alice.* tokens locked bob out: issue 23); an episode whose
    device falls silent is ended (interrupted, stored) after episode_idle_expiry."""
    with recorder_net(str(tmp_path), live_repair=False, identity="owner", episode_idle_expiry=1.0) as net:
        rec = net["rec"]
        flood = [Raw(net["dev"], f"alice.d{i}") for i in range(100)]
        for d in flood:
            d.put(0, [{"event": "start"}])
        wait_for(lambda: rec.counters["rejected"] >= 36)
        assert len([s for s in rec.streams if s.startswith("alice.")]) == 64
        bob = Raw(net["dev"], "bob.arm")
        for seq in range(50):
            bob.put(seq, [{"event": "start"}] if seq == 0 else [{"event": "stop"}] if seq == 49 else [])
        (ep,) = wait_for(lambda: [e for e in rec.done.values() if e.get("device") == "bob.arm"])
        assert ep["samples"] == 50 and ep["status"] == "complete"
        # alice's started episodes get nothing more: ended as interrupted once idle, all stored
        wait_for(lambda: len([e for e in rec.done.values() if e.get("device", "").startswith("alice.")]) == 64, 30)
        assert all(e["status"] == "interrupted" and e["samples"] == 1
                   for e in rec.done.values() if e["device"].startswith("alice."))
        assert rec.counters["idle_episodes_ended"] == 64


def test_an_episode_started_before_any_sample_is_not_idle_at_once(tmp_path):
    """The idle clock starts with the episode: a control start for a device heard only by its
    info (no sample yet) was ended as idle on the next second's tick (seen in CI under load:
    the stop then said "has no episode recording")."""
    from recorder.client import control
    from test_recorder import PacedDevice
    with recorder_net(str(tmp_path), live_repair=False, episode_idle_expiry=3.0) as net:
        d = PacedDevice(net, "slow-start")
        eid = control(d.s, "start", device=d.name)["episode"]
        time.sleep(1.5)  # past the 1 s expiry tick, within the 3 s idle limit
        d.send(5)
        control(d.s, "stop", device=d.name)
        ep = wait_for(lambda: net["rec"].done.get(eid))
        assert ep["status"] == "complete" and ep["samples"] == 5, ep
        assert net["rec"].counters["idle_episodes_ended"] == 0


def test_an_episode_finished_while_still_listed_as_finalising_reads_as_done(tmp_path):
    """The finisher files an episode under done before it leaves finalising: in that moment
    `get` answered with the finalising brief (no dir, no states: seen in CI) and `list` showed
    the episode twice. Both now take the finished summary."""
    from types import SimpleNamespace
    from recorder.service.control import Control
    eid = "dev-1"
    (tmp_path / eid).mkdir()
    done = {eid: {"episode": eid, "device": "dev", "status": "complete", "samples": 3}}
    book = SimpleNamespace(active_briefs=lambda: [{"episode": eid, "device": "dev", "status": "finalizing"},
                                                  {"episode": "dev-2", "device": "dev", "status": "recording"}])
    c = Control(SimpleNamespace(store=str(tmp_path), recorder_id="r", identity="open"), None, {}, book,
                SimpleNamespace(done=done), None, None)
    try:
        got = c._op_get({"episode": eid}, None)
        assert got["dir"] == eid and got["episode"]["status"] == "complete"
        assert c._op_get({"episode": "dev-2"}, None)["episode"]["status"] == "recording"
        listed = [(e["episode"], e["status"]) for e in c._op_list({}, None)["episodes"]]
        assert sorted(listed) == [(eid, "complete"), ("dev-2", "recording")]
    finally:
        c.close()


class _SlowIntake:
    """The recorder's real sample subscriber, read ``dt`` seconds per sample of ``device``: a
    writer held up (as another session's 200 short episodes held it, issue 23), with the
    device's samples waiting in zenoh's queue while its info and token come through at once."""

    def __init__(self, sub, device: str, dt: float):
        self.sub, self.device, self.dt = sub, device, dt

    def try_recv(self):
        s = self.sub.try_recv()
        if s is not None and self.device in str(s.key_expr):
            time.sleep(self.dt)
        return s


def test_a_tail_still_in_the_recorders_queue_is_not_declared_lost(tmp_path, monkeypatch):
    """A device ends while the recorder's writer is ~2 s behind on its samples: its closing info
    (last sequence number) and token loss overtake the samples waiting in zenoh's queue, and its
    history is gone by the time the writer reads them. Before, the info opened a gap of samples
    the recorder held unread, the history query found no device, the gap was declared lost and
    the samples (the stop among them) were dropped as duplicates when read: ~400 lost, the episode
    open until its idle expiry. Now a gap is asked for only once the queue was empty since."""
    from pathmod.scenes import load_scene
    from recorder.devices import make_device
    from recorder.service import Recorder
    from recorder.teleop import teleop
    name = "slowq"
    orig_run = Recorder._run

    def slowed(self):  # the writer thread reads through the slowed subscriber from its first sample
        self._state_sub = _SlowIntake(self._state_sub, name, 0.003)
        orig_run(self)
    monkeypatch.setattr(Recorder, "_run", slowed)
    with recorder_net(str(tmp_path / "s"), live_repair=False, spacing=None) as net:
        rec = net["rec"]
        stats = teleop(net["dev"], make_device("scripted", load_scene("walls"), seed=1, duration=1.0), name,
                       linger=0.3, feedback=False)
        # the device has gone (token and history) while most of its samples wait unread
        assert rec.counters["received"] < stats["samples"], "the writer was not behind the device"
        ep = wait_for(lambda: next((e for e in list(rec.done.values()) if e.get("device") == name), None), 20)
        assert ep["status"] == "complete" and ep["samples"] == stats["samples"] == 1001 and ep["lost"] == 0, ep
        assert rec.counters["duplicates"] == 0 and rec.counters["lost"] == 0


def test_one_identity_has_at_most_its_bound_of_live_repairers_at_once():
    """Five episodes of identity ``a`` (bound 3) and one of ``b``, each worth a repairer, in a
    real worker: three of ``a``'s and ``b``'s get one, the other two of ``a`` are skipped with
    the reason (the repair service repairs them), and once ``a``'s results are back its next
    episode gets a repairer again (before the bound a flood's every episode took one)."""
    import numpy as np
    from pathmod.scenes import load_scene
    from recorder.service.live import LIVE_MIN, LiveRepairs
    sc = load_scene("walls")
    states = np.linspace(sc.start, sc.start, LIVE_MIN + 4)  # at rest: repaired fast, valid
    live = LiveRepairs("raw", per_identity=3, timeout=120).start()
    try:
        def episode(eid, who):
            live.open(eid, "walls", 0, sc.space.describe(), who)
            for seq, q in enumerate(states):
                live.add(eid, seq, q, lambda s: False)
        for i in range(5):
            episode(f"a{i}", "session:a")
        episode("b0", "session:b")
        live.tick(time.monotonic())
        assert live.opened == 4 and live.live_of == {"session:a": 3, "session:b": 1}
        assert sorted(live.skipped) == ["a3", "a4"] and "live_per_identity" in live.skipped["a3"]
        assert not live.close_feed("a3")  # skipped: no result to wait for
        assert live.result("a3") is None
        for eid in ("a0", "a1", "a2", "b0"):
            assert live.close_feed(eid)
            r = live.result(eid)
            assert "error" not in r and len(r["states"]) >= 2, r
        assert live.live_of == {}
        episode("a5", "session:a")
        live.tick(time.monotonic())
        assert live.opened == 5 and "a5" not in live.skipped
        with pytest.raises(ValueError):
            LiveRepairs("raw", per_identity=0)
    finally:
        live.close()
