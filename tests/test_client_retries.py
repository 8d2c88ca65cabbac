"""The repair client under load (issue #12 item 4): a burst of 200 requests on one service is
all served with few retries (the busy reply's wait hint), hints are honoured, backoff without a
hint is jittered and bounded by the deadline, and ``unknown_scene`` is retried on another service."""

from __future__ import annotations

import statistics
import threading
import time

import numpy as np
import pytest
import zenoh

from conftest import free_port
from pathmod.repair import make_settings, repair
from pathmod.scenes import load_scene
from services.admission import WaitLine
from services.client import RemoteError, RepairClient, RequestTimeout, RetryPolicy
from services.net.keys import Keys
from services.net.protocol import ErrorReply, Limits, ProtocolError, decode, encode
from services.repair_service import RepairService, RepairServiceSettings
from services.net.zenoh_config import loopback_config

QUIET = dict(log=lambda m: None)


def wait_services(client, want, timeout=20.0):
    end = time.monotonic() + timeout
    while sorted(client.services(refresh=True)) != sorted(want):
        assert time.monotonic() < end, f"services {want} never appeared"
        time.sleep(0.05)


def test_wait_line_gives_each_turned_away_request_its_turn():
    line = WaitLine(workers=2, first_guess=0.1, expiry=5.0)
    assert [line.turned_away(f"r{i}", now=0.0) for i in range(4)] == pytest.approx([0.05, 0.1, 0.15, 0.2])
    assert line.turned_away("r2", now=1.0) == pytest.approx(0.15)  # coming back keeps its place
    line.admitted("r0")
    assert line.turned_away("r2", now=1.0) == pytest.approx(0.1)  # one fewer ahead
    for _ in range(5):
        line.ran(0.4)
    assert line.turned_away("r3", now=1.0) == pytest.approx(3 * 0.4 / 2)  # measured repairs replace the guess
    assert line.turned_away("new", now=7.0) == pytest.approx(0.4 / 2)  # the others gave up (expired)
    assert len(line) == 1


def test_the_hint_travels_in_the_busy_reply_and_is_checked():
    lim = Limits()
    back = decode(encode(ErrorReply("busy", "full", "r1", "s1", retry_after=0.25)), lim)
    assert back.code == "busy" and back.retry_after == 0.25
    assert decode(encode(ErrorReply("busy", "full", "r1", "s1")), lim).retry_after is None  # optional
    for bad in (-1.0, float("nan"), float("inf"), 1e9):
        with pytest.raises(ProtocolError, match="retry_after"):
            decode(encode(ErrorReply("busy", "full", "r1", "s1", retry_after=bad)), lim)


@pytest.fixture(scope="module")
def valid_path():
    """A path the repair service accepts as it is, so a repair costs little: the load is the point."""
    scene = load_scene("narrow")
    r = repair(scene, scene.original_path(), make_settings(seed=1, time_budget=5))
    assert r.accepted
    return r.path.states


def test_a_burst_of_200_requests_on_one_service_is_all_served_with_few_retries(valid_path):
    port = free_port()
    n = 200
    # one client session stands for 200 clients here: its identity may fill the whole queue
    cfg = RepairServiceSettings(service_id="burst", workers=1, queue_limit=8, identity_queue=8, **QUIET)
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        with RepairService(cfg, ss) as svc, RepairClient(cs, retry=RetryPolicy(seed=1)) as client:
            wait_services(client, ["burst"])
            go, replies, errors, waits = threading.Event(), [], [], []

            def one(i):
                go.wait()
                t0 = time.monotonic()
                try:
                    replies.append(client.repair("narrow", valid_path, {"postprocess": []}, timeout=120, seed=i,
                                                 time_budget=5))
                    waits.append(time.monotonic() - t0)
                except Exception as e:  # noqa: BLE001 (collected and asserted below)
                    errors.append(e)
            threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
            for t in threads:
                t.start()
            go.set()
            for t in threads:
                t.join(180)
            busy = svc.rejected_busy
    assert not errors, errors[:3]
    assert len(replies) == n and all(r.service == "burst" for r in replies)
    retries = client.stats["retries"]
    assert sum(retries.values()) == n
    per_request = sorted(k for k, c in retries.items() for _ in range(c))
    assert busy > 0  # the queue really overflowed
    assert statistics.median(per_request) <= 5, dict(retries)
    assert client.stats["retried"] == sum(per_request) == busy  # every re-send followed a busy reply
    print(f"burst of {n}: busy replies {busy}, retries per request median {statistics.median(per_request)} "
          f"max {per_request[-1]}, wait median {statistics.median(waits):.2f} s max {max(waits):.2f} s")


