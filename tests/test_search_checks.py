"""Searches probe on the checker's grid and keep only what passes both grids (search_checks.py):
a motion that only the strict grid catches is told apart, re-bridged by the bridge, and caught
by the checks of what a stage adds; the default pipeline's result is strict-valid when checked
from scratch by another checker.

(About 450 lines: one grid mechanism per test, sharing the coarse scene, its thin miss and the
from-scratch strict check.)"""

from __future__ import annotations

import numpy as np
import pytest

from pathmod.metrics import evaluate
from pathmod.parts import Context
from pathmod.path import Path
from pathmod.repair import make_settings, repair
from pathmod.scenes import load_scene
from pathmod.search_checks import SPARSE_FACTOR, Coarse, Sparse, Strict, edge_key, edge_keys, new_edges_valid, pairs_valid
from pathmod.standard_parts import strict_valid
from pathmod.strategies.bridge import BridgeParams, _strict
from pathmod.validity.motion import motion_valid, path_motions_valid

from _scenes import gap_wall


def _thin_miss(checker):
    """A motion through gap_wall's wall whose checker-grid states all miss the wall (the grid is
    coarser than the cube plus the wall) but whose strict-grid states do not."""
    for x0 in np.linspace(0.3, 0.7, 81):
        a = np.array([x0, 0, 0, 1, 0, 0, 0])
        b = np.array([x0 + 0.95, 0, 0, 1, 0, 0, 0])
        if Coarse(checker).valid(a, b) and not Strict(checker).valid(a, b):
            return a, b
    return None


@pytest.fixture
def coarse_scene():
    sc = gap_wall()
    return sc, sc.checker(resolution=0.35)  # the cube (0.2) plus the wall (0.1) is 0.3 wide


def test_coarse_probes_miss_what_the_strict_grid_catches(coarse_scene):
    sc, checker = coarse_scene
    got = _thin_miss(checker)
    assert got is not None
    a, b = got
    assert not motion_valid(checker, a, b)
    # pairs: both grids by default, one grid on request; a free pair passes both
    free_a, free_b = np.array([0, 0, 0, 1, 0, 0, 0.0]), np.array([0.5, 0, 0, 1, 0, 0, 0.0])
    assert pairs_valid(checker, [a, free_a], [b, free_b]).tolist() == [False, True]
    assert pairs_valid(checker, [a, free_a], [b, free_b], (checker.resolution,)).tolist() == [True, True]
    assert pairs_valid(checker, np.zeros((0, 7)), np.zeros((0, 7))).shape == (0,)
    # what a stage added is checked on both grids; the edges it kept are not checked again
    mid = (a + b) / 2
    assert not new_edges_valid(checker, np.array([a, mid, b]), np.array([a, b]))
    s0 = checker.stats.states
    assert new_edges_valid(checker, np.array([a, b]), np.array([a, b]))
    assert checker.stats.states == s0
    assert len(edge_keys(np.array([a, mid, b]))) == 2


def test_edge_keys_are_each_edge_s_two_nodes_bytes():
    q = np.random.default_rng(0).normal(size=(5, 7))
    assert edge_keys(q) == [q[i].tobytes() + q[i + 1].tobytes() for i in range(4)]
    assert edge_keys(q[:1]) == [] and edge_keys(q[:0]) == []
    assert edge_key(q[1], q[2]) == edge_keys(q)[1]
    assert edge_key(list(q[1]), q[2].astype(np.float32).astype(float)) == edge_keys(np.array([q[1], q[2].astype(np.float32)]))[0]


def test_a_coarse_bridge_that_fails_the_strict_grid_is_re_bridged(coarse_scene):
    sc, checker = coarse_scene
    a, b = _thin_miss(checker)
    ctx = Context(checker, np.random.default_rng(0), sc.start, sc.goal, None, {})
    nodes, samples, note = _strict(ctx, BridgeParams(), float("inf"), a, b, [], np.zeros((0, 7)))
    assert nodes is not None and note
    chain = np.array([a, *nodes, b])
    assert path_motions_valid(checker, chain).all()


