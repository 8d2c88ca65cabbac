"""The repair service over real zenoh sessions on loopback (multicast off, free ports).

(About 630 lines: the tests share one module-scoped router and service, seconds to start.)
"""

import os
import signal
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from conftest import ROOT, child_env, free_port, run_cli
from pathmod.codec import encode_array
from pathmod.repair import make_settings, repair
from pathmod.scenes import load_scene
from services.client import NoServiceError, RemoteError, RepairClient, publish_path, request_from_settings
from services.net.keys import Keys
from _support import wait_until
from services.net.protocol import ErrorReply, Limits, PathMessage, RepairReply, decode, encode
from services.repair_service import RepairService, RepairServiceSettings, main
from services.router import run_router
from services.net.zenoh_config import loopback_config, make_config

PLUGINS = ("service_plugins",)  # tests/ is on sys.path (conftest), for pytest and python -m pytest alike
QUIET = dict(log=lambda m: None)


class Net:
    pass


@pytest.fixture(scope="module")
def narrow():
    return load_scene("narrow")


@pytest.fixture(scope="module")
def net(tmp_path_factory, narrow):
    """One service (1 worker, a scene directory, test plugins) and a client session."""
    scene_dir = tmp_path_factory.mktemp("scenes")
    (scene_dir / "custom.xml").write_text(narrow.xml)
    secret = tmp_path_factory.mktemp("secret") / "secret.xml"
    secret.write_text(narrow.xml)
    os.symlink(secret, scene_dir / "escape.xml")  # a link out of the directory must not resolve
    port = free_port()
    cfg = RepairServiceSettings(service_id="t-main", workers=1, scene_dir=str(scene_dir), plugins=PLUGINS,
                              limits=Limits(max_nodes=5000, max_bytes=1 << 20), default_time_budget=5.0,
                              max_time_budget=10.0, **QUIET)
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        svc = RepairService(cfg, ss).start()
        wait_alive(cs, "t-main")
        client = RepairClient(cs)
        n = Net()
        n.port, n.svc, n.client, n.session, n.keys, n.service_session = port, svc, client, cs, Keys(), ss
        try:
            yield n
        finally:
            client.close()
            svc.close()


def wait_alive(session, sid, timeout=20.0):
    """Until ``session`` has heard of service ``sid`` (its token is declared after its queryables,
    so a query sent after this reaches them: declarations travel asynchronously)."""
    with RepairClient(session, discovery_timeout=0.5) as c:
        end = time.monotonic() + timeout
        while sid not in c.services(refresh=True):
            assert time.monotonic() < end, f"service {sid} never appeared"
            time.sleep(0.05)


def wait_matching(session, key, timeout=20.0):
    """Until a put on ``key`` from ``session`` would reach a subscriber (zenoh's matching status:
    the routes are known), instead of sleeping and hoping they are."""
    pub = session.declare_publisher(key)
    try:
        end = time.monotonic() + timeout
        while not pub.matching_status.matching:
            assert time.monotonic() < end, f"no subscriber for {key} appeared"
            time.sleep(0.01)
    finally:
        pub.undeclare()


