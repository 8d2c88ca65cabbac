"""Several arms live over zenoh, end to end: a scripted device drives both arms of a two-Jaco rig
(one 12-D space, announced as the scene reference ``two_jacos?agent=left/b_1,right/b_1``); a
recorder with its live repair and a repair service, on loopback, load the rig from their scene
directory by that reference. The operator's path makes the grippers meet; the stored live
repair and the service's repair are re-checked by an independent check that counts every MuJoCo
contact touching either arm, arm-arm and self pairs included (tests/independent.py)."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from _recorder_net import recorder_net
from _support import wait_until
from independent import Independent
from pathmod.path import load_path
from pathmod.scenes import load_scene
from pathmod.validity.motion import STRICT_FACTOR, edge_states
from recorder.devices import make_device
from recorder.devices.routes import Route, Waypoint
from recorder.teleop import teleop
from test_agents import ARMS, arm_arm, arm_arm_query, rig_xml


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    d = tmp_path_factory.mktemp("scenes")
    # the MuJoCo checker (FCL on the Jaco's exact meshes is the slow default on arms)
    (d / "two_jacos.xml").write_text(rig_xml('<custom><text name="pathmod_checker" data="mujoco"/></custom>'))
    return d


def clean(scene, states) -> tuple[int, int]:
    """Independent contacts (nodes, strict-grid edge states) of a path: arm-world, arm-arm, self."""
    ind = Independent(scene)
    assert any(scene.model.body(int(scene.model.geom_bodyid[a])).name.split("/")[0]
               != scene.model.body(int(scene.model.geom_bodyid[b])).name.split("/")[0]
               for a, b in ind.self_pairs), "no arm-arm pair in the independent check"
    dense, _ = edge_states(scene.space, states, np.arange(len(states) - 1), (scene.resolution / STRICT_FACTOR,))
    return int(ind.mj_colliding(states).sum()), int(ind.mj_colliding(dense).sum())


def test_two_arms_are_recorded_and_repaired_live_and_by_the_service(rig, tmp_path):
    scene = load_scene(str(rig / "two_jacos.xml"), agent=list(ARMS))
    assert scene.ref == "two_jacos?agent=left/b_1,right/b_1"
    # the query of test_agents (13 rad in all, through the arms' contact) at about the Jaco's
    # joint speed limit (6 s: 0.6 rad/s a joint). The live repair's string-pulling had no bound
    # on its work: this stream cost it 1.9M checks (320 a sample, 8-10 s of checking for 6 s of
    # motion; 2 s of a shorter query took 7-24 s), so the test drove 3.7 rad instead
    a, q, b, _ = arm_arm_query(scene)
    scene = dataclasses.replace(scene, start=a, goal=b)
    route = Route((Waypoint(tuple(a)), Waypoint(tuple(q)), Waypoint(tuple(b))), tight_radius=0.0)
    store = str(tmp_path / "store")
    with recorder_net(store, repair_service=True, replies=True, scene_dir=str(rig), repair_source="raw",
                      recovery_delay=0.01) as net:
        dev = make_device("scripted", scene, seed=1, duration=6.0, route=route)
        sent = teleop(net["dev"], dev, "arms", linger=0.3, feedback=False)["samples"]

        def done():  # live repair, the service's and the timed one (a child process) stored
            eps = [e for e in net["rec"].done.values() if e.get("device") == "arms"]
            return eps if eps and all("live_repair" in e and e.get("repaired") and "timed_error" in e
                                      for e in eps) else None
        got = wait_until(done, 120, 0.05)
        assert got, [(e.get("live_repair"), e.get("repair_error")) for e in net["rec"].done.values()]
        (ep,) = got
    d = os.path.join(store, ep["episode"])
    live = ep["live_repair"]
    assert live.get("error") is None and live["accepted"] and live["strict_valid"], live
    assert live["nodes_in"] == ep["samples"] == sent
    # it kept up: the work within pathmod.streaming's work_per_node (60 checks a sample) and what
    # must be done (the probes, the stretch's repair, the edges kept); 85 a sample when written
    assert live["checks"] <= 120 * live["nodes_in"], live
    assert live["string_pulling"]["skipped_prefix"] > 0, live["string_pulling"]
    # the timed repair loads the rig with both agents too (it said "name the agent" before)
    assert ep["timed_error"] is None and ep["timed"]["valid"], (ep.get("timed_error"), ep.get("timed"))
    rec = load_path(os.path.join(d, "recorded.msgpack"), scene.space)
    assert rec.states.shape[1] == 12
    # the operator drove the grippers into each other: arm-arm contact in the recording
    c = scene.checker("mujoco")
    few = rec.states[::10]  # every 10th of 6,000 samples (the contact lasts hundreds)
    assert any(arm_arm(c, x) for x in few), "the recorded path has no arm-arm contact"
    assert Independent(scene).mj_colliding(few).sum() > 0
    for name in ("live_repaired.msgpack", "repaired.msgpack"):
        path = load_path(os.path.join(d, name), scene.space)
        assert np.allclose(path.states[0], rec.states[0]) and np.allclose(path.states[-1], rec.states[-1]), name
        assert clean(scene, path.states) == (0, 0), name


def test_the_recorder_takes_a_scene_directory(tmp_path):
    """``pathmod serve recorder --scene-dir DIR`` (there was none: a device on a scene of one's
    own got no live repair, no resampling, no timed repair); a missing one is one line, exit 2."""
    from conftest import run_cli
    p = run_cli("serve", "recorder", "--store", tmp_path / "st", "--scene-dir", tmp_path / "nope",
                "-e", "tcp/127.0.0.1:1", timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.strip().splitlines() == [f"pathmod: error: scene directory '{tmp_path / 'nope'}' does not exist"], p.stderr
