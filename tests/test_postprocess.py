"""Post-processing stages: never make a valid path invalid, shorten where they should, are
deterministic; the generic modifier discards a stage that breaks a path; quality measures."""

from __future__ import annotations

import numpy as np
import pytest

from pathmod.modifier import ModifierSettings, modify, register
from pathmod.modifier import Context, lookup
from pathmod.standard_parts import strict_valid
from pathmod.path import Path
from pathmod.quality import Clearance, quality, smoothness
from pathmod.validity.motion import path_motions_valid

from _scenes import gap_wall

STAGES = ["shortcut", "partial-shortcut", "reduce-vertices", "smooth", "relax", "resample"]


def _around_the_wall(sc, n_per_leg=15, jitter=0.0, seed=0):
    """A valid zig-zag path through the gap: start -> before the gap -> through it -> goal."""
    rng = np.random.default_rng(seed)
    way = np.array([sc.start, [0.6, 0.8, 0, 1, 0, 0, 0], [1.4, 0.8, 0, 1, 0, 0, 0], sc.goal], float)
    legs = [sc.space.interpolate(a, b, np.linspace(0, 1, n_per_leg))[:-1] for a, b in zip(way[:-1], way[1:])]
    q = np.vstack(legs + [way[-1:]])
    q[1:-1, :2] += rng.normal(0, jitter, size=(len(q) - 2, 2))
    return q


def _ctx(checker, sc, seed=0, params=None):
    return Context(checker, np.random.default_rng(seed), sc.start, sc.goal, None, params or {})


@pytest.fixture(scope="module")
def setup():
    sc = gap_wall()
    checker = sc.checker()
    q = _around_the_wall(sc, jitter=0.03)
    assert path_motions_valid(checker, q).all(), "the test path must start valid"
    return sc, checker, Path(q, sc.space)


@pytest.mark.parametrize("stage", STAGES)
def test_stage_keeps_a_valid_path_valid_and_strict(setup, stage):
    sc, checker, path = setup
    out = lookup("postprocess", stage)(path, _ctx(checker, sc))
    assert len(out) >= 2
    assert np.allclose(out.states[0], path.states[0]) and np.allclose(out.states[-1], path.states[-1])
    assert path_motions_valid(checker, out.states).all()
    assert strict_valid(out, checker)


@pytest.mark.parametrize("stage", ["shortcut", "partial-shortcut", "reduce-vertices", "relax"])
def test_shortening_stages_do_not_lengthen(setup, stage):
    sc, checker, path = setup
    out = lookup("postprocess", stage)(path, _ctx(checker, sc))
    assert out.length() <= path.length() + 1e-9


def test_shortcut_shortens_a_jittery_path_and_cannot_cut_through_the_wall(setup):
    sc, checker, path = setup
    out = lookup("postprocess", "shortcut")(path, _ctx(checker, sc))
    assert out.length() < 0.95 * path.length()
    assert len(out) < len(path)
    # the straight line start -> goal is blocked: the result still goes through the gap
    assert out.states[:, 1].max() > 0.6


@pytest.mark.parametrize("stage", STAGES)
def test_stage_is_deterministic(setup, stage):
    sc, checker, path = setup
    a = lookup("postprocess", stage)(path, _ctx(checker, sc, seed=5))
    b = lookup("postprocess", stage)(path, _ctx(checker, sc, seed=5))
    assert np.array_equal(a.states, b.states)


def test_relax_unwinds_a_turned_wrist_as_far_as_the_wall_allows():
    """Through the gap with the body turned by 3 rad in it (a noisy recording's rotation): relax
    turns it back toward its neighbours' rotation (the identity) and moves the nodes toward the
    lines between their neighbours only as far as the wall allows."""
    from pathmod.space import quat_angle, quat_from_rotvec
    sc = gap_wall()
    checker = sc.checker()
    turned = np.concatenate([[1.0, 0.8, 0.0], quat_from_rotvec(np.array([0.0, 0.0, 3.0]))])
    q = np.array([sc.start, [0.6, 0.8, 0, 1, 0, 0, 0], turned, [1.4, 0.8, 0, 1, 0, 0, 0], sc.goal], float)
    assert path_motions_valid(checker, q).all()
    out = lookup("postprocess", "relax")(Path(q, sc.space), _ctx(checker, sc))
    assert strict_valid(out, checker) and len(out) == len(q)
    assert out.length() < 0.8 * Path(q, sc.space).length()
    assert quat_angle(out.states[2:3, 3:], q[0:1, 3:])[0] < 0.5  # unwound (from 3 rad)
    assert out.states[2, 1] > 0.55  # still through the gap (y in [0.6, 1] minus the body's size)