@pytest.mark.parametrize("name, seed", [("walls", 2), ("walls", 6), ("arm_shelf", 2)])
def test_default_result_is_strict_valid_from_scratch(name, seed):
    """The repair's verdicts skip edges they found valid before; a fresh checker, given the
    result alone, agrees that it is valid and strict-valid. (Walls, seed 6: the coarse
    post-processing's path is valid but not strict-valid, so the stages run again.)"""
    sc = load_scene(name)
    rep = repair(sc, sc.original_path(), make_settings(seed=seed))
    assert rep.accepted and rep.result.verdict.strict_valid
    fresh = sc.checker()
    m = evaluate(rep.path, fresh, sc.start, sc.goal)
    assert m.connects and m.colliding_nodes == 0 and m.invalid_edges == 0
    assert strict_valid(rep.path, fresh)
    again = repair(sc, sc.original_path(), make_settings(seed=seed))
    assert np.array_equal(again.path.states, rep.path.states)  # deterministic


def _independently_strict(scene, states, checker) -> bool:
    """No node and no state of the strict grid colliding by ``tests/independent.py`` (MuJoCo's
    own model, none of pathmod's pair tables or C loops)."""
    from independent import Independent
    from pathmod.validity.motion import edge_states, fine_resolution
    inner, _ = edge_states(scene.space, states, np.arange(len(states) - 1), (fine_resolution(checker),))
    return not Independent(scene).mj_colliding(np.concatenate([states, inner])).any()


def _assert_valid_from_scratch(sc, path) -> None:
    """Connected, no colliding node or invalid edge, strict-valid by a fresh checker, and no
    colliding state by ``tests/independent.py``."""
    fresh = sc.checker()
    m = evaluate(path, fresh, sc.start, sc.goal)
    assert m.connects and m.colliding_nodes == 0 and m.invalid_edges == 0 and strict_valid(path, fresh)
    assert _independently_strict(sc, path.states, fresh)


def test_an_input_edge_kept_by_post_processing_that_fails_the_strict_grid_is_bridged(coarse_scene):
    """The node evaluation checks the input's edges on the checker's grid alone (their strict
    grid is deferred); an edge the post-processing keeps and that fails the strict grid is
    bridged after it, so the repair is still strict-valid. (Old code: the strict grid of every
    input edge was checked up front and no ``strict bridge`` ran.)"""
    sc, checker = coarse_scene
    a, b = _thin_miss(checker)  # valid on the checker's grid, through the wall on the strict one
    q = np.array([sc.start, a, b, sc.goal])
    keep_all = make_settings(postprocess=("shortcut",), params={"shortcut": {"greedy": False, "max_steps": 0}})
    rep = repair(sc, Path(q, sc.space), keep_all, checker)
    stages = rep.checks_by_stage()
    assert stages["bridge: nodes"] == 0 and stages["bridge: segments"] == 0  # nothing invalid on its grid
    fix = [r for r in rep.result.postprocess if r["stage"] == "strict bridge"]
    assert len(fix) == 1 and fix[0]["kept"] and fix[0]["bridged"] == 1 and stages["strict bridge"] > 0
    assert rep.accepted and rep.result.verdict.strict_valid
    out = rep.path.states
    assert not any(np.array_equal(out[i], a) and np.array_equal(out[i + 1], b) for i in range(len(out) - 1))
    fresh = sc.checker(resolution=0.35)
    assert strict_valid(rep.path, fresh) and evaluate(rep.path, fresh, sc.start, sc.goal).connects
    assert _independently_strict(sc, out, fresh)
    again = repair(sc, Path(q, sc.space), keep_all, sc.checker(resolution=0.35))
    assert np.array_equal(again.path.states, out)  # deterministic


def _input_strict_cost(scene, states) -> int:
    """The checks the strict grid of the input's edges valid on the checker's grid costs: what
    the node evaluation used to spend on them up front."""
    from pathmod.metrics import known_edges_valid
    from pathmod.validity.motion import fine_resolution
    c = scene.checker()
    keep = {}
    evaluate(Path(states, scene.space), c, keep=keep)
    s0 = c.stats.states
    known_edges_valid(c, states, keep["nodes"], ~keep["edges"], fine_resolution(c))
    return c.stats.states - s0


