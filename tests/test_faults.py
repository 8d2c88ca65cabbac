"""Faults (issue #12 item 6): a real router process killed (SIGKILL) and restarted on the same
port mid-episode. The recorder, the repair service and the device are zenoh clients of it; zenoh
reconnects them, and the device's history covers what was published while the router was down,
so the episode is whole and repaired."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from conftest import ROOT, child_env, free_port
from pathmod.scenes import load_scene
from recorder.devices import make_device
from recorder.service import Recorder, RecorderSettings
from recorder.teleop import DeviceChannel, run_loop
from services.net.keys import Keys
from _support import wait_for, wait_until  # noqa: F401
from services.net.zenoh_config import loopback_config



def start_router(port):
    p = subprocess.Popen([sys.executable, "-m", "pathmod.cli", "router", "-l", f"tcp/127.0.0.1:{port}",
                          "--no-multicast-scouting"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         env=child_env(), cwd=ROOT)

    def up():
        try:
            zenoh.open(loopback_config(port, mode="client")).close()
            return True
        except zenoh.ZError:
            return p.poll() is not None  # exited: the assertion below says so
    wait_for(up)
    assert p.poll() is None, p.stderr.read().decode()
    return p


def test_a_router_restart_mid_episode_loses_nothing(tmp_path):
    from services.repair_service import RepairService, RepairServiceSettings
    port = free_port()
    router = start_router(port)
    conf = loopback_config(port, mode="client")
    try:
        with zenoh.open(conf) as srv, zenoh.open(conf) as rep, zenoh.open(conf) as dev:
            svc = RepairService(RepairServiceSettings(workers=1, log=lambda s: None), rep).start()
            # resume_timeout: what is tested is that nothing is lost when the device comes back, not how
            # fast zenoh reconnects; under a CI suite at load 12+ the outage once outlasted 15 s
            # (the episode ended interrupted at 538 of 11,600 samples) on code that passes alone
            rec = Recorder(srv, RecorderSettings(str(tmp_path), resume_timeout=60.0)).start()
            try:
                wait_for(lambda: list(dev.liveliness().get(Keys().alive("main", "recorder"), timeout=1.0)))
                # long enough to outlast a slow reconnect (zenoh retries 1 s -> 4 s; at load 4+ the
                # recorder heard the device again only after a 4 s route had ended)
                d = make_device("scripted", load_scene("walls"), seed=2, duration=10.0).open()
                ch = DeviceChannel(dev, d, "through-restart")
                t = threading.Thread(target=run_loop, args=([ch], d.rate_hz, None, 3.0), daemon=True)
                t.start()
                wait_for(lambda: rec.counters["stored"] >= 500)
                router.send_signal(signal.SIGKILL)
                router.wait()
                t_down = time.monotonic()
                router = start_router(port)
                # back: the recorder hears the device again (zenoh reconnects the clients by itself)
                n = rec.counters["received"]
                wait_for(lambda: rec.counters["received"] > n)
                back = time.monotonic() - t_down
                t.join(30)
                ch.close()
                ep = wait_for(lambda: [e for e in rec.done.values() if e.get("device") == "through-restart"
                                       and e.get("repaired")] or None, 120)[0]
                with open(os.path.join(str(tmp_path), ep["episode"], "summary.json")) as f:
                    s = json.load(f)
                assert s["samples"] == ch.seq and s["lost"] == 0, (f"heard again after {back:.1f} s", s)
                assert s["recovered"] > 0  # the gap came from the device's history
                # the status shows the reconnects: the recorder's, the service's (pathmod services)
                assert rec.status()["reconnects"] >= 1
                assert wait_for(lambda: svc.status().reconnects >= 1)
                out = subprocess.run([sys.executable, "-m", "pathmod.cli", "remote", "list", "-e", f"tcp/127.0.0.1:{port}",
                                      "--no-multicast-scouting", "--json"], capture_output=True, text=True,
                                     env=child_env(), cwd=ROOT, timeout=60)
                assert json.loads(out.stdout)[0]["reconnects"] >= 1, out
                print(f"recorder hears the device {back:.1f} s after the router was killed")
            finally:
                rec.close()
                svc.close()
    finally:
        router.kill()
        router.wait()


# --- partitions (issue #12 item 6): the device cut off from the router mid-episode -------------
def _assert_whole(r):
    assert r["status"] == "complete" and r["lost"] == 0, r
    assert r["samples"] == r["sent"], r  # every sample the device published is in the episode
    assert r["on_disk"] == r["sent"], r  # its file holds sequence numbers 0..sent-1, each once
    assert r["missing"] == 0, r  # the benchmark's count of the same (benchmarks.recorder.stored_counts)
    assert r["device_restarts"] == 0, r


def test_a_10s_partition_in_a_network_namespace_loses_nothing(tmp_path):
    """The device process in its own network namespace, joined to the router's by a veth pair;
    1 s into the episode the link goes down for 10 s (a blackhole: no FIN, no RST;
    zenoh's 10 s lease may or may not expire), then up. The device's history covers the gap: the
    episode ends normally with every sample published.

    The route ends 2 s after the heal is asked for, but the heal itself can be late: `ip link set
    up` waits for the kernel's rtnl lock while other namespaces are made or deleted (one returned
    20.2 s after the cut for this 10 s hold). The device then waits, serving its history, until a
    recorder answers again (it used to exit 3 s after its route, cut off, and was never heard
    again: the flaky failure of issue 23), and the recorder keeps the episode open 30 s
    (``resume_timeout``; its 5 s default ends a partition longer than the lease plus 5 s as
    interrupted, docs/security.md)."""
    from benchmarks.faults import partition_episode
    from benchmarks.support.faults import NetnsError
    try:
        r = partition_episode(str(tmp_path), "netns", hold=10.0, before=1.0, after=2.0, resume_timeout=30.0)
    except NetnsError as e:
        pytest.skip(f"no network namespace here ({e}); test_a_partition_through_a_relay_loses_nothing covers it")
    _assert_whole(r)
    assert r["recovered"] > 0 or not r["lease_expired"], r
    print(f"netns partition: heard again {r['back_s']:.2f} s after the heal, lease expired: {r['lease_expired']}, "
          f"{r['recovered']} samples from history")


def test_a_cut_link_keeps_its_packets_on_this_machine():
    """While the veth is down its connected route is gone: without the blackhole behind it, the
    kernel routed packets for the namespace's address out of eth0 to the default gateway."""
    import subprocess

    from benchmarks.support.faults import NetnsError, NetnsLink
    try:
        link = NetnsLink()
    except NetnsError as e:
        pytest.skip(f"no network namespace here ({e})")

    def route():
        r = subprocess.run(["ip", "route", "get", link.guest], capture_output=True, text=True)
        return r.returncode, r.stdout
    with link:
        code, out = route()
        assert code == 0 and link.outer in out
        link.cut()
        code, out = route()
        assert code != 0 or ("via" not in out and link.outer not in out), out  # blackhole: EINVAL
        link.heal()
        code, out = route()
        assert code == 0 and link.outer in out
    routes = subprocess.run(["ip", "route"], capture_output=True, text=True).stdout
    assert link._net.split("/")[0] not in routes  # closing takes the blackhole away too