class FakeService:
    """A queryable that answers every repair with one fixed error, and notes when it was asked."""

    def __init__(self, session, sid, error: ErrorReply):
        self.times = []
        k = Keys()
        self._decls = [session.declare_queryable(f"{k.repair_at(sid)}/*", self._on, complete=True),
                       session.liveliness().declare_token(k.alive(sid))]
        self.error = error

    def _on(self, q):
        self.times.append(time.monotonic())
        q.reply(q.key_expr, encode(self.error))

    def close(self):
        for d in self._decls:
            d.undeclare()


def _times_asked(ss, cs, error: ErrorReply, policy: RetryPolicy, path, timeout: float):
    """When a fake service answering always ``error`` was asked, until the client gave up, and
    the waits the client chose between rounds (what it then slept: never less, on a loaded
    machine sometimes more, so upper bounds are checked on these)."""
    fake = FakeService(ss, error.service, error)
    waits = []
    try:
        with RepairClient(cs, retry=policy) as client:
            wait_services(client, [error.service])
            chosen = client._round_wait
            client._round_wait = lambda *a: waits.append(chosen(*a)) or waits[-1]
            with pytest.raises(RequestTimeout):
                client.repair("narrow", path, timeout=timeout)
    finally:
        fake.close()
    return np.array(fake.times), np.array(waits)


def test_busy_hints_are_honoured_and_without_one_the_backoff_is_jittered(valid_path):
    port = free_port()
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        times, waits = _times_asked(ss, cs, ErrorReply("busy", "full", None, "hinting", retry_after=0.3),
                                    RetryPolicy(seed=2), valid_path, 1.3)
        gaps = np.diff(times)
        # asked again no sooner than the hint said, and each wait chosen within the hint's jitter
        # (the last one is cut short by the deadline)
        assert len(times) >= 3 and all(g >= 0.3 for g in gaps), gaps
        assert len(waits) >= 2 and all(0.0 <= w <= 0.3 * 1.2 for w in waits), waits
        # no hint: exponential backoff with full jitter (random, so only bounded: waits never
        # exceed the cap, and the number of tries stays far below a busy loop's)
        times, waits = _times_asked(ss, cs, ErrorReply("busy", "full", None, "silent"),
                                    RetryPolicy(base=0.02, cap=0.2, seed=3), valid_path, 1.5)
        assert 4 <= len(times) < 60 and len(waits) >= 3 and waits.max() <= 0.2, (len(times), waits)


def test_unknown_scene_is_retried_on_another_service(tmp_path, valid_path):
    """Two services, only one with the scene in its directory: every request is served by it,
    whichever the client picks first; with the scene nowhere, the error is final."""
    narrow = load_scene("narrow")
    (tmp_path / "custom.xml").write_text(narrow.xml)
    port = free_port()
    with zenoh.open(loopback_config(port, listen=True)) as s1, zenoh.open(loopback_config(port)) as s2, \
            zenoh.open(loopback_config(port)) as cs:
        with RepairService(RepairServiceSettings(service_id="has-it", workers=1, scene_dir=str(tmp_path), **QUIET), s1), \
                RepairService(RepairServiceSettings(service_id="lacks-it", workers=1, **QUIET), s2), \
                RepairClient(cs) as client:
            wait_services(client, ["has-it", "lacks-it"])
            served = {client.repair("custom", valid_path, timeout=30, seed=i).service for i in range(4)}
            assert served == {"has-it"}
            assert client.stats["retried"] >= 1  # some went to lacks-it first (requests are spread)
            with pytest.raises(RemoteError, match="unknown_scene"):
                client.repair("nowhere", valid_path, timeout=30)