@pytest.mark.parametrize("name", ["arm_shelf", "cubicles"])
def test_only_the_kept_input_edges_are_checked_on_the_strict_grid(name, shared_dir):
    """Per-stage records of a default repair: the node evaluation spends nothing on the strict
    grid (arm_shelf seed 2: 1,192 checks before; cubicles seed 0: 6,451), and what the final
    verdict and the strict bridge check of the kept edges costs less than that; the result is
    strict-valid by a fresh checker (and by tests/independent.py on MuJoCo's model)."""
    import os
    if name == "cubicles":
        from pathmod.scenes.ompl_app import noisy_path
        sc = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "cubicles.cfg"))
        path, seed = noisy_path(sc, 0), 0
    else:
        sc = load_scene(name)
        path, seed = sc.original_path(), 2
    rep = repair(sc, path, make_settings(seed=seed))
    stages = rep.checks_by_stage()
    up_front = _input_strict_cost(sc, path.states)
    assert up_front > 1000
    assert stages["bridge: nodes"] == 0
    assert stages["final verdict"] + stages.get("strict bridge", 0) < up_front / 2
    assert rep.accepted and rep.result.verdict.strict_valid
    fresh = sc.checker()
    assert strict_valid(rep.path, fresh) and evaluate(rep.path, fresh, sc.start, sc.goal).connects
    if name != "cubicles":  # (independent.py takes convex hulls: not the OMPL.app's triangle meshes)
        assert _independently_strict(sc, rep.path.states, fresh)
    again = repair(sc, path, make_settings(seed=seed))
    assert np.array_equal(again.path.states, rep.path.states)  # deterministic


def test_sparse_chains_leave_the_full_grid_to_the_last_judgement(monkeypatch):
    """In the default pipeline, ``partial-shortcut`` checks a changed chain on the sparse grid
    alone (``Sparse``), the last path's judgement does the rest: arm_shelf seed 2 gives the same
    path, bit for bit, for fewer of that stage's checks than with the full grid too (``Coarse``),
    and the result is strict-valid from scratch."""
    from pathmod import search_checks
    sc = load_scene("arm_shelf")
    rep = repair(sc, sc.original_path(), make_settings(seed=2))
    monkeypatch.setattr(search_checks.Sparse, "chain", search_checks.Coarse.chain)
    full = repair(sc, sc.original_path(), make_settings(seed=2))
    assert np.array_equal(rep.path.states, full.path.states)
    sparse_checks, full_checks = rep.checks_by_stage()["partial-shortcut"], full.checks_by_stage()["partial-shortcut"]
    assert sparse_checks < 0.6 * full_checks  # (1,493 against 4,406)
    fresh = sc.checker()
    assert rep.result.verdict.strict_valid and strict_valid(rep.path, fresh)
    assert _independently_strict(sc, rep.path.states, fresh)


def test_sparse_misses_what_the_checker_grid_catches_and_the_bridge_mends_it():
    """A chain that passes the sparse grid may fail the checker's; when a coarse stage leaves
    such an edge in the last path, it is bridged after the stages (``strict bridge``) instead
    of the whole post-processing being redone strictly. (Old code: no such bridge, the stage
    was discarded.)"""
    sc = gap_wall()
    checker = sc.checker(resolution=0.12)  # sparse grid 0.48: wider than the cube plus the wall
    miss = None
    for x0 in np.linspace(0.3, 0.7, 81):
        a, b = np.array([x0, 0, 0, 1, 0, 0, 0]), np.array([x0 + 0.95, 0, 0, 1, 0, 0, 0])
        sparse = checker.edges_interior_valid(np.array([a, b]), np.arange(1), (SPARSE_FACTOR * checker.resolution,))
        if sparse.all() and not Coarse(checker).chain([a, b]):
            miss = a, b
            break
    assert miss is not None
    a, b = miss

    from pathmod.parts import register as reg

    @reg("postprocess", "test-sparse-hole")
    def _hole(path, ctx):  # a coarse stage that keeps an edge only the sparse grid passed
        from pathmod.search_checks import Sparse
        assert Sparse(ctx.checker, ctx.sparse).chain([a, b])
        return Path(np.array([path.states[0], a, b, path.states[-1]]), path.space)
    try:
        q = np.array([sc.start, [0.2, 0.8, 0, 1, 0, 0, 0], [1.8, 0.8, 0, 1, 0, 0, 0], sc.goal], float)
        rep = repair(sc, Path(q, sc.space), make_settings(postprocess=("test-sparse-hole",)), checker)
    finally:
        from pathmod.parts import REGISTRY
        REGISTRY["postprocess"].pop("test-sparse-hole", None)
    fix = [r for r in rep.result.postprocess if r["stage"] == "strict bridge"]
    assert len(fix) == 1 and fix[0]["kept"] and fix[0]["bridged"] >= 1
    assert rep.result.postprocess[0]["stage"] == "test-sparse-hole" and rep.result.postprocess[0]["kept"]
    assert rep.accepted and rep.result.verdict.strict_valid
    fresh = sc.checker(resolution=0.12)
    assert strict_valid(rep.path, fresh) and evaluate(rep.path, fresh, sc.start, sc.goal).connects
    assert _independently_strict(sc, rep.path.states, fresh)