@pytest.mark.parametrize("kind", ["relay-resume", "relay-drop"])
def test_a_partition_through_a_relay_loses_nothing(tmp_path, kind):
    """Where namespaces are not permitted too: a TCP relay between the device and the router stops
    forwarding (holds the bytes, closes nothing), then forwards them (resume) or resets the
    connection (drop). 3 s here (within zenoh's lease: the transport survives a resume); 10 s
    when the machine cannot run the namespace test, and in ``pathmod bench faults``."""
    from benchmarks.faults import partition_episode
    from benchmarks.support.faults import NetnsError, NetnsLink
    try:
        NetnsLink().close()
        hold = 3.0
    except NetnsError:
        hold = 10.0 if kind == "relay-resume" else 3.0
    r = partition_episode(str(tmp_path), kind, hold=hold, before=1.0, after=2.0)
    _assert_whole(r)
    if kind == "relay-drop":
        assert r["recovered"] > 0, r  # what was in flight when the connection was reset came from history


def test_a_route_that_ends_while_cut_off_loses_nothing(tmp_path):
    """The device's route ends 1 s before the connection is reset (what a late heal does to the
    namespace test on a loaded machine: `ip link set up` waits for the kernel's rtnl lock while a
    namespace is deleted): its end-of-route heartbeat died with the connection, so only the
    heartbeats it repeats while lingering tell the recorder, once reconnected, which tail to fetch."""
    from benchmarks.faults import partition_episode
    r = partition_episode(str(tmp_path), "relay-drop", hold=3.0, before=1.0, after=-1.0)
    _assert_whole(r)
    assert r["recovered"] > 0, r


