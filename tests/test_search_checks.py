"""Searches probe on the checker's grid and keep only what passes both grids (search_checks.py):
a motion that only the strict grid catches is told apart, re-bridged by the bridge, and caught
by the checks of what a stage adds; the default pipeline's result is strict-valid when checked
from scratch by another checker."""

from __future__ import annotations

import numpy as np
import pytest

from pathmod.metrics import evaluate
from pathmod.parts import Context
from pathmod.repair import make_settings, repair
from pathmod.scenes import load_scene
from pathmod.search_checks import Coarse, Strict, edge_keys, new_edges_valid, pairs_valid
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