def test_a_deferred_bridge_that_fails_the_strict_grid_is_bridged_after_post_processing(coarse_scene):
    """With post-processing, a bridge valid on the checker's grid leaves its strict grid to the
    check of what is kept (``defer_strict``): here the bridge is the thin-miss motion itself
    (its two anchors see each other on the checker's grid), kept by a shortcut stage that changes
    nothing, and it is bridged on both grids after it, so the repair is still strict-valid.
    Without ``defer_strict`` the bridge re-bridges it at once, and no ``strict bridge`` runs.
    (Old code: no such parameter.)"""
    from pathmod.validity.motion import edge_states, fine_resolution
    sc, checker = coarse_scene
    a, b = _thin_miss(checker)
    inner, _ = edge_states(sc.space, np.array([a, b]), np.arange(1), (fine_resolution(checker),))
    c = inner[~checker.valid_batch(inner)][0]  # on the strict grid, in the wall: an invalid node
    q = np.array([sc.start, a, c, b, sc.goal])
    assert checker.valid_batch(q).tolist() == [True, True, False, True, True]
    params = {"shortcut": {"greedy": False, "max_steps": 0}, "bridge": {"defer_strict": True}}
    rep = repair(sc, Path(q, sc.space), make_settings(postprocess=("shortcut",), params=params), checker)
    seg = [r for r in rep.result.attempts[0].segments if r.decision == "modify"]
    assert len(seg) == 1 and seg[0].fixed and "re-bridged" not in seg[0].note
    fix = [r for r in rep.result.postprocess if r["stage"] == "strict bridge"]
    assert len(fix) == 1 and fix[0]["kept"] and fix[0]["bridged"] == 1
    assert rep.accepted and rep.result.verdict.strict_valid
    fresh = sc.checker(resolution=0.35)
    assert strict_valid(rep.path, fresh) and evaluate(rep.path, fresh, sc.start, sc.goal).connects
    assert _independently_strict(sc, rep.path.states, fresh)
    again = repair(sc, Path(q, sc.space), make_settings(postprocess=("shortcut",), params=params),
                   sc.checker(resolution=0.35))
    assert np.array_equal(again.path.states, rep.path.states)  # deterministic
    params["bridge"]["defer_strict"] = False  # checked at once: re-bridged inside the bridge
    now = repair(sc, Path(q, sc.space), make_settings(postprocess=("shortcut",), params=params),
                 sc.checker(resolution=0.35))
    seg = [r for r in now.result.attempts[0].segments if r.decision == "modify"]
    assert "re-bridged" in seg[0].note and not any(r["stage"] == "strict bridge" for r in now.result.postprocess)
    assert now.accepted and now.result.verdict.strict_valid