def raw_get(session, key, payload, timeout=15.0):
    """One query, the decoded reply (or None when nothing answered)."""
    for r in session.get(key, payload=payload, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
        return decode(r.ok.payload.to_bytes(), Limits(max_bytes=1 << 24))
    return None


def good(net, narrow, seed=1):
    """A small real repair; the service must still answer it after any bad input."""
    r = net.client.repair("narrow", narrow.original_path(), make_settings(seed=seed, time_budget=5), timeout=20)
    assert isinstance(r, RepairReply) and r.service == "t-main"
    return r


def request_map(narrow, **over):
    req = request_from_settings("narrow", narrow.original_path(), make_settings(seed=1, time_budget=5),
                                request_id=over.pop("request_id", "bad-1"))
    m = msgpack.unpackb(encode(req), raw=False)
    m.update(over)
    return m


# --- the happy path ----------------------------------------------------------------------
def test_service_repair_equals_local_repair(net, narrow):
    settings = make_settings(seed=7)
    local = repair(narrow, narrow.original_path(), settings)
    r = net.client.repair("narrow", narrow.original_path(), settings, timeout=30)
    assert np.array_equal(r.path.states, local.path.states)
    assert r.accepted == local.accepted
    assert r.summary.before == local.before and r.summary.after == local.after
    ls = local.summary()
    assert (r.summary.strategy, r.summary.checks, r.summary.strict_valid) == (ls.strategy, ls.checks, ls.strict_valid)
    assert [a["strategy"] for a in r.summary.attempts] == list(settings.strategies)
    assert r.path.space == narrow.space.describe() and r.path.metadata["service"] == "t-main"
    t = r.timings  # stamped in the service (receipt, dispatch) and in the worker (the reply)
    assert t["repair"] > 0 and t["queued"] >= 0 and t["service"] >= t["queued"] + t["repair"]


def test_shared_key_reaches_one_service(net, narrow):
    req = request_from_settings("narrow", narrow.original_path(), make_settings(seed=2, time_budget=5))
    r = raw_get(net.session, net.keys.repair, encode(req))
    assert isinstance(r, RepairReply) and r.request_id == req.request_id


def test_liveliness_and_status(net, narrow):
    assert "t-main" in net.client.services(refresh=True)
    good(net, narrow)
    (s,) = [s for s in net.client.status() if s.service == "t-main"]
    assert s.workers == 1 and s.state == "running" and s.queue_limit == 16
    assert s.served >= 1 and s.median_latency > 0
    assert {"narrow", "walls", "custom"} <= set(s.scenes) and "escape" not in s.scenes


def test_scene_directory_scene_is_served(net, narrow):
    r = net.client.repair("custom", narrow.original_path(), make_settings(seed=1, time_budget=5), timeout=20)
    assert r.path.scene == "custom"


def test_ompl_app_scene_from_scene_directory(tmp_path, shared_dir):
    import shutil
    src = os.path.join(shared_dir, "scenes", "ompl_app")
    for f in ("Easy.cfg", "Easy.path", "Easy_env.dae", "Easy_robot.dae"):
        shutil.copy(os.path.join(src, f), tmp_path / f)
    scene = load_scene(str(tmp_path / "Easy.cfg"))
    port = free_port()
    # no time budget on either side: a budget that cuts in on a loaded machine would make the two
    # paths differ for no fault of the service (the service's default is only a safety net here)
    cfg = RepairServiceSettings(service_id="t-mesh", workers=1, scene_dir=str(tmp_path), default_time_budget=120,
                              **QUIET)
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        with RepairService(cfg, ss), RepairClient(cs) as client:
            wait_alive(cs, "t-mesh")
            assert "Easy" in client.status()[0].scenes
            settings = make_settings(seed=1)
            r = client.repair("Easy", scene.original_path(), settings, timeout=180)
    local = repair(scene, scene.original_path(), settings)
    assert r.path.scene == "Easy" and np.array_equal(r.path.states, local.path.states)


def test_request_id_dedup_and_conflict(net, narrow):
    req = request_from_settings("narrow", narrow.original_path(), make_settings(seed=3, time_budget=5),
                                request_id="dedup-1")
    first = raw_get(net.session, net.keys.repair_at("t-main"), encode(req))
    served = net.svc.served
    again = raw_get(net.session, net.keys.repair_at("t-main"), encode(req))
    assert net.svc.served == served  # not recomputed (the counter says so; a stopwatch would ask the machine)
    assert np.array_equal(again.path.states, first.path.states) and again.timings == first.timings
    other = request_from_settings("narrow", narrow.original_path(), make_settings(seed=4), request_id="dedup-1")
    e = raw_get(net.session, net.keys.repair_at("t-main"), encode(other))
    assert isinstance(e, ErrorReply) and e.code == "conflict"


def test_reply_cache_is_bounded(narrow):
    port = free_port()
    cfg = RepairServiceSettings(service_id="t-cache", workers=1, cache_size=1, **QUIET)
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        with RepairService(cfg, ss) as svc:
            wait_alive(cs, "t-cache")
            reqs = [encode(request_from_settings("narrow", narrow.original_path(),
                                                 make_settings(seed=i, time_budget=5), request_id=f"c{i}"))
                    for i in range(2)]
            for r in reqs + reqs[1:]:  # c0, c1, then c1 again: cached
                assert isinstance(raw_get(cs, Keys().repair_at("t-cache"), r), RepairReply)
            assert svc.served == 2 and len(svc._cache) == 1
            assert isinstance(raw_get(cs, Keys().repair_at("t-cache"), reqs[0]), RepairReply)  # evicted: recomputed
            assert svc.served == 3


# --- every bad input gets its error reply, and the service goes on -----------------------
def _bad_cases(narrow):
    states = narrow.original_path().states
    nan = states.copy()
    nan[10, 0] = np.nan
    inf = states.copy()
    inf[3, 2] = np.inf
    quat = states.copy()
    quat[5, 3:] *= 2.0
    return {
        "garbage": (b"\x00\xffnot msgpack\xc1", "bad_message"),
        "not a map": (msgpack.packb([1, 2]), "bad_message"),
        "empty": (b"", "bad_message"),
        "version": (msgpack.packb(request_map(narrow, v=99)), "unsupported_version"),
        "missing scene": (msgpack.packb({k: v for k, v in request_map(narrow).items() if k != "scene"}),
                          "invalid_field"),
        "missing path": (msgpack.packb({k: v for k, v in request_map(narrow).items() if k != "path"}),
                         "invalid_field"),
        "wrong type": (msgpack.packb(request_map(narrow, seed="seven")), "invalid_field"),
        "dimension": (msgpack.packb(request_map(narrow, path={"states": encode_array(np.zeros((4, 3)))})), "bad_path"),
        "nan": (msgpack.packb(request_map(narrow, path={"states": encode_array(nan)})), "bad_path"),
        "inf": (msgpack.packb(request_map(narrow, path={"states": encode_array(inf)})), "bad_path"),
        "quaternion": (msgpack.packb(request_map(narrow, path={"states": encode_array(quat)})), "bad_path"),
        "nodes": (msgpack.packb(request_map(narrow, path={"states": encode_array(np.tile(states, (11, 1)))})),
                  "too_large"),
        "bytes": (b"\x00" * ((1 << 20) + 1), "too_large"),
        "unknown scene": (msgpack.packb(request_map(narrow, scene="atlantis")), "unknown_scene"),
        "traversal": (msgpack.packb(request_map(narrow, scene="../secret/secret")), "unknown_scene"),
        "absolute": (msgpack.packb(request_map(narrow, scene="/etc/passwd")), "unknown_scene"),
        "file name": (msgpack.packb(request_map(narrow, scene="custom.xml")), "unknown_scene"),
        "symlink out": (msgpack.packb(request_map(narrow, scene="escape")), "unknown_scene"),
        "unknown method": (msgpack.packb(request_map(narrow, methods=["teleport"])), "bad_settings"),
        "unknown param": (msgpack.packb(request_map(narrow, params={"random-walk": {"wings": 2}})), "bad_settings"),
        "bad param": (msgpack.packb(request_map(narrow, params={"random-walk": {"directions": 0}})), "bad_settings"),
        "budget": (msgpack.packb(request_map(narrow, time_budget=1e6)), "invalid_field"),
        "timed key": (msgpack.packb(request_map(narrow, timed={"jerk": [1.0]})), "invalid_field"),
        "timed value": (msgpack.packb(request_map(narrow, timed={"vmax": [0.0]})), "invalid_field"),
    }


BAD = list(_bad_cases(load_scene("narrow")))


@pytest.mark.parametrize("case", BAD)
def test_bad_input_gets_error_reply_then_service_still_serves(net, narrow, case):
    payload, code = _bad_cases(narrow)[case]
    failed = net.svc.failed
    r = raw_get(net.session, net.keys.repair_at("t-main"), payload)
    assert isinstance(r, ErrorReply), r
    assert r.code == code, r.message
    assert r.service == "t-main" and r.message
    if code not in ("bad_message", "too_large") or case == "nodes":
        assert r.request_id == "bad-1"
    assert net.svc.failed == failed + 1
    good(net, narrow)


def test_slightly_unnormalised_quaternions_are_normalised(net, narrow):
    q = narrow.original_path().states.copy()
    q[:, 3:] *= 1.0 + 1e-4
    r = net.client.repair("narrow", q, make_settings(seed=1, time_budget=5), timeout=20)
    assert np.allclose(np.linalg.norm(r.path.states[:, 3:], axis=1), 1.0)


def test_remote_error_raised_by_client(net, narrow):
    with pytest.raises(RemoteError) as e:
        net.client.repair("atlantis", narrow.original_path(), timeout=10)
    assert e.value.code == "unknown_scene"


# --- worker failures -------------------------------------------------------------------
def test_timeout_reply_and_worker_reclaimed(net, narrow):
    req = request_from_settings("narrow", narrow.original_path(),
                                {"methods": ["test-sleep"], "params": {"test-sleep": {"seconds": 30}}}, time_budget=0.3)
    t0 = time.perf_counter()
    r = raw_get(net.session, net.keys.repair_at("t-main"), encode(req))
    took = time.perf_counter() - t0
    assert isinstance(r, ErrorReply) and r.code == "timeout", r
    assert took < 15.0  # 0.3 s budget + 0.5 s grace (slack for a loaded machine), not the 30 s the strategy wanted
    good(net, narrow)


def test_worker_crash_is_an_error_for_that_request_only(net, narrow):
    req = request_from_settings("narrow", narrow.original_path(), {"methods": ["test-crash"]})
    r = raw_get(net.session, net.keys.repair_at("t-main"), encode(req))
    assert isinstance(r, ErrorReply) and r.code == "worker_crashed" and "exit code 3" in r.message
    good(net, narrow)


def _until(cond, timeout=20.0):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "condition not reached"
        time.sleep(0.01)


def test_busy_reply_is_immediate_when_queue_full(narrow):
    port = free_port()
    cfg = RepairServiceSettings(service_id="t-busy", workers=1, queue_limit=1, plugins=PLUGINS, **QUIET)
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        with RepairService(cfg, ss) as svc:
            wait_alive(cs, "t-busy")
            # b0 runs long enough that "immediate" is an order of events, not a stopwatch: the
            # busy reply arrives while b0 still runs and b1 still waits
            reqs = [encode(request_from_settings("narrow", narrow.original_path(),
                                                 {"methods": ["test-sleep"], "params": {"test-sleep": {"seconds": s}}},
                                                 request_id=f"b{i}")) for i, s in enumerate((4.0, 0.1, 0.1))]
            results = {}

            def send(i):
                results[i] = raw_get(cs, Keys().repair_at("t-busy"), reqs[i])
            th = threading.Thread(target=send, args=(0,))
            th.start()
            _until(lambda: svc.busy_workers == 1)  # b0 runs
            th1 = threading.Thread(target=send, args=(1,))
            th1.start()
            _until(lambda: svc._queue.qsize() == 1)  # b1 waits in the queue
            send(2)
            still = (0 not in results, 1 not in results)
            th.join(20)
            th1.join(20)
            assert svc.rejected_busy == 1
    assert isinstance(results[2], ErrorReply) and results[2].code == "busy"
    assert still == (True, True)  # answered before either request ahead of it was
    assert all(isinstance(results[i], RepairReply) for i in (0, 1))


def test_two_workers_run_two_requests_at_once(narrow):
    port = free_port()
    cfg = RepairServiceSettings(service_id="t-pool", workers=2, plugins=PLUGINS, **QUIET)
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        with RepairService(cfg, ss) as svc, RepairClient(cs) as client:
            wait_alive(cs, "t-pool")  # on a loaded machine the token may take longer than discovery waits
            slow = {"methods": ["test-sleep"], "params": {"test-sleep": {"seconds": 1.0}}}
            out, errors = [], []

            def send(i):
                try:
                    out.append(client.repair("narrow", narrow.original_path(), slow, seed=i, timeout=30))
                except Exception as e:  # said in the assertion below, not lost in the thread
                    errors.append(repr(e))
            th = [threading.Thread(target=send, args=(i,)) for i in range(2)]
            for t in th:
                t.start()
            _until(lambda: svc.busy_workers == 2 or errors)  # both worker processes busy at the same time
            assert not errors, errors
            for t in th:
                t.join(30)
    assert len(out) == 2 and {r.service for r in out} == {"t-pool"}, errors


def test_clean_shutdown_rejects_queued_and_stops_running(narrow):
    port = free_port()
    stop, ready = threading.Event(), threading.Event()
    cfg = RepairServiceSettings(service_id="t-stop", workers=1, queue_limit=4, plugins=PLUGINS, drain_timeout=0.3,
                              zenoh=loopback_config(port, listen=True), **QUIET)
    th = threading.Thread(target=main, args=(cfg, stop, ready))
    th.start()
    assert ready.wait(30)
    with zenoh.open(loopback_config(port)) as cs, RepairClient(cs) as client:
        wait_alive(cs, "t-stop")
        assert client.services() == ["t-stop"]
        slow = {"methods": ["test-sleep"], "params": {"test-sleep": {"seconds": 20}}}
        out = []
        senders = [threading.Thread(target=lambda i=i: out.append(raw_get(cs, Keys().repair_at("t-stop"), encode(
            request_from_settings("narrow", narrow.original_path(), slow, request_id=f"s{i}"))))) for i in range(3)]
        for s in senders:
            s.start()
        # one request running and two queued, seen in the service's own status (not a pause)
        _until(lambda: [(st.busy_workers, st.queue_depth) for st in client.status(timeout=1.0)] == [(1, 2)])
        t0 = time.perf_counter()
        stop.set()
        th.join(15)
        assert not th.is_alive() and time.perf_counter() - t0 < 10
        for s in senders:
            s.join(5)
        assert len(out) == 3 and all(isinstance(r, ErrorReply) and r.code == "shutting_down" for r in out), out
        _until(lambda: client.services(refresh=True) == [])  # its token went first


# --- auto-repair of recorded paths -------------------------------------------------------
def test_auto_repair_of_published_path(net, narrow):
    got = {}
    done = threading.Event()

    def on(sample):
        got[str(sample.key_expr)] = decode(sample.payload.to_bytes(), Limits(max_bytes=1 << 24))
        if len(got) == 2:
            done.set()
    sub = net.session.declare_subscriber(net.keys.repaired_all, on)
    try:
        wait_matching(net.session, net.keys.paths("rec-1"))
        wait_matching(net.service_session, net.keys.repaired("rec-1"))
        pm = PathMessage.from_path(narrow.original_path(), path_id="rec-1", scene="narrow")
        pm.metadata["operator"] = "test"
        net.session.put(net.keys.paths("rec-1"), encode(pm), congestion_control=zenoh.CongestionControl.BLOCK)
        nameless = PathMessage.from_path(narrow.original_path(), path_id="rec-2")
        assert publish_path(net.session, nameless) == "pathmod/paths/rec-2"
        assert done.wait(20), got
    finally:
        sub.undeclare()
    r = got[net.keys.repaired("rec-1")]
    assert isinstance(r, RepairReply) and r.path.path_id == "rec-1" and r.path.metadata["operator"] == "test"
    local = repair(narrow, narrow.original_path(), make_settings(seed=0, time_budget=5.0), query="path")
    assert np.array_equal(r.path.states, local.path.states)
    e = got[net.keys.repaired("rec-2")]
    assert isinstance(e, ErrorReply) and e.code == "invalid_field" and "names no scene" in e.message


def test_auto_shard_takes_only_its_share(narrow):
    import zlib
    ids = [f"shard-{i}" for i in range(20)]
    mine = next(i for i in ids if zlib.crc32(i.encode()) % 2 == 1)
    other = next(i for i in ids if zlib.crc32(i.encode()) % 2 == 0)
    port = free_port()
    cfg = RepairServiceSettings(service_id="t-shard", workers=1, auto_shard=(1, 2), **QUIET)
    got, done = {}, threading.Event()
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        with RepairService(cfg, ss) as svc:
            wait_alive(cs, "t-shard")
            sub = cs.declare_subscriber(Keys().repaired_all,
                                        lambda smp: (got.__setitem__(Keys.chunk(smp.key_expr), 1), done.set()))
            try:
                # routes both ways, not a pause: the service hears paths/*, the test repaired/*
                wait_matching(cs, Keys().paths(mine))
                wait_matching(ss, Keys().repaired(mine))
                for pid in (other, mine):
                    pm = PathMessage.from_path(narrow.original_path(), path_id=pid, scene="narrow")
                    cs.put(Keys().paths(pid), encode(pm), congestion_control=zenoh.CongestionControl.BLOCK)
                assert done.wait(20)
                # both reached the service, and it left the other one to the other shard: it will
                # never be answered here, however slow the machine
                _until(lambda: svc.auto_received == 2)
                assert (svc.auto_skipped, svc.served, svc.failed) == (1, 1, 0)
            finally:
                sub.undeclare()
    assert set(got) == {mine}


# --- reachability, CLI, router -----------------------------------------------------------
def test_no_service_reachable_is_immediate(narrow):
    with zenoh.open(loopback_config(free_port())) as s, RepairClient(s, discovery_timeout=0.5) as c:
        t0 = time.perf_counter()
        with pytest.raises(NoServiceError, match="no repair service reachable"):
            c.repair("narrow", narrow.original_path(), timeout=30)
        assert time.perf_counter() - t0 < 10  # the 0.5 s discovery, not the request's 30 s (slack for load)


def test_cli_request_prints_the_repair_table_and_matches_local(net, narrow, tmp_path):
    src = tmp_path / "in.npy"
    np.save(src, narrow.original_path().states)
    out = tmp_path / "out.msgpack"
    zflags = ["-e", f"tcp/127.0.0.1:{net.port}", "--no-multicast-scouting"]
    p = run_cli("remote", "repair", "narrow", src, "-o", out, "--seed", 5, "--time-budget", 5, *zflags, timeout=120)
    assert p.returncode in (0, 1), p.stderr
    assert "Colliding nodes" in p.stdout and "result:" in p.stdout and "served by t-main" in p.stdout
    from pathmod.path import Path
    got = Path.from_msgpack(out.read_bytes())
    local = repair(narrow, narrow.original_path(), make_settings(seed=5, time_budget=5))
    assert np.array_equal(got.states, local.path.states)
    p = run_cli("remote", "repair", "atlantis", src, "-o", out, *zflags, timeout=120)
    assert p.returncode == 2 and "unknown_scene" in p.stderr
    p = run_cli("remote", "repair", "narrow", src, "-o", out, "-e", f"tcp/127.0.0.1:{free_port()}", "--no-multicast-scouting",
                "--discovery-timeout", "0.5", timeout=60)
    assert p.returncode == 2 and "no repair service reachable" in p.stderr


def test_cli_zenoh_config_file_cfg_flag_and_services_listing(net, narrow, tmp_path):
    src = tmp_path / "in.npy"
    np.save(src, narrow.original_path().states)
    conf = tmp_path / "zenoh.json5"
    conf.write_text('{mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:%d"]}, scouting: {multicast: {enabled: false}}}'
                    % net.port)
    p = run_cli("remote", "repair", "narrow", src, "-o", tmp_path / "a.npy", "--seed", 1, "--time-budget", 10,
                env={"ZENOH_CONFIG": str(conf)}, timeout=120)
    assert p.returncode in (0, 1), p.stderr
    assert "served by t-main" in p.stdout
    p = run_cli("remote", "repair", "narrow", src, "-o", tmp_path / "b.npy", "--seed", 1, "--time-budget", 10,
                "--cfg", f'connect/endpoints:["tcp/127.0.0.1:{net.port}"]', "--no-multicast-scouting", timeout=120)
    assert p.returncode in (0, 1), p.stderr
    assert np.array_equal(np.load(tmp_path / "a.npy"), np.load(tmp_path / "b.npy"))
    p = run_cli("remote", "list", "-e", f"tcp/127.0.0.1:{net.port}", "--no-multicast-scouting", timeout=60)
    assert p.returncode == 0 and "t-main" in p.stdout and "running" in p.stdout, p.stdout + p.stderr
    # the old names still run, and say the new ones
    p = run_cli("services", "-e", f"tcp/127.0.0.1:{net.port}", "--no-multicast-scouting", timeout=60)
    assert p.returncode == 0 and "t-main" in p.stdout and "is now `pathmod remote list`" in p.stderr, p.stderr
    p = run_cli("request", "narrow", src, "-o", tmp_path / "d.npy", "--seed", 1, "--time-budget", 10,
                "--cfg", f'connect/endpoints:["tcp/127.0.0.1:{net.port}"]', "--no-multicast-scouting", timeout=120)
    assert p.returncode in (0, 1) and "is now `pathmod remote repair`" in p.stderr, p.stderr
    assert np.array_equal(np.load(tmp_path / "a.npy"), np.load(tmp_path / "d.npy"))
    p = run_cli("remote", "repair", "narrow", src, "-o", tmp_path / "c.npy", "--cfg", "nonsense", timeout=60)
    assert p.returncode == 2 and "KEY:VALUE" in p.stderr


def test_serve_repair_cli_rejects_bad_configuration(tmp_path):
    p = run_cli("serve", "repair", "--scene-dir", tmp_path / "missing", "-e", f"tcp/127.0.0.1:{free_port()}",
                "--no-multicast-scouting", timeout=60)
    assert p.returncode == 2 and "does not exist" in p.stderr
    p = run_cli("serve", "repair", "--auto-shard", "3/2", timeout=60)
    assert p.returncode == 2 and "auto_shard" in p.stderr
    p = run_cli("serve", "repair", "--plugin", "no_such_module_xyz", "-e", f"tcp/127.0.0.1:{free_port()}",
                "--no-multicast-scouting", timeout=60)
    assert p.returncode == 2 and "no_such_module_xyz" in p.stderr


def test_router_in_process_routes_between_clients(narrow):
    port = free_port()
    stop, ready = threading.Event(), threading.Event()
    conf = make_config("router", listen=[f"tcp/127.0.0.1:{port}"], multicast=False)
    th = threading.Thread(target=run_router, args=(conf, stop, ready))
    th.start()
    try:
        assert ready.wait(10)
        cfg = RepairServiceSettings(service_id="t-routed", workers=1, **QUIET)
        with zenoh.open(loopback_config(port, mode="client")) as ss, zenoh.open(loopback_config(port, mode="client")) as cs:
            with RepairService(cfg, ss), RepairClient(cs) as client:
                wait_alive(cs, "t-routed")
                r = client.repair("narrow", narrow.original_path(), make_settings(seed=1, time_budget=5), timeout=20)
                assert r.service == "t-routed"
    finally:
        stop.set()
        th.join(10)
    assert not th.is_alive()


# --- scale-out: two services, one killed mid-stream --------------------------------------
def _spawn_service(port, sid):
    env = child_env()
    return subprocess.Popen([sys.executable, "-m", "pathmod.cli", "serve", "repair", "--id", sid, "--workers", "1",
                             "--no-auto-repair", "-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_two_services_share_a_stream_and_killing_one_loses_nothing(narrow):
    """Every step waits on an event or a counter, never on the clock: a reply k-a sent just
    before the kill may reach the client's thread late on a loaded machine (a test that called
    every answer more than 0.5 s after the kill k-b's once failed that way)."""
    port = free_port()
    with zenoh.open(loopback_config(port, listen=True)) as cs:
        procs = {sid: _spawn_service(port, sid) for sid in ("k-a", "k-b")}
        try:
            with RepairClient(cs) as client:
                assert wait_until(lambda: set(client.services(refresh=True)) == set(procs), 60, 0.2), client.services()
                n, results, errors = 16, {}, []
                lock, first4, gone = threading.Lock(), threading.Event(), threading.Event()
                path = narrow.original_path()

                def worker(ids):
                    for i in ids:
                        after = gone.is_set()  # sent once the client knew k-a was gone
                        try:
                            r = client.repair("narrow", path, make_settings(seed=i, time_budget=5), timeout=60)
                            with lock:
                                results[i] = (r.service, after)
                                if len(results) >= 4:
                                    first4.set()
                        except Exception as e:  # recorded: the assertion below names it
                            errors.append(repr(e))
                threads = [threading.Thread(target=worker, args=(range(k, n, 4),)) for k in range(4)]
                for t in threads:
                    t.start()
                assert first4.wait(120), errors
                # kill k-a while the client has two requests out on it (the client's own counter):
                # with one worker, one of them is still waiting in k-a's queue, so it cannot have
                # been answered (with one out, k-a could finish it and its reply be on the way
                # before the kill: nothing then to retry)
                assert wait_until(lambda: client._outstanding.get("k-a", 0) >= 2, 60, 0.001), errors
                procs["k-a"].kill()  # SIGKILL: no goodbye, in-flight and queued requests vanish with it
                procs["k-a"].wait(10)
                assert wait_until(lambda: "k-a" not in client.services(refresh=True), 30, 0.1)
                gone.set()
                late = client.repair("narrow", path, make_settings(seed=n, time_budget=5), timeout=60)
                for t in threads:
                    t.join(180)
                assert not errors, errors
                assert sorted(results) == list(range(n))
                by = [s for s, _ in results.values()]
                assert "k-a" in by and "k-b" in by  # both shared the stream
                assert late.service == "k-b" and all(s == "k-b" for s, after in results.values() if after)
                assert client.stats["retried"] >= 1  # something was in flight on k-a and went to k-b
            procs["k-b"].send_signal(signal.SIGTERM)
            assert procs["k-b"].wait(20) == 0
            assert "stopped" in procs["k-b"].stderr.read()
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait(10)


def test_a_worker_that_fails_to_start_can_still_be_closed(monkeypatch):
    """A start that fails (no processes allowed, a bad main module) must surface its own error;
    closing the half-made handle afterwards must not hide it behind another."""
    import multiprocessing.process
    from services.workers import WorkerHandle

    class Refused(RuntimeError):
        pass

    def refuse(self):
        raise Refused("no new processes here")
    monkeypatch.setattr(multiprocessing.process.BaseProcess, "start", refuse)
    h = WorkerHandle(0)
    with pytest.raises(Refused):
        h.start()
    h.close()
    assert h.proc is None and h.conn is None


def test_a_request_past_the_worker_memory_limit_fails_alone(narrow):
    """Workers run under RLIMIT_AS: a repair that allocates past it is a ``resource`` error for
    that request; the worker is replaced and the next request is served. (20 million random-walk
    directions, which once took a worker past 900 MB, are out of range now: ``bad_settings``.)"""
    port = free_port()
    cfg = RepairServiceSettings(service_id="t-mem", workers=1, worker_memory_mb=256, default_time_budget=5.0,
                              plugins=PLUGINS, **QUIET)
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        with RepairService(cfg, ss) as svc, RepairClient(cs) as client:
            wait_alive(cs, "t-mem")
            with pytest.raises(RemoteError, match="more memory than a worker may use") as e:
                client.repair("narrow", narrow.original_path(),
                              make_settings(["test-hog"], {"test-hog": {"megabytes": 1024}}, seed=1), timeout=60)
            assert e.value.code == "resource"
            req = request_from_settings("narrow", narrow.original_path(), make_settings(["random-walk"], seed=1))
            req.params = {"random-walk": {"directions": 20_000_000}}  # past the client's own check
            with pytest.raises(RemoteError, match="directions must be an integer in 1..1,000") as e:
                client.submit(req, timeout=60)
            assert e.value.code == "bad_settings"
            good = client.repair("narrow", narrow.original_path(), make_settings(seed=1, time_budget=5), timeout=60)
            assert isinstance(good, RepairReply) and good.service == "t-mem"
            assert svc._handles[0].restarts == 1  # replaced once, for the request that ran out


def test_settings_are_frozen_and_are_where_the_cli_defaults_come_from():
    """RepairServiceSettings was the one settings class that could change under a running
    service; ``pathmod serve repair``'s defaults are read from it, not restated."""
    import dataclasses
    from pathmod.cli import build_parser
    s = RepairServiceSettings(workers=2)
    assert (s.workers, s.worker_threads) == (2, max(1, (os.cpu_count() or 1) // 2)) and s.service_id.startswith("repair-")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.queue_limit = 3
    a = build_parser(benchmarks=False).parse_args(["serve", "repair"])
    d = RepairServiceSettings()
    assert (a.queue, a.default_time_budget, a.max_time_budget, a.timeout_grace, a.cache_size, a.auto_seed, a.auto_query,
            a.worker_memory, a.drain_timeout, a.max_nodes, a.max_bytes, a.cache_mb * 1024 * 1024) == (
        d.queue_limit, d.default_time_budget, d.max_time_budget, d.timeout_grace, d.cache_size, d.auto_seed, d.auto_query,
        d.worker_memory_mb, d.drain_timeout, d.limits.max_nodes, d.limits.max_bytes, d.cache_bytes)


# --- the timed repair, when asked for ----------------------------------------------------
def test_timed_repair_in_the_reply(net, narrow):
    """``timed`` in the request: the reply carries the repaired path's trajectory, within the
    limits asked for, and keeping the path's own timestamps where the repair left it alone;
    without it, no trajectory (older clients see what they saw)."""
    from pathmod import trajectory as tj
    from services.net.protocol import PathMessage
    path = narrow.original_path()
    ts = np.linspace(0.0, 20.0, len(path))
    m = request_map(narrow, request_id="timed-1", timed={"vmax": [2.0, 4.0], "amax": [8.0, 16.0]})
    m["path"] = PathMessage.from_path(path, timestamps=ts).to_map()
    r = raw_get(net.session, net.keys.repair_at("t-main"), msgpack.packb(m, use_bin_type=True))
    assert isinstance(r, RepairReply), r
    tr = r.trajectory
    assert isinstance(tr, tj.Trajectory) and tr.metadata["within_limits"] and tr.metadata["valid"]
    assert tr.metadata["limits"]["vmax"] == [2.0, 4.0] and tr.metadata["operator_duration"] == pytest.approx(20.0)
    assert np.allclose(tr.q[0], r.path.states[0]) and np.allclose(tr.q[-1], r.path.states[-1], atol=1e-6)
    assert np.all(np.linalg.norm(tr.qd[:, :3], axis=1) <= 2.0 + 1e-9)
    plain = raw_get(net.session, net.keys.repair_at("t-main"), encode(request_from_settings(
        "narrow", path, make_settings(seed=1, time_budget=5), request_id="untimed-1")))
    assert isinstance(plain, RepairReply) and plain.trajectory is None


def test_client_and_cli_ask_for_the_timed_repair(net, narrow, tmp_path):
    """RepairClient.repair(timed=..., timestamps=...) and ``remote repair --timed OUT``: the
    service's trajectory comes back (written as ``pathmod retime`` writes it), within the limits
    asked for when re-differentiated here, on the recording's clock; bad limits or times are
    refused before anything is sent."""
    from pathmod import trajectory as tj
    from test_trajectory import check_independently
    path = narrow.original_path()
    ts = np.linspace(0.0, 20.0, len(path))
    lim = tj.Limits((2.0, 4.0), (8.0, 16.0))
    r = net.client.repair("narrow", path, make_settings(seed=1, time_budget=5), timed={"vmax": [2.0, 4.0],
                          "amax": [8.0, 16.0]}, timestamps=ts, timeout=120)
    tr = r.trajectory
    assert isinstance(tr, tj.Trajectory) and tr.metadata["valid"] and tr.metadata["within_limits"]
    assert tr.metadata["operator_duration"] == pytest.approx(20.0) and tr.metadata["limits"]["amax"] == [8.0, 16.0]
    check_independently(tr, lim, narrow.checker())
    assert np.allclose(tr.q[0], r.path.states[0]) and np.allclose(tr.q[-1], r.path.states[-1], atol=1e-6)
    # True: the scene's limits (the built-in defaults for an MJCF without pathmod_vmax)
    r2 = net.client.repair("narrow", path, make_settings(seed=1, time_budget=5), timed=True, timeout=120)
    assert r2.trajectory.metadata["limits"]["vmax"] == [tj.DEFAULT_LIN_V, tj.DEFAULT_ANG_V]
    assert r2.trajectory.metadata["operator_duration"] is None  # no times: from rest to rest
    for bad, match in (({"timed": {"jerk": [1.0]}}, "vmax and amax"), ({"timed": {"vmax": [0.0]}}, "positive"),
                       ({"timed": True, "timestamps": ts[:-1]}, "one per state"),
                       ({"timed": True, "timestamps": ts[::-1]}, "increasing")):
        with pytest.raises(ValueError, match=match):
            net.client.repair("narrow", path, timeout=5, **bad)

    rec = tmp_path / "rec.npz"
    np.savez(rec, t=ts, q=path.states)
    zflags = ["-e", f"tcp/127.0.0.1:{net.port}", "--no-multicast-scouting"]
    p = run_cli("remote", "repair", "narrow", rec, "-o", tmp_path / "rep.npy", "--seed", 1, "--time-budget", 5,
                "--timed", tmp_path / "tr", "--vmax", 2, 4, "--amax", 8, 16, *zflags, timeout=120)
    assert p.returncode in (0, 1), p.stderr
    assert "limits (vmax given, amax given)" in p.stdout and "the recording's 20.000 s" in p.stdout, p.stdout
    assert "every state the motion passes: valid" in p.stdout
    for ext in (".npz", ".msgpack"):
        got = tj.load_trajectory(str(tmp_path / ("tr" + ext)), narrow.space)
        assert np.allclose(got.q, tr.q) and np.allclose(got.t, tr.t)
        check_independently(got, lim)
    p = run_cli("remote", "repair", "narrow", rec, "-o", tmp_path / "rep.npy", "--vmax", 2, *zflags, timeout=60)
    assert p.returncode == 2 and "give --timed OUT too" in p.stderr
    bad = tmp_path / "bad.npz"
    np.savez(bad, q=path.states)
    p = run_cli("remote", "repair", "narrow", bad, "-o", tmp_path / "rep.npy", "--timed", tmp_path / "x.npz", *zflags,
                timeout=60)
    assert p.returncode == 2 and "needs arrays t and q" in p.stderr


# --- fair per identity (issue 23: 16 maximum-budget requests held a one-worker service ~32 min) ---
def _sleep_request(narrow, rid, seconds, budget):
    return encode(request_from_settings("narrow", narrow.original_path(),
                                        {"methods": ["test-sleep"], "params": {"test-sleep": {"seconds": seconds}}},
                                        request_id=rid, time_budget=budget))


def test_one_identitys_flood_neither_starves_another_nor_grows_past_its_share(narrow):
    """One worker; "flood" sends four requests at once, "victim" one after them. Flood's first
    runs, two more wait (``identity_queue`` 2) and its fourth is refused ``over_quota`` at once;
    the victim's request, sent last, runs next (the identity served longest ago goes first), so it
    is answered before flood's queued two. Before, the queue was one line: the victim waited
    behind every request of the flood, and nothing bounded one identity's share."""
    port = free_port()
    # no spare: the queue's order alone (a spare would run the victim's at once: tests/test_preempt.py)
    cfg = RepairServiceSettings(service_id="t-fair", workers=1, queue_limit=16, identity_queue=2, plugins=PLUGINS,
                                spare_workers=0, **QUIET)
    order, results = [], {}
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        with RepairService(cfg, ss) as svc:
            wait_alive(cs, "t-fair")
            k = Keys()

            def send(who, rid, seconds=0.3):
                results[rid] = raw_get(cs, k.repair_by("t-fair", who), _sleep_request(narrow, rid, seconds, 5), 60)
                order.append(rid)
            ths = [threading.Thread(target=send, args=("flood", "f0", 2.0))]
            ths[0].start()
            _until(lambda: svc.busy_workers == 1)  # f0 runs
            for rid in ("f1", "f2"):
                ths.append(threading.Thread(target=send, args=("flood", rid)))
                ths[-1].start()
            _until(lambda: svc._queue.qsize() == 2)
            send("flood", "f3")  # over its share: answered at once, while f0 still runs
            refused_early = "f0" not in results
            ths.append(threading.Thread(target=send, args=("victim", "v0")))
            ths[-1].start()
            _until(lambda: svc._queue.qsize() == 3)
            for t in ths:
                t.join(60)
            assert svc.rejected_quota == 1
    assert isinstance(results["f3"], ErrorReply) and results["f3"].code == "over_quota", results["f3"]
    assert "'flood' has 2 requests queued" in results["f3"].message and results["f3"].retry_after is not None
    assert refused_early
    assert all(isinstance(results[r], RepairReply) for r in ("f0", "f1", "f2", "v0")), results
    assert order.index("v0") < order.index("f1") and order.index("v0") < order.index("f2"), order


def test_one_identity_may_hold_at_most_its_budget_seconds_in_flight(narrow):
    """``identity_budget`` 10 s: two requests of 4 s budget are taken (one running, one queued),
    a third would make 12 s and is refused ``over_quota`` with the figures; another identity's
    4 s request is taken; once the first two are done the same identity is taken again. A
    request over ``max_time_budget`` is its own clear error."""
    port = free_port()
    cfg = RepairServiceSettings(service_id="t-budget", workers=1, default_time_budget=4.0, max_time_budget=5.0,
                                identity_budget=10.0,
                                plugins=PLUGINS, **QUIET)
    results = {}
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        with RepairService(cfg, ss) as svc:
            wait_alive(cs, "t-budget")
            k = Keys()

            def send(who, rid, budget=4.0, seconds=0.5):
                results[rid] = raw_get(cs, k.repair_by("t-budget", who), _sleep_request(narrow, rid, seconds, budget), 60)
            ths = [threading.Thread(target=send, args=("a", "a0"), kwargs=dict(seconds=1.5))]
            ths[0].start()
            _until(lambda: svc.busy_workers == 1)
            ths.append(threading.Thread(target=send, args=("a", "a1")))
            ths[-1].start()
            _until(lambda: svc._queue.qsize() == 1)
            send("a", "a2")
            ths.append(threading.Thread(target=send, args=("b", "b0")))
            ths[-1].start()
            for t in ths:
                t.join(60)
            send("a", "a3")  # a's budget is free again
            send("a", "big", budget=6.0)
    assert isinstance(results["a2"], ErrorReply) and results["a2"].code == "over_quota", results["a2"]
    assert "8 s of repair budget in flight" in results["a2"].message and "10 s" in results["a2"].message
    assert all(isinstance(results[r], RepairReply) for r in ("a0", "a1", "b0", "a3")), results
    assert results["big"].code == "invalid_field" and "exceeds this service's limit of 5 s" in results["big"].message


def test_the_clients_timeout_is_a_timeout_not_an_internal_error(net, narrow):
    """A request still running when the client's time is up raises RequestTimeout naming the
    service that had it (zenoh's own "Timeout" reply was reported as an ``internal`` error)."""
    from services.client import RequestTimeout
    with pytest.raises(RequestTimeout, match="t-main accepted the request and had not answered"):
        net.client.repair("narrow", narrow.original_path(),
                          {"methods": ["test-sleep"], "params": {"test-sleep": {"seconds": 2.0}}}, timeout=0.7,
                          time_budget=3)
    good(net, narrow)  # and the service still serves (the sleeping request ends on its own)


def test_settings_refuse_an_identity_budget_below_one_request():
    with pytest.raises(ValueError, match="identity_budget >= max_time_budget"):
        RepairServiceSettings(max_time_budget=120.0, identity_budget=60.0)
    with pytest.raises(ValueError, match="identity_queue >= 1"):
        RepairServiceSettings(identity_queue=0)
