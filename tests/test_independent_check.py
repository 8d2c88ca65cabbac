"""The MuJoCo checker against an independent check (tests/independent.py: FCL on convex hulls,
mj_collision on the scene's own model) on real arms nobody here wrote, on random and
near-contact states; and, on every built-in scene, validity and contacts agree in each engine.

Why: MuJoCo 4.2's broadphase culls body pairs by compile-time per-body contype/conaffinity, and
the checker's collision model rewrote only the geoms' bits: every engine built on mj_collision
(the Python loop, mujoco.batch, the contacts the retractor pushes against) then missed 96% of
the Jaco's arm-floor contacts while the pair loop still saw them. Each check here would have
failed."""

from __future__ import annotations

import numpy as np
import pytest

from independent import Independent
from pathmod.scenes import builtin_names, load_scene
from pathmod.validity.motion import edge_states


def near_contact_states(scene, n=500):
    """Uniform states, and states along the original path's edges (many touch or graze)."""
    Q = scene.space.sample_uniform(np.random.default_rng(3), n)
    P = scene.original_path().states
    E = edge_states(scene.space, P, np.arange(len(P) - 1), (scene.resolution / 4,))[0]
    return np.concatenate([Q, E[np.linspace(0, len(E) - 1, n).astype(int)]])


@pytest.mark.parametrize("name", ["jaco_shelf", "pusher_table", "arm_shelf"])
def test_checker_agrees_with_fcl_on_hulls_and_raw_mj_collision(name):
    scene = load_scene(name)
    ind = Independent(scene)
    assert ind.pairs  # the arm can touch something
    Q = near_contact_states(scene)
    inside = np.array([scene.space.in_bounds(q) for q in Q])
    depth = ind.fcl_depths(Q)
    raw = ind.mj_colliding(Q)
    colliding = (depth > 0) | ~inside
    assert 0.05 < colliding.mean() < 0.95  # both kinds, so agreement means something
    # touching within FCL's and GJK's tolerances may go either way; nothing deeper may
    doubtful = np.abs(depth) < 1e-6
    for engine in ("c", "batch", "loop"):
        c = scene.checker("mujoco", engine=engine)
        invalid = ~c.valid_batch(Q)
        wrong = (invalid != colliding) & ~doubtful
        assert not wrong.any(), f"{engine}: {wrong.sum()} states disagree with FCL, depths {depth[wrong][:5]}"
        # raw mj_collision as well, except where FCL shows it wrong: MuJoCo 4.0.1's capsule-box
        # collider misses a capsule piercing a box (the checker collides capsules as a cylinder
        # and two spheres), 4 of the pusher's 1000 states there
        raw_wrong = (raw | ~inside) != colliding
        assert raw_wrong.mean() < 0.01
        np.testing.assert_array_equal(invalid[~raw_wrong], (raw | ~inside)[~raw_wrong], err_msg=engine)


@pytest.mark.parametrize("name", builtin_names())
def test_validity_and_contacts_agree(name):
    """A state the checker calls colliding has at least one contact to push against, and a valid
    one has none, one state at a time and in one C batch."""
    scene = load_scene(name)
    c = scene.checker("mujoco")
    Q = near_contact_states(scene, 200)
    Q = Q[[scene.space.in_bounds(q) for q in Q]]
    invalid = ~c.valid_batch(Q)
    assert invalid.any()
    counts = np.array([len(c.contacts(q)) for q in Q])
    np.testing.assert_array_equal(counts > 0, invalid)
    b = c.contacts_batch(Q)
    if b is not None:
        np.testing.assert_array_equal(b.count, counts)