def test_a_device_that_ends_while_its_router_is_unreachable_waits_to_be_heard(tmp_path):
    """The route ends while cut off, and the router stays unreachable 6 s after the reset: longer
    than the device's 3 s linger. The device (zenoh client) keeps serving its history until it has
    reconnected and a recorder is subscribed again (``--reconnect-wait``), so the recorder fetches
    the tail; it used to exit after its linger with the tail never delivered (issue 23's flaky
    netns test: the device was never heard again after the heal)."""
    from benchmarks.faults import partition_episode
    r = partition_episode(str(tmp_path), "relay-drop", hold=3.0, before=1.0, after=-1.0, refuse=6.0,
                          resume_timeout=15.0)
    _assert_whole(r)
    assert r["recovered"] > 0, r


def test_an_operator_under_a_flood_of_started_episodes_and_a_full_disk_loses_nothing(tmp_path):
    """What ``pathmod bench faults`` measures for issue 23, small: 300 started episodes held open by
    another session, then a full store (tmpfs) from 0.5 s before the operator's stop for 2 s; the
    operator's episode is complete with every sample both times, and the numbers the benchmark
    prints are there."""
    from benchmarks.faults import disk_full_at_end, flood_episodes
    f = flood_episodes(str(tmp_path / "flood"), n=300, seconds=1.0, alones=1)
    assert f["held"] >= 300
    for r in (f["idle"], f["flood"]):
        assert r["status"] == "complete" and r["lost"] == 0 and r["samples"] == r["sent"] > 0, f
        assert r["finalised_s"] > 0 and r["repair_ready_ms"] > 0, f
    try:
        d = disk_full_at_end(str(tmp_path / "disk"), seconds=1.0, full_for=2.0)
    except OSError as e:
        pytest.skip(str(e))
    assert d["status"] == "complete" and d["lost"] == 0 and d["samples"] == d["sent"] > 0, d
    assert d["held"] > 0 and d["disk_full"] >= 1 and d["internal"] == 0, d


def test_the_repair_monopoly_benchmark_serves_the_victim_and_the_whole_flood():
    """``pathmod bench faults``'s repair-queue row, small: six requests that each take their whole
    0.5 s budget from one identity (one over its share of four waiting, so refused ``over_quota``
    and retried), and a victim's repair meanwhile: everything is served in the end."""
    from benchmarks.faults import repair_monopoly
    m = repair_monopoly(6, 0.5)
    assert m["flood_served"] == 6 and m["over_quota"] >= 1, m
    assert m["alone_s"] > 0 and m["flooded_s"] > 0, m


def test_the_history_load_and_descriptor_benchmarks_keep_the_operators_episode(tmp_path):
    """``pathmod bench faults``'s history-query and descriptor rows, small: 120 history queries to
    an operator's device in 0.6 s while it records from another process, through a ``pathmod
    router`` (its 50 a second per link and the device's own limit refuse most), and
    300 started episodes held open in a ``pathmod serve recorder`` child allowed 256 descriptors
    (one per episode ran out at ~993 of 1,000 before: zenoh panicked, status stopped answering):
    the recorder answers, and the operator's episode is complete with every sample both times."""
    from benchmarks.faults import descriptor_flood, history_load
    h = history_load(str(tmp_path / "h"), queries=120, seconds=1.0, alones=1)
    # a limit held: the device's (busy) or the router's (dropped: no reply); some got data
    assert h["asked"] == 120 and h["with_data"] < 120 and h["bytes"] > 0, h
    for r in (h["idle"], h["load"]):
        assert r["status"] == "complete" and r["samples"] == r["sent"] > 0 and r["late_ticks"] is not None, h
    x = descriptor_flood(str(tmp_path / "d"), n=300, nofile=256, seconds=1.0, alones=1)
    assert x["answered_after_flood"] and x["answered_after"] and not x["panicked"], x
    assert x["open_episodes"] == 300 and x["descriptors"] < 256 and x["internal_errors"] == 0, x
    assert x["op"]["status"] == "complete" and x["op"]["samples"] == x["op"]["sent"] > 0, x
