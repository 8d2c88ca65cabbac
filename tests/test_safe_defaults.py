"""Safe by default (issue 23): every command a zenoh client of the router with scouting off,
listening on nothing; the router on loopback with caps from the protocol's limits; a device that
says when no recorder hears it; and the README's own commands working where there is no multicast.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import subprocess
import sys
import time

import pytest
import zenoh

from conftest import ROOT, child_env, free_port, run_cli
from services.net.procs import stop_process, wait_until
from services.net.zenoh_config import (MAX_MESSAGE_BYTES, add_zenoh_args, config_from_args, loopback_config,
                                   make_config)


def _args(*argv):
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    return p.parse_args(list(argv))


def _get(conf, key):
    return json.loads(conf.get_json(key))


def test_a_command_with_no_flags_is_a_client_with_scouting_off(monkeypatch):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    conf = config_from_args(_args(), default_connect=("tcp/127.0.0.1:7447",))
    assert _get(conf, "mode") == "client"  # was peer: listening on *:<random> and scouting the LAN
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(conf, "transport/link/rx/max_message_size") == MAX_MESSAGE_BYTES
    # a peer asked for listens on loopback only, never on every interface
    peer = config_from_args(_args("-m", "peer"), default_connect=("tcp/127.0.0.1:7447",))
    assert _get(peer, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert _get(config_from_args(_args("--multicast-scouting")), "scouting/multicast/enabled") is True
    # the old flag still parses (it is the default now)
    assert _get(config_from_args(_args("--no-multicast-scouting")), "scouting/multicast/enabled") is False


def test_a_device_session_waits_1s_not_5s_for_a_full_queue(monkeypatch):
    """`pathmod teleop`'s session: a BLOCK put waits at most 1 s for room before zenoh closes the
    link (its default, 5 s, froze the 1 kHz loop that long in a partition and started the link's
    close so late that the device was back up to 8 s after the heal); a value the config sets is
    kept."""
    from services.net.zenoh_config import BLOCK_CLOSE_KEY, device_config
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    assert _get(config_from_args(_args()), BLOCK_CLOSE_KEY) == 5_000_000  # other commands: zenoh's own
    assert _get(device_config(config_from_args(_args())), BLOCK_CLOSE_KEY) == 1_000_000
    mine = device_config(config_from_args(_args("--cfg", f"{BLOCK_CLOSE_KEY}:250000")))
    assert _get(mine, BLOCK_CLOSE_KEY) == 250_000


def test_the_router_caps_what_enters_it():
    """A `pathmod router` refuses device messages larger than a sample may be (its low_pass_filter;
    the message-size cap, MAX_MESSAGE_BYTES, is checked in the config test), and passes messages
    within the limits."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "pathmod.cli", "router", "-l", ep], cwd=ROOT, env=child_env(),
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        conf = make_config("client", connect=[ep])
        conf.insert_json5("connect/timeout_ms", "20000")
        with zenoh.open(conf) as a, zenoh.open(make_config("client", connect=[ep])) as b:
            got = []
            sub = b.declare_subscriber("pathmod/**", lambda s: got.append((str(s.key_expr), len(s.payload.to_bytes()))))
            # BLOCK: with zenoh's default (DROP) a loaded machine may drop the 2 MB put (dozens of
            # batches) at the sender or at the router's queue to b, which is not what is tested here
            pub_dev = a.declare_publisher("pathmod/teleop/x/state", congestion_control=zenoh.CongestionControl.BLOCK)
            pub_big = a.declare_publisher("pathmod/paths/x", congestion_control=zenoh.CongestionControl.BLOCK)
            assert wait_until(lambda: pub_dev.matching_status.matching and pub_big.matching_status.matching, 20)
            pub_dev.put(b"\0" * 200_000)  # larger than any sample (64 KiB)
            pub_dev.put(b"\0" * 1000)
            pub_big.put(b"\0" * 2_000_000)  # a path of 2 MB is fine
            assert wait_until(lambda: ("pathmod/paths/x", 2_000_000) in got, 60), got
            time.sleep(0.2)
            sub.undeclare()
        assert got == [("pathmod/teleop/x/state", 1000), ("pathmod/paths/x", 2_000_000)], got
    finally:
        stop_process(router)


def test_a_device_says_when_no_recorder_hears_it():
    from pathmod.scenes import load_scene
    from recorder.devices import make_device
    from recorder.teleop import teleop
    port = free_port()
    said = []
    with zenoh.open(loopback_config(port, listen=True, mode="router")), \
            zenoh.open(loopback_config(port, mode="client")) as s:
        stats = teleop(s, make_device("scripted", load_scene("walls"), seed=1, duration=2.5), "lonely", linger=0.1,
                       feedback=False, warn=said.append)
    assert any("no recorder is subscribed" in m and "NOT recorded" in m for m in said), said
    assert stats["warnings"] == said


def _loopback_namespace():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("a network namespace needs root and iproute2")
    ns = f"pm-lo-{secrets.token_hex(3)}"
    r = subprocess.run(["ip", "netns", "add", ns], capture_output=True, text=True)
    if r.returncode:
        pytest.skip(f"cannot make a network namespace: {r.stderr.strip()}")
    subprocess.run(["ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up"], check=True)
    return ns


def test_the_readme_commands_record_and_repair_where_there_is_no_multicast(tmp_path):
    """In a namespace with loopback only (no multicast, as in many containers), the README's
    commands with no zenoh flags at all: `pathmod router`, `serve repair`, `serve recorder`, a
    scripted `teleop`, then `recorder list` shows the episode recorded and repaired (as peers they
    never met there: "2228 samples at 1000.0 Hz" and 0 episodes stored)."""
    ns = _loopback_namespace()
    env = child_env()
    env.pop("ZENOH_CONFIG", None)
    procs = []

    def start(*argv):
        p = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "pathmod.cli", *argv], cwd=ROOT,
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        procs.append(p)
        return p

    def cli(*argv, timeout=120):
        return subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-m", "pathmod.cli", *argv], cwd=ROOT,
                              env=env, capture_output=True, text=True, timeout=timeout)
    try:
        start("router")
        time.sleep(1.0)  # the router listens before the clients connect (a client does not wait)
        start("serve", "repair", "--workers", "1")
        start("serve", "recorder", "--store", str(tmp_path / "recordings"), "--no-live-repair")
        tele = cli("teleop", "--device", "scripted", "--scene", "walls", "--seed", "3", "--duration", "1",
                   "--wait-recorder", "30", "--no-realtime")
        assert tele.returncode == 0, tele.stdout + tele.stderr
        assert "NOT recorded" not in tele.stderr, tele.stderr

        def repaired():
            r = cli("recorder", "list", timeout=60)
            if r.returncode:
                return None
            eps = json.loads(r.stdout)["episodes"]
            return [e for e in eps if e.get("status") == "complete" and e.get("repaired")]
        (ep,) = wait_until(repaired, 120, 1.0) or [None]
        assert ep is not None, [p.poll() for p in procs]
        assert ep["samples"] >= 1000 and ep["lost"] == 0
    finally:
        for p in reversed(procs):
            stop_process(p)
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
