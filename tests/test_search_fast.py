"""The free-body search's fast paths give the numpy paths' values bit for bit, on the states a
real search meets: RRT-Connect's nearest neighbour in SE(3) in C (``Tree.nearest``)."""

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