@pytest.mark.parametrize("name, seed", [("arm_shelf", 2), ("pusher_table", 1)])
def test_a_joint_space_bridge_leaves_its_strict_grid_to_the_check_of_what_is_kept(name, seed):
    """On a real arm the default bridge spends no check on its strict grid (``joint_defer_strict``:
    arm_shelf seed 2 20,960 -> 17,805 checks in "bridge: segments", pusher_table seed 1 5,980 -> 2,634), the
    post-processed path is the same, and it is strict-valid from scratch (a fresh checker and
    tests/independent.py)."""
    sc = load_scene(name)
    coarse = {"joint_sparse_search": False}  # the search on the checker's grid, as it was then
    rep = repair(sc, sc.original_path(), make_settings(seed=seed, params={"bridge": coarse}))
    off = repair(sc, sc.original_path(), make_settings(seed=seed, params={"bridge": {**coarse, "joint_defer_strict": False}}))
    saved = off.checks_by_stage()["bridge: segments"] - rep.checks_by_stage()["bridge: segments"]
    assert saved > 2000
    assert rep.result.checks < off.result.checks - 2000
    assert np.array_equal(rep.path.states, off.path.states)  # no kept bridge edge failed its strict grid
    assert rep.accepted and rep.result.verdict.strict_valid
    _assert_valid_from_scratch(sc, rep.path)


def test_resample_keeps_an_edge_whole_where_a_split_node_would_collide(coarse_scene):
    """In the coarse pass with ``sweep`` to come, ``resample`` leaves its splits to the sweep's
    certificate; an edge valid on the checker's grid alone (its strict grid deferred) may hold
    a split node inside the wall, which no certificate detours. Such an edge stays whole.
    (Old code: 2-6 colliding split nodes here, and the whole post-processing redone strictly.)"""
    from pathmod.postprocess import resample
    sc, checker = coarse_scene
    a, b = _thin_miss(checker)
    for spacing in (0.05, 0.1, 0.2):
        ctx = Context(checker, np.random.default_rng(0), params={"spacing": spacing}, coarse=True, later=("sweep",))
        out = resample(Path(np.array([a, b]), sc.space), ctx)
        assert checker.valid_batch(out.states).all()
        assert np.array_equal(out.states, [a, b])
    # an edge free on both grids is still split without checks of its own (the sweep's job)
    free = np.array([[0, 0, 0, 1, 0, 0, 0], [0, 0.9, 0, 1, 0, 0, 0]], float)
    ctx = Context(checker, np.random.default_rng(0), params={"spacing": 0.1}, coarse=True, later=("sweep",))
    assert len(resample(Path(free, sc.space), ctx)) == 10


def test_a_free_body_bridge_before_post_processing_defers_its_strict_grid(coarse_scene):
    """By default (``defer_strict``) a free body's bridge with post-processing to come
    (``Context.lazy``) is checked on the checker's grid and its edges go into
    ``Context.deferred``; without post-processing they are checked on both grids at once.
    (Old code: the free body's bridge checked both grids at once, ``deferred`` stayed empty.)
    The search here probes on the checker's grid (``sparse_search`` off): on the sparse grid it
    steps over this thin wall, and such a bridge is bridged again on both grids instead (the
    test after the next one)."""
    from pathmod.parts import lookup
    from pathmod.strategies.bridge import Bridge
    sc, _ = coarse_scene
    q = sc.space.interpolate(sc.start, sc.goal, np.linspace(0, 1, 21))  # through the wall
    spent = {}
    for lazy in (True, False):
        checker = sc.checker(resolution=0.35)
        deferred = set()
        ctx = Context(checker, np.random.default_rng(3), sc.start, sc.goal, None, {}, scene=sc, deferred=deferred,
                      lazy=lazy, verified=set())
        ctx.states = q
        ctx.report = lookup("node_evaluator", "collision-and-strict-edges")(q, ctx)
        ctx.segments = lookup("segmenter", "invalid-runs-and-edges")(ctx.report, ctx)
        seg = next(s for s in ctx.segments if s.kind == "invalid")
        s0 = checker.stats.states
        out = Bridge({"sparse_search": False}).modify(seg, ctx)
        spent[lazy] = checker.stats.states - s0
        assert out.fixed
        chain = np.vstack([q[seg.before], out.states, q[seg.after]])
        keys = edge_keys(chain)
        if lazy:
            assert all(k in deferred for k in keys)
            assert Coarse(checker).chain(chain)
        else:
            assert not (set(keys) & deferred) and path_motions_valid(checker, chain).all()
    assert spent[True] < spent[False]