def test_smooth_rounds_corners(setup):
    sc, checker, path = setup
    short = lookup("postprocess", "shortcut")(path, _ctx(checker, sc))
    sm = lookup("postprocess", "smooth")(short, _ctx(checker, sc))
    assert len(sm) > len(short) and sm.length() <= short.length() + 1e-9
    # the sharpest turn is gentler (OMPL's smoothness sum itself grows with the node count)
    def sharpest(q):
        v = np.diff(q[:, :3], axis=0)
        v = v[np.linalg.norm(v, axis=1) > 1e-9]
        c = np.sum(v[:-1] * v[1:], axis=1) / np.linalg.norm(v[:-1], axis=1) / np.linalg.norm(v[1:], axis=1)
        return np.arccos(np.clip(c, -1, 1)).max()
    assert sharpest(sm.states) < sharpest(short.states)


def test_resample_spacing(setup):
    sc, checker, path = setup
    short = lookup("postprocess", "shortcut")(path, _ctx(checker, sc))
    out = lookup("postprocess", "resample")(short, _ctx(checker, sc, params={"spacing": 0.1}))
    assert out.edge_lengths().max() <= 0.15 + 1e-9
    assert len(out) > len(short)


def test_resample_without_split_checks_splits_a_blocked_edge_and_checks_nothing(setup):
    sc, checker, _ = setup
    blocked = Path(np.array([sc.start, sc.goal]), sc.space)  # straight through the wall
    kept = lookup("postprocess", "resample")(blocked, _ctx(checker, sc, params={"spacing": 0.1}))
    assert len(kept) == 2  # its parts fail the check: the edge stays whole
    before = checker.stats.states
    split = lookup("postprocess", "resample")(blocked, _ctx(checker, sc, params={"spacing": 0.1, "check_splits": False}))
    assert len(split) > 2 and checker.stats.states == before  # the caller's strict check decides
    assert not strict_valid(split, checker)


def test_coarse_resample_leaves_its_splits_to_the_sweep_that_follows(setup):
    """In the coarse pass, with ``sweep`` still to come on a checker that measures distance, the
    parts of a split edge are not checked (the certificate proves them free or detours them);
    without a sweep to come they are, and the default pipeline's result stays valid and
    strict-valid either way."""
    sc, checker, path = setup
    assert checker.supports_distance
    short = lookup("postprocess", "shortcut")(path, _ctx(checker, sc))
    sweeping = Context(checker, np.random.default_rng(0), sc.start, sc.goal, params={"spacing": 0.1}, scene=sc,
                       coarse=True, later=("sweep",))
    c0 = checker.stats.states
    a = lookup("postprocess", "resample")(short, sweeping)
    c1 = checker.stats.states
    alone = Context(checker, np.random.default_rng(0), sc.start, sc.goal, params={"spacing": 0.1}, scene=sc,
                    coarse=True)
    b = lookup("postprocess", "resample")(short, alone)
    assert np.array_equal(a.states, b.states) and len(a) > len(short)
    assert c1 - c0 < (checker.stats.states - c1) / 4  # the merges' checks only
    swept = lookup("postprocess", "sweep")(a, Context(checker, np.random.default_rng(0), sc.start, sc.goal, scene=sc))
    assert strict_valid(swept, checker) and path_motions_valid(checker, swept.states).all()


def test_unknown_stage_parameter_is_an_error(setup):
    sc, checker, path = setup
    with pytest.raises(ValueError, match="unknown parameter"):
        lookup("postprocess", "shortcut")(path, _ctx(checker, sc, params={"bogus": 1}))


@pytest.mark.parametrize("n", [0, 1, 2])
def test_stages_on_tiny_paths(n):
    sc = gap_wall()
    checker = sc.checker()
    q = sc.space.interpolate(sc.start, np.array([0.5, 0, 0, 1, 0, 0, 0]), np.linspace(0, 1, n)) if n else np.zeros((0, 7))
    for stage in STAGES:
        out = lookup("postprocess", stage)(Path(q, sc.space), _ctx(checker, sc))
        assert len(out) == n or (stage == "resample" and len(out) > n)  # resample splits the long edge
        if n:
            assert np.allclose(out.states[[0, -1]], q[[0, -1]])


@register("postprocess", "test-break")
def _breaker(path, ctx):
    """A broken stage: replaces the path by the straight (blocked) line."""
    return Path(np.array([path.states[0], path.states[-1]]), path.space)


