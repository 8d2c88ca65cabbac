"""The free-body search's fast paths give the numpy paths' values bit for bit, on the states a
real search meets: RRT-Connect's nearest neighbour in SE(3) in C (``Tree.nearest``), and the FCL
mesh body's walk, its states and poses computed in C, its states counted in chunks."""

from __future__ import annotations

import os

import numpy as np
import pytest

from pathmod.space import SE3Space
from pathmod.strategies import rrt_connect
from pathmod.strategies.rrt_connect import Tree


def numpy_nearest(tree, space, q):
    d = space.distance_many(tree.q[:tree.n], q)
    i = int(np.argmin(d))
    return i, float(d[i])


@pytest.fixture(scope="module")
def alpha(shared_dir):
    from pathmod.scenes import load_scene
    return load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "alpha-1.5.cfg"))


def test_c_nearest_is_numpys_on_a_real_search(alpha, monkeypatch):
    """Every nearest-neighbour query of a default repair of a noisy alpha-1.5 path (the bridge's
    RRT-Connect trees and targets) answers as numpy's argmin over ``distance_many``: the same
    node and the same distance, bit for bit; most through C, not the numpy fallback."""
    from pathmod.repair import make_settings, repair
    from pathmod.scenes.ompl_app import noisy_path
    assert rrt_connect._se3_nearest() is not None
    fast = Tree.nearest
    seen = {"calls": 0, "c": 0}
    c_fn = rrt_connect._se3_nearest()

    def counted(*args):
        seen["c"] += c_fn(*args) >= 0
        return c_fn(*args)

    def both(tree, space, q):
        got = fast(tree, space, q)
        assert got == numpy_nearest(tree, space, q) and type(got[1]) is float
        seen["calls"] += 1
        return got

    monkeypatch.setattr(rrt_connect, "_SE3_NEAREST", counted)
    monkeypatch.setattr(Tree, "nearest", both)
    repair(alpha, noisy_path(alpha, 3), make_settings(seed=3, time_budget=60), alpha.checker())
    assert seen["calls"] > 50 and seen["c"] > 0.9 * seen["calls"], seen