def test_a_shortcut_jump_on_the_sparse_grid_that_fails_the_full_one_is_bridged(coarse_scene):
    """``sparse_jumps``: the shortcut stage's probes and greedy jumps pass on the sparse grid
    alone, the full grid left to the judgement of the last path, which bridges a kept edge that
    fails it. Here the greedy jump from the start to the node after the gap misses the wall on
    the sparse grid and hits it on the checker's: kept by the stage, bridged after it, and the
    repair is strict-valid (a fresh checker, tests/independent.py), deterministically; without
    ``sparse_jumps`` the jump backs off and no ``strict bridge`` runs. (Old code: no such
    parameter.)"""
    sc, checker = coarse_scene
    pose = lambda x, y: np.array([x, y, 0, 1, 0, 0, 0.0])  # noqa: E731
    q = np.array([sc.start, pose(0.3, 0), pose(0.7, 0.8), pose(1.3, 0.8), pose(1.7, 0), sc.goal])  # through the gap
    assert strict_valid(Path(q, sc.space), checker)
    assert Sparse(checker, set()).chain(q[[1, 4]]) and not Coarse(checker).valid(q[1], q[4])
    settings = lambda on: make_settings(postprocess=("shortcut",),  # noqa: E731
                                        params={"shortcut": {"sparse_jumps": on, "max_steps": 0}})
    rep = repair(sc, Path(q, sc.space), settings(True), checker)
    fix = [r for r in rep.result.postprocess if r["stage"] == "strict bridge"]
    assert len(fix) == 1 and fix[0]["kept"] and fix[0]["bridged"] == 1
    assert rep.accepted and rep.result.verdict.strict_valid
    fresh = sc.checker(resolution=0.35)
    assert strict_valid(rep.path, fresh) and evaluate(rep.path, fresh, sc.start, sc.goal).connects
    assert _independently_strict(sc, rep.path.states, fresh)
    again = repair(sc, Path(q, sc.space), settings(True), sc.checker(resolution=0.35))
    assert np.array_equal(again.path.states, rep.path.states)  # deterministic
    off = repair(sc, Path(q, sc.space), settings(False), sc.checker(resolution=0.35))
    assert off.accepted and off.result.verdict.strict_valid
    assert not any(r["stage"] == "strict bridge" for r in off.result.postprocess)


@pytest.mark.parametrize("name, seed", [("pusher_table", 1), ("jaco_shelf", 1)])
def test_a_joint_space_shortcut_leaves_its_full_grid_to_the_check_of_what_is_kept(name, seed):
    """On a real arm the default shortcut stage probes and jumps on the sparse grid alone
    (``joint_sparse_jumps``): fewer checks in that stage, and the result strict-valid from
    scratch (a fresh checker and tests/independent.py)."""
    sc = load_scene(name)
    rep = repair(sc, sc.original_path(), make_settings(seed=seed))
    off = repair(sc, sc.original_path(), make_settings(seed=seed, params={"shortcut": {"joint_sparse_jumps": False}}))
    assert rep.checks_by_stage()["shortcut"] < 0.6 * off.checks_by_stage()["shortcut"]
    assert rep.result.checks < off.result.checks
    assert rep.path.length() <= 1.01 * off.path.length()
    assert rep.accepted and rep.result.verdict.strict_valid
    _assert_valid_from_scratch(sc, rep.path)