def test_modifier_discards_a_stage_that_breaks_the_path(setup):
    sc, checker, path = setup
    s = ModifierSettings(strategies=("bridge",), postprocess=("test-break", "shortcut"))
    r = modify(path, checker, s, sc.start, sc.goal)
    assert r.accepted
    assert r.postprocess[0]["stage"] == "test-break" and r.postprocess[0]["kept"] is False
    assert r.postprocess[1]["kept"] is True
    assert r.verdict.metrics.invalid_edges == 0


def test_smoothness_definition():
    sc = gap_wall()
    straight = Path(sc.space.interpolate(sc.start, sc.goal, np.linspace(0, 1, 5)), sc.space)
    corner = Path(np.array([sc.start, [1, 0.5, 0, 1, 0, 0, 0], sc.goal], float), sc.space)
    assert smoothness(straight) == pytest.approx(0.0, abs=1e-9)
    # one turn: angle pi - acos(...), k = 2 angle / (a + b)
    a = b = np.hypot(1, 0.5)
    angle = np.pi - np.arccos((a * a + b * b - 4) / (2 * a * b))
    assert smoothness(corner) == pytest.approx((2 * angle / (a + b)) ** 2)


def test_clearance_sign_and_report():
    sc = gap_wall()
    c = Clearance(sc)
    free = np.array([0, 0, 0, 1, 0, 0, 0], float)  # 0.85 from the wall's face minus the cube
    inside = np.array([1, 0, 0, 1, 0, 0, 0], float)
    # the MuJoCo checker's distance: a lower bound, GJK's tolerance (1e-6) below the measure
    assert 1.0 - 0.05 - 0.1 - 2e-6 <= c.at(free) <= 1.0 - 0.05 - 0.1
    assert c.at(inside) < 0
    q = quality(sc, Path(np.array([free, free]), sc.space), c)
    assert q["clearance_min"] == pytest.approx(0.85, abs=2e-6) and q["smoothness"] == 0.0


def test_greedy_shortcut_probes_on_a_grid_as_sparse_as_asked():
    """``greedy_shortcut``'s probes walk every ``probe_factor`` x the checker's resolution (the
    bridge's own on triangle meshes: ``mesh_sparse_factor``); the jumps they choose are checked
    on the checker's grid either way, so on a free detour the result is the same for fewer
    checks. (Old code: the probes' grid fixed at 4x.)"""
    from pathmod.postprocess import greedy_shortcut
    from pathmod.search_checks import Coarse
    sc = gap_wall()
    checker = sc.checker(resolution=0.01)
    t = np.linspace(0, 1, 41)
    q = np.tile(np.array([0.0, -0.8, 0, 1, 0, 0, 0]), (41, 1))
    q[:, 0] = 1.6 * t - 0.8  # left of the wall (x <= 0.8 - the cube), a bend in y
    q[:, 1] = -0.8 + 0.3 * np.sin(np.pi * t)
    assert checker.valid_batch(q).all()
    out, spent = {}, {}
    for factor in (4, 8):
        s0 = checker.stats.states
        out[factor] = greedy_shortcut(q, checker, motions=Coarse(checker), probe_factor=factor)
        spent[factor] = checker.stats.states - s0
    assert np.array_equal(out[4], out[8]) and len(out[8]) < len(q)
    assert spent[8] < spent[4]


def test_shortcut_jumps_on_the_sparse_grid_on_triangle_meshes(shared_dir, monkeypatch):
    """On an OMPL.app problem (FCL between triangle meshes) the default shortcut stage jumps and
    probes on the sparse grid alone (``mesh_sparse_jumps``: ``SparseProbes``), the full grid left
    to the judgement of the last path; on a MuJoCo free body it does not. The repair is
    strict-valid from scratch and deterministic. (Old code: the free body never did.)"""
    import os
    from pathmod import postprocess, search_checks
    from pathmod.repair import make_settings, repair
    from pathmod.scenes import load_scene
    from pathmod.scenes.ompl_app import noisy_path
    from pathmod.metrics import evaluate
    made = []

    class Spy(search_checks.SparseProbes):
        def __init__(self, checker, kept):
            super().__init__(checker, kept)
            made.append(checker.name)
    monkeypatch.setattr(postprocess, "SparseProbes", Spy)
    sc = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "Easy.cfg"))
    path = noisy_path(sc, 1)
    rep = repair(sc, path, make_settings(seed=1))
    assert made
    assert rep.accepted and rep.result.verdict.strict_valid
    fresh = sc.checker()
    assert strict_valid(rep.path, fresh) and evaluate(rep.path, fresh, sc.start, sc.goal).connects
    assert np.array_equal(repair(sc, path, make_settings(seed=1)).path.states, rep.path.states)
    made.clear()
    walls = load_scene("walls")
    assert repair(walls, walls.original_path(), make_settings(seed=0)).accepted and not made