def test_c_nearest_ties_and_duplicates_take_numpys_first_minimum():
    """Trees with repeated nodes, a target equal to a node, q and -q (one rotation), small and
    large weights: numpy's first minimum each time (the C answer, or its fallback when two
    nodes are within its tolerance)."""
    rng = np.random.default_rng(11)
    for w in (1e-3, 1.0, 15.8):
        sp = SE3Space((-10.0, -10.0, -10.0), (10.0, 10.0, 10.0), w)
        for trial in range(300):
            n = int(rng.integers(1, 300))
            qs = sp.sample_uniform(rng, n)
            if trial % 3 == 0:
                qs[rng.integers(0, n, n // 3 + 1)] = qs[-1]
            if trial % 5 == 0:
                qs[: n // 2, 3:] *= -1.0
            tree = Tree(qs[0])
            for r in qs[1:]:
                tree.add(r, 0)
            for q in (sp.sample_uniform(rng, 1)[0], qs[int(rng.integers(0, n))].copy(), qs[0] * [1, 1, 1, -1, -1, -1, -1]):
                assert tree.nearest(sp, q) == numpy_nearest(tree, sp, q)


@pytest.mark.parametrize("in_c", [True, False])
def test_mesh_walk_counts_in_chunks_exactly_and_stops_on_the_budget(alpha, in_c):
    """The mesh body's walk (states and poses in C, or without the C loops in Python:
    ``_first_invalid_one``) counts its states in chunks, with one FCL result reused: the same
    answers and the same counts as the general walk on edges of 1 to 300 states, free and
    blocked (the 8th, 16th, 17th, 32nd state, ...), and a passed hard stop still ends a walk
    within 16 states."""
    from pathmod.budget import OutOfTime, hard_stop
    from pathmod.scenes.ompl_app import noisy_path
    from pathmod.validity.base import Checker
    c = alpha.checker()
    assert c._one is not None
    if not in_c:
        c._body_fns = False  # as without a compiler
    assert (c._body_c() is not None) == in_c
    Q = noisy_path(alpha, 0).states
    seen = set()
    for n in (1, 7, 8, 9, 15, 16, 17, 31, 32, 33, 100, 300):
        ts = np.arange(1, n + 1) / n
        for a, b in zip(Q[:-40:7], Q[40::7]):
            s0 = c.stats.states
            k = c.edge_first_invalid(a, b, ts)
            s1 = c.stats.states
            assert k == Checker.edge_first_invalid(c, a, b, ts)
            assert s1 - s0 == c.stats.states - s1 == min(k + 1, n)
            seen.add((k == n, k >= 16))
    assert {(True, True), (False, True), (False, False)} <= seen, seen
    R = Q.copy()
    R[40, 0] = alpha.space.high[0] + 1  # out of bounds
    for start in range(0, len(R), 9):
        part = R[start:start + 50]
        s0 = c.stats.states
        k = c.first_invalid(part)
        s1 = c.stats.states
        assert k == Checker.first_invalid(c, part) and s1 - s0 == c.stats.states - s1 == min(k + 1, len(part))
    import time
    s0 = c.stats.states
    with hard_stop(c, time.monotonic() - 1.0), pytest.raises(OutOfTime):
        c.edge_first_invalid(Q[0], Q[0], np.arange(1, 301) / 300)
    assert 0 < c.stats.states - s0 <= 16


def test_c_mesh_body_states_and_poses_are_the_pythons_bit_for_bit(alpha):
    """``_collide.c``'s states of an edge (``pathmod_body_edge``) and poses of given states
    (``pathmod_body_rows``) for the one mesh body are ``SE3Space.interpolator``'s states and
    ``_pose_in_floats``' poses exactly, and stop at the Python's first state out of bounds:
    random edges (slerp's linear case, opposite hemispheres, some leaving the bounds) and a
    noisy alpha-1.5 path's."""
    from pathmod.scenes.ompl_app import noisy_path
    c = alpha.checker()
    fns = c._body_c()
    assert fns is not None
    sp = alpha.space
    lo, hi = np.array(sp.low), np.array(sp.high)
    rng = np.random.default_rng(5)
    P = noisy_path(alpha, 1).states
    edges = list(zip(P[:-1], P[1:]))
    for k in range(1200):
        a, b = sp.sample_uniform(rng, 2)
        if k % 4 == 1:
            b[3:] = a[3:] + rng.normal(size=4) * 1e-3
            b[3:] /= np.linalg.norm(b[3:])
        elif k % 4 == 2:
            b[3:] = -b[3:]
        elif k % 4 == 3:
            b[:3] = hi + (hi - lo) * 0.1
        edges.append((a, b))
    e, t, const, o = c._body_io
    (lx, hx), (ly, hy), (lz, hz) = c._bounds
    out_seen = 0
    for a, b in edges:
        ts = np.sort(rng.uniform(0, 1, 8))
        ra, rb, lin, theta, s = sp.slerp_params(a, b)
        c._body_edge[:] = [*ra, *rb, lin, theta, s]
        c._body_ts[:8] = ts
        k = fns[0](e, t, 8, const, o)
        at = sp.interpolator(a, b)
        rows = [at(x) for x in ts.tolist()]
        inside = [lx <= r[0] <= hx and ly <= r[1] <= hy and lz <= r[2] <= hz for r in rows]
        assert k == (inside.index(False) if False in inside else 8)
        out_seen += k < 8
        for i in range(k):
            pos, quat = c._pose_one(rows[i])
            assert c._body_out[i].tolist() == quat + pos
        R = np.array(rows)
        assert fns[1](R.ctypes.data, 8, const, 0, o) == 8
        for i in range(8):
            pos, quat = c._pose_one(rows[i])
            assert c._body_out[i].tolist() == quat + pos
    assert out_seen > 50