def test_a_sparse_search_whose_bridge_fails_the_checkers_grid_is_bridged_again(coarse_scene):
    """``sparse_search``: the bridge's search probes on the sparse grid; what it finds is checked
    on the checker's grid and an edge that fails there is bridged again on both grids. Here the
    anchors see each other on the sparse grid through the wall (the checker's grid hits it):
    re-bridged, and the repair is strict-valid (a fresh checker, tests/independent.py),
    deterministically. (Old code: no such parameter.)"""
    sc, checker = coarse_scene
    pose = lambda x, y: np.array([x, y, 0, 1, 0, 0, 0.0])  # noqa: E731
    q = np.array([sc.start, pose(0.3, 0), pose(1.0, 0), pose(1.7, 0), sc.goal])  # node 2 in the wall
    assert checker.valid_batch(q).tolist() == [True, True, False, True, True]
    assert Sparse(checker, set()).chain(q[[1, 3]]) and not Coarse(checker).valid(q[1], q[3])
    settings = make_settings(postprocess=("shortcut",),
                             params={"bridge": {"sparse_search": True}, "shortcut": {"max_steps": 0}})
    rep = repair(sc, Path(q, sc.space), settings, checker)
    seg = [r for r in rep.result.attempts[0].segments if r.decision == "modify"]
    assert len(seg) == 1 and seg[0].fixed and "re-bridged" in seg[0].note
    assert rep.accepted and rep.result.verdict.strict_valid
    fresh = sc.checker(resolution=0.35)
    assert strict_valid(rep.path, fresh) and evaluate(rep.path, fresh, sc.start, sc.goal).connects
    assert _independently_strict(sc, rep.path.states, fresh)
    again = repair(sc, Path(q, sc.space), settings, sc.checker(resolution=0.35))
    assert np.array_equal(again.path.states, rep.path.states)  # deterministic


@pytest.mark.parametrize("name, seed", [("arm_shelf", 2), ("jaco_shelf", 1)])
def test_a_joint_space_bridge_searches_on_the_sparse_grid(name, seed):
    """On a real arm the default bridge's search probes on the sparse grid
    (``joint_sparse_search``): arm_shelf seed 2 and jaco_shelf seed 1 spend under 0.6x the
    checks in "bridge: segments", and the result is strict-valid from scratch (a fresh checker
    and tests/independent.py), about as long."""
    sc = load_scene(name)
    rep = repair(sc, sc.original_path(), make_settings(seed=seed))
    off = repair(sc, sc.original_path(), make_settings(seed=seed, params={"bridge": {"joint_sparse_search": False}}))
    assert rep.checks_by_stage()["bridge: segments"] < 0.6 * off.checks_by_stage()["bridge: segments"]
    assert rep.result.checks < off.result.checks
    assert rep.path.length() <= 1.05 * off.path.length()
    assert rep.accepted and rep.result.verdict.strict_valid
    _assert_valid_from_scratch(sc, rep.path)


def test_the_free_body_on_triangle_meshes_searches_8x_sparser(shared_dir, monkeypatch):
    """On an OMPL.app problem (FCL between triangle meshes: contacts are estimates) the default
    bridge's search probes every 8x the checker's resolution (``mesh_sparse_factor``), and the
    repair is strict-valid from scratch and deterministic; on a MuJoCo scene the free body's
    search probes every 4x (``sparse_search``, as the joint-space search does). (Old code: no
    factor, the checker's grid on both.)"""
    import os
    from pathmod import search_checks
    from pathmod.scenes.ompl_app import noisy_path
    from pathmod.strategies import bridge
    made = []

    class Spy(search_checks.SparseSearch):
        def __init__(self, checker, factor=SPARSE_FACTOR):
            super().__init__(checker, factor)
            made.append(self.res / checker.resolution)
    monkeypatch.setattr(bridge, "SparseSearch", Spy)
    sc = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "Easy.cfg"))
    path = noisy_path(sc, 0)
    rep = repair(sc, path, make_settings(seed=0))
    assert made and set(made) == {8.0}
    assert rep.accepted and rep.result.verdict.strict_valid
    fresh = sc.checker()
    assert strict_valid(rep.path, fresh) and evaluate(rep.path, fresh, sc.start, sc.goal).connects
    again = repair(sc, path, make_settings(seed=0))
    assert np.array_equal(again.path.states, rep.path.states)  # deterministic
    made.clear()
    walls = load_scene("walls")
    assert repair(walls, walls.original_path(), make_settings(seed=0)).accepted and set(made) == {SPARSE_FACTOR}
    # and the factor's grid is what is walked: a free motion costs its sparse grid's states
    checker = sc.checker()
    a, b = path.states[0], path.states[1]
    s0 = checker.stats.states
    search_checks.SparseSearch(checker, 8).last_valid(a, b)
    assert checker.stats.states - s0 <= checker.segments(a, b, 8 * checker.resolution)
