"""Fuzzed payloads to a live repair service and recorder over loopback zenoh (the short version of
``pathmod bench fuzz``'s live part): every request gets a reply, none ``internal``, no worker dies
on its input, the recorder raises nothing internally, and afterwards both still do real work (the
recorder records a scripted device's episode with every sample)."""

from __future__ import annotations

import time

import msgpack
import pytest
import zenoh

from conftest import free_port
from pathmod.repair import make_settings
from pathmod.scenes import load_scene
from services.client import RepairClient, request_from_settings
from benchmarks.fuzz import fuzz_recorder, fuzz_repair, real_episode
from services.net.keys import Keys
from _support import wait_until
from services.net.protocol import ErrorReply, Limits, RepairReply, decode, encode
from services.net.zenoh_config import loopback_config


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    from recorder.service import Recorder, RecorderSettings
    from services.repair_service import RepairService, RepairServiceSettings
    port = free_port()
    store = str(tmp_path_factory.mktemp("store"))
    cfg = RepairServiceSettings(service_id="fuzz-svc", workers=1, default_time_budget=1.0, max_time_budget=2.0,
                              auto_repair=False, log=lambda s: None)
    with zenoh.open(loopback_config(port, listen=True, mode="router")) as router, \
            zenoh.open(loopback_config(port)) as srv, zenoh.open(loopback_config(port)) as cs:
        svc = RepairService(cfg, srv).start()
        rec = Recorder(srv, RecorderSettings(store, recovery_delay=0.01, publish=False)).start()
        with RepairClient(cs, discovery_timeout=0.5) as client:
            assert wait_until(lambda: "fuzz-svc" in client.services(refresh=True), 30)
            try:
                yield {"session": cs, "client": client, "svc": svc, "rec": rec, "store": store}
            finally:
                rec.close()
                svc.close()


def ask(session, payload: bytes):
    for r in session.get(Keys().repair, payload=payload, timeout=30, congestion_control=zenoh.CongestionControl.BLOCK):
        return decode(r.ok.payload.to_bytes(), Limits(max_bytes=1 << 26))
    return None


def test_fuzzed_requests_all_get_a_reply_and_the_service_still_serves(net):
    found: list = []
    counts = fuzz_repair(net["session"], 300, seed=7, found=found)
    assert sum(counts.values()) == 300
    assert not found, [(k, m) for k, _, m in found]
    assert counts["bad_message"] and counts["invalid_field"] and counts["reply"]  # the fuzz reached every stage
    scene = load_scene("narrow")
    r = net["client"].repair("narrow", scene.original_path(), make_settings(seed=1, time_budget=2), timeout=60)
    assert isinstance(r, RepairReply) and r.service == "fuzz-svc"


def _request(**path_over) -> dict:
    scene = load_scene("narrow")
    req = request_from_settings("narrow", scene.original_path(), make_settings(seed=1, time_budget=1),
                                request_id=f"t-{time.monotonic_ns()}")
    m = msgpack.unpackb(encode(req), raw=False)
    m["path"].update(path_over)
    return m


def test_a_node_1e77_away_is_a_bad_path_not_a_dead_worker(net):
    """Found by the live fuzzing: an edge 1e77 long overflowed the interpolation count and
    segfaulted the worker inside numpy."""
    from pathmod.codec import encode_array
    states = load_scene("narrow").original_path().states.copy()
    states[3, 0] = 6.24e77
    r = ask(net["session"], msgpack.packb(_request(states=encode_array(states)), use_bin_type=True))
    assert isinstance(r, ErrorReply) and r.code == "bad_path" and "far outside the scene" in r.message
    states[3, 0] = 30.0  # outside the bounds (-2..24), within one extent: an invalid node, repaired
    r = ask(net["session"], msgpack.packb(_request(states=encode_array(states)), use_bin_type=True))
    assert isinstance(r, RepairReply)


def test_metadata_nested_1000_deep_is_rejected_at_decode(net):
    from benchmarks.support.fuzz import deep
    r = ask(net["session"], msgpack.packb(_request(metadata={"x": deep(1000)}), use_bin_type=True))
    assert isinstance(r, ErrorReply) and r.code == "too_large" and "levels deep" in r.message


def test_fuzzed_payloads_to_the_recorder_then_a_real_episode_is_lossless(net):
    rec = net["rec"]
    counts = fuzz_recorder(net["session"], 2000, seed=1)  # seed 1 once made 5 internal errors (info 'run')
    assert counts["control missing"] == 0 and counts["control err"] > 0
    wait_until(lambda: rec.counters["received"] >= counts["sample"] and rec.q.qsize() == 0, 20)
    got = real_episode(net["session"], net["store"], "fuzz-live-real")
    assert got["lossless"], got
    assert rec.counters["internal_errors"] == 0, list(rec.errors)
