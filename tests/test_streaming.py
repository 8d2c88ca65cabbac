"""Streaming repair (pathmod.streaming, pathmod.stringpull): against batch repair on the built-in
scenes and a scripted operator's recording, a stop in the middle of a stretch's repair, paths that
start or end inside an obstacle, trivial inputs, bad input and determinism."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from pathmod.parts import Context
from pathmod.path import Path, arc_lengths, resample
from pathmod.repair import repair, make_settings
from pathmod.scenes import load_scene
from pathmod.streaming import StreamingRepairer, StreamingSettings, stream_repair
from pathmod.standard_parts import strict_path


# finish's polish stops at ``finish_budget`` (0.5 s), a safety net that a loaded 2-core machine
# nears (walls' finish took up to 0.45 s beside two busy loops): the same-path tests lift it, as
# a path that depends on the machine's speed is not what they are about
UNCUT = 60.0


def dense(scene, q: np.ndarray, n: int) -> np.ndarray:
    """About ``n`` nodes evenly spaced along the polyline ``q`` (a densely sampled device)."""
    return resample(q, scene.space, arc_lengths(q, scene.space)[-1] / (n - 1))


def strict_ok(scene, path: Path, start, goal) -> bool:
    """The benchmarks' test: the strict path evaluator (every node and edge valid at the checker's
    resolution and 4x finer), from ``start`` to ``goal``, with a fresh checker."""
    ctx = Context(scene.checker(), np.random.default_rng(0), np.asarray(start), np.asarray(goal))
    return strict_path(path, ctx).accepted


def batch(scene, states, seed=3):
    return repair(scene, Path(states, scene.space), make_settings(seed=seed), query="path")


@pytest.mark.parametrize("name", ["walls", "hook_rigid", "narrow"])
def test_streaming_agrees_with_batch_on_dense_originals(name):
    scene = load_scene(name)
    q = dense(scene, scene.original_path().states, 4000)
    b = batch(scene, q)
    r = stream_repair(scene, q, StreamingSettings(seed=3), batch=37)
    assert b.accepted and b.result.verdict.strict_valid
    assert r.accepted and r.strict_valid and not r.reasons
    assert strict_ok(scene, r.path, q[0], q[-1])  # re-checked from scratch, not taken from the result
    assert r.path.length() <= 1.1 * b.path.length()
    assert all(s["accepted"] for s in r.stretches) and len(r.stretches) >= 1
    assert r.nodes_in == len(q)


def test_streaming_agrees_with_batch_on_a_scripted_recording():
    from recorder.devices.scripted import simulate
    from recorder.devices.routes import route_for
    scene = load_scene("walls")
    q, _ = simulate(route_for(scene), scene.space, 1e-3, 6.0, seed=4)  # 6 s at 1 kHz
    b = batch(scene, q)
    r = stream_repair(scene, q, StreamingSettings(seed=3), batch=20)
    assert b.accepted and r.accepted and r.strict_valid
    assert strict_ok(scene, r.path, q[0], q[-1])
    assert r.path.length() <= 1.1 * b.path.length()
    assert len(r.path) < len(q) / 20  # the committed prefix stays compact


def test_a_polish_keeps_the_edge_settled_ahead_of_time_only_if_it_passed():
    """The puller settles the edge from the anchor to the last visible probe ahead of time, on
    the probes' grid alone; a polish that joins the anchor to that node keeps the edge only if
    its settling passed (else the stages run again checking everything). Here (a scripted Walls
    recording, the bridge searching on the sparse grid) the polish joined the start to a node
    over a failed one: the final path's first edge failed the strict re-check and the stream
    was not accepted. (Old code: the polish kept it whatever its settling said.)"""
    from recorder.devices.scripted import simulate
    from recorder.devices.routes import route_for
    scene = load_scene("walls")
    q, _ = simulate(route_for(scene), scene.space, 1e-3, 6.0, seed=4)
    r = stream_repair(scene, q, StreamingSettings(seed=3, params={"bridge": {"sparse_search": True}}), batch=20)
    assert r.accepted and r.strict_valid and not r.reasons
    assert strict_ok(scene, r.path, q[0], q[-1])


def test_same_seed_same_path_however_the_stream_is_cut():
    scene = load_scene("walls")
    q = dense(scene, scene.original_path().states, 3000)
    a = stream_repair(scene, q, StreamingSettings(seed=5, finish_budget=UNCUT), batch=1000)
    b = stream_repair(scene, q, StreamingSettings(seed=5, finish_budget=UNCUT), batch=7)
    assert np.array_equal(a.path.states, b.path.states)
    assert [(s["lo"], s["hi"], s["to"]) for s in a.stretches] == [(s["lo"], s["hi"], s["to"]) for s in b.stretches]


def test_a_stop_while_a_stretch_is_being_repaired_waits_for_it_and_completes_the_path():
    scene = load_scene("walls")
    q = dense(scene, scene.original_path().states, 3000)
    rep = StreamingRepairer(scene, StreamingSettings(seed=1))
    cut = int(np.searchsorted(q[:, 0], 4.2))  # past the first wall (x=2.5) and the stretch's slack
    assert scene.checker().is_valid(q[cut - 1])
    feeder = threading.Thread(target=rep.extend, args=(q[:cut],))
    feeder.start()
    assert rep.repairing.wait(60)  # the feeder thread is inside the stretch's repair now
    r = rep.finish()  # the operator stops: waits for that repair, then repairs the tail
    feeder.join()
    assert r.stretches and r.stretches[0]["accepted"]
    assert r.accepted and strict_ok(scene, r.path, q[0], q[cut - 1])
    assert np.allclose(r.path.states[-1], q[cut - 1])  # nothing after the stop, nothing lost before


def test_a_stop_inside_a_colliding_run_repairs_the_tail_to_the_goal():
    scene = load_scene("walls")
    q = dense(scene, scene.original_path().states, 3000)
    rep = StreamingRepairer(scene, StreamingSettings(seed=2))
    nodes = scene.checker().valid_batch(q)
    inside = int(np.flatnonzero(~nodes)[-1]) - 10  # inside the last wall
    rep.extend(q[:inside])
    r = rep.finish(goal=scene.goal)
    assert r.stretches[-1]["tail"] and r.stretches[-1]["accepted"]
    assert r.accepted and strict_ok(scene, r.path, scene.start, scene.goal)


def test_a_recording_that_ends_inside_an_obstacle_ends_at_its_last_valid_node():
    scene = load_scene("walls")
    q = dense(scene, scene.original_path().states, 3000)
    nodes = scene.checker().valid_batch(q)
    first_bad = int(np.flatnonzero(~nodes)[0])
    end = first_bad + 20  # stops inside the first wall
    r = stream_repair(scene, q[:end], StreamingSettings(seed=1))
    assert not r.accepted and any("ends inside an obstacle" in x for x in r.reasons)
    assert np.allclose(r.path.states[-1], q[first_bad - 1])
    assert strict_ok(scene, r.path, q[0], q[first_bad - 1])  # what it returns is still strict-valid
    assert not batch(scene, q[:end]).accepted  # batch repair cannot do better: its goal collides


def test_a_recording_that_starts_inside_an_obstacle_starts_at_its_first_valid_node():
    scene = load_scene("walls")
    q = dense(scene, scene.original_path().states, 3000)
    nodes = scene.checker().valid_batch(q)
    bad = np.flatnonzero(~nodes)
    start = bad[0] + 5
    first_good = start + int(np.flatnonzero(nodes[start:])[0])
    r = stream_repair(scene, q[start:], StreamingSettings(seed=1))
    assert not r.accepted and any("starts inside an obstacle" in x for x in r.reasons)
    assert np.allclose(r.path.states[0], q[first_good])
    assert strict_ok(scene, r.path, q[first_good], q[-1])


def test_empty_and_one_node_input():
    scene = load_scene("walls")
    r = StreamingRepairer(scene).finish()
    assert len(r.path) == 0 and not r.accepted and r.reasons == ["empty path"]
    rep = StreamingRepairer(scene)
    rep.extend(scene.start)  # one configuration, not a k x dim array
    r = rep.finish()
    assert len(r.path) == 1 and r.accepted and np.allclose(r.path.states[0], scene.start)
    rep = StreamingRepairer(scene)
    rep.extend(np.zeros((0, 7)))
    assert not rep.finish().accepted


def test_one_node_inside_an_obstacle_gives_nothing_valid():
    scene = load_scene("walls")
    q = scene.original_path().states
    inside = q[~scene.checker().valid_batch(q)][0]
    rep = StreamingRepairer(scene)
    rep.extend(inside)
    r = rep.finish()
    assert len(r.path) == 0 and not r.accepted and "no valid node" in r.reasons[0]


def test_bad_input_is_a_clear_error_and_leaves_the_stream_as_it_was():
    scene = load_scene("walls")
    q = dense(scene, scene.original_path().states, 500)
    rep = StreamingRepairer(scene)
    rep.extend(q[:100])
    bad = q[100:110].copy()
    bad[3, 1] = np.nan
    for junk, words in ((bad, "NaN"), (np.zeros((4, 3)), "dimension"), ("garbage", "numbers|shape"), (np.zeros((2, 2, 7)), "shape")):
        with pytest.raises(ValueError, match=words):
            rep.extend(junk)
    assert len(rep) == 100
    rep.extend(q[100:])
    r = rep.finish()
    assert r.accepted and np.allclose(r.path.states[-1], q[-1])
    with pytest.raises(ValueError, match="after finish"):
        rep.extend(q[:1])
    assert rep.finish() is r  # a second call returns the same result


def test_settings_are_checked():
    with pytest.raises(ValueError):
        StreamingSettings(slack=0)
    with pytest.raises(ValueError, match="unknown"):
        StreamingSettings(polish=("no-such-stage",))
    with pytest.raises(ValueError, match="unknown"):
        StreamingSettings(methods=("no-such-strategy",))
    with pytest.raises(ValueError, match="unknown"):
        StreamingSettings(prefix_polish=("shortcut", "no-such-stage"))
    with pytest.raises(ValueError, match="lookahead"):
        StreamingSettings(lookahead=-1)
    with pytest.raises(ValueError, match="finish_chord"):
        StreamingSettings(finish_chord=-0.1)


def test_an_ompl_app_mesh_problem_checked_with_fcl(shared_dir):
    """A model nobody here wrote: OMPL.app's Easy problem (meshes, FCL), its noisy path densified
    (large turns of the body while it drifts). Both strict-valid, and the streaming path no longer
    than 1.1x batch's: the string-puller's anchors keep the recording's turns, which the prefix
    polish (relax) and the junction at finish (the whole short path, now that its end is known)
    take out."""
    import os
    pytest.importorskip("trimesh")
    from pathmod.scenes.ompl_app import noisy_path
    scene = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "Easy.cfg"))
    q = dense(scene, noisy_path(scene, 0).states, 3000)
    b = batch(scene, q)
    r = stream_repair(scene, q, StreamingSettings(seed=3))
    assert r.stretches and b.accepted and r.accepted and r.strict_valid
    assert strict_ok(scene, r.path, q[0], q[-1])
    assert r.path.length() <= 1.1 * b.path.length()  # 0.99x when written (2.7x before the prefix polish)


@pytest.mark.parametrize("seed", [1, 14])
def test_ompl_app_easy_a_recording_that_passed_the_opening_turned_is_no_longer_than_batch(shared_dir, seed):
    """The benchmark's Easy row, its seeds that failed (1.73x and 1.46x batch): the recording
    passes the wall's opening with the body turned 110-120 degrees, the string keeps the turn and
    no shortcut between points of it takes it out. finish weighs the chord from start to goal,
    repaired like a stretch (``finish_chord``): about the shortest path (200), 0.74x and 1.00x
    batch when written. As the benchmark: 3000 nodes in 64-node batches, the same seed."""
    import os
    pytest.importorskip("trimesh")
    from pathmod.scenes.ompl_app import noisy_path
    scene = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "Easy.cfg"))
    q = dense(scene, noisy_path(scene, seed).states, 3000)
    b = batch(scene, q, seed)
    r = stream_repair(scene, q, StreamingSettings(seed=seed), batch=64)
    assert b.accepted and r.accepted and r.strict_valid and strict_ok(scene, r.path, q[0], q[-1])
    assert r.path.length() <= 1.1 * b.path.length()
    off = stream_repair(scene, q, StreamingSettings(seed=seed, finish_chord=None), batch=64)
    assert off.accepted and r.path.length() < off.path.length()  # the chord is what shortened it


@pytest.fixture(scope="module")
def arm_recording():
    """6 s of the scripted arm operator on arm_shelf at 1 kHz with collision feedback: the proxy
    stream, as the recorder repairs it."""
    from benchmarks.feedback import operate
    scene = load_scene("arm_shelf")
    _, proxy = operate(scene, 2, 6.0, True)
    return scene, proxy


def test_streaming_on_a_jointed_arm_is_no_longer_than_batch(arm_recording):
    """The arm's visible stretches are long (a few anchors in a recording), and the corners
    between them were left uncut (1.10x batch's at 60 s): the prefix polish while recording and
    the junction at finish cut them."""
    scene, q = arm_recording
    b = batch(scene, q)
    r = stream_repair(scene, q, StreamingSettings(seed=3), batch=50)
    assert b.accepted and r.accepted and r.strict_valid
    assert strict_ok(scene, r.path, q[0], q[-1])
    assert r.path.length() <= 1.1 * b.path.length()  # 0.70x when written


def test_the_prefix_polish_runs_while_recording_and_is_cut_independent(arm_recording):
    scene, q = arm_recording
    rep = StreamingRepairer(scene, StreamingSettings(seed=4, finish_budget=UNCUT))
    for i in range(0, len(q), 333):
        rep.extend(q[i:i + 333])
    assert rep._puller.stats["prefix_polishes"] >= 2  # before finish: the work left at stop is the tail
    a = rep.finish()
    b = stream_repair(scene, q, StreamingSettings(seed=4, finish_budget=UNCUT), batch=17)
    assert np.array_equal(a.path.states, b.path.states)


def test_the_work_bound_skips_polishing_alike_however_the_stream_is_cut(arm_recording):
    """``work_per_node``: polishes, prefix polishes and edges settled ahead of time are skipped
    while the checks spent exceed the bound per chain node (decided by counts of nodes and checks,
    never of seconds), so the same stream gives the same path however it is cut, still
    strict-valid, for fewer checks than without the bound."""
    scene, q = arm_recording
    tight = StreamingSettings(seed=4, finish_budget=UNCUT, work_per_node=3.0)
    a = stream_repair(scene, q, tight, batch=333)
    b = stream_repair(scene, q, tight, batch=17)
    assert np.array_equal(a.path.states, b.path.states) and a.pulling == b.pulling
    assert a.pulling["skipped_prefix"] > 0 and a.pulling["skipped_polishes"] > 0, a.pulling
    assert a.accepted and a.strict_valid and strict_ok(scene, a.path, q[0], q[-1])
    free = stream_repair(scene, q, StreamingSettings(seed=4, finish_budget=UNCUT, work_per_node=0), batch=50)
    assert not any(v for k, v in free.pulling.items() if k.startswith("skipped")), free.pulling
    assert a.pulling["checks"] < free.pulling["checks"]
    assert a.summary()["string_pulling"] == a.pulling and a.summary()["checks"] == a.checks
