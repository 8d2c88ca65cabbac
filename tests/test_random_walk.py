import numpy as np
import pytest

from pathmod.modifier import ModifierSettings, modify
from pathmod.path import Path
from pathmod.scenes import load_scene


def paper_settings(scene, seed=0, **over):
    p = scene.paper
    params = {"directions": p["directions"], "max_steps": p["max_steps"], "step_size": p["step_size"], **over}
    return ModifierSettings(strategies=("random-walk",), params={"random-walk": params}, seed=seed)


@pytest.mark.parametrize("name", ["narrow", "walls"])
def test_removes_every_colliding_node(name):
    s = load_scene(name)
    r = modify(s.original_path(), s.checker(), paper_settings(s, seed=3), s.start, s.goal)
    m = r.verdict.metrics
    assert m.colliding_nodes == 0
    assert r.attempts[0].segments  # per-segment reports exist
    mods = [x for x in r.attempts[0].segments if x.decision == "modify"]
    assert mods and all(x.strategy == "random-walk" and x.checks > 0 for x in mods)


def test_walls_leaves_invalid_edges_and_longer_path():
    """The paper's known weaknesses: leftover invalid edges, back-and-forth (longer path)."""
    s = load_scene("walls")
    lengths, invalid = [], []
    for seed in range(3):
        r = modify(s.original_path(), s.checker(), paper_settings(s, seed), s.start, s.goal)
        lengths.append(r.verdict.metrics.length)
        invalid.append(r.verdict.metrics.invalid_edges)
        assert not r.accepted
    assert min(invalid) > 0
    assert min(lengths) > 1.5 * 16


def test_fails_hook_rigid():
    s = load_scene("hook_rigid")
    for seed in range(2):
        r = modify(s.original_path(), s.checker(), paper_settings(s, seed), s.start, s.goal)
        assert not r.accepted
        assert r.verdict.metrics.colliding_nodes == 0 and r.verdict.metrics.components > 1


def test_same_seed_same_path_and_different_seed_differs():
    s = load_scene("narrow")
    a = modify(s.original_path(), s.checker(), paper_settings(s, 5), s.start, s.goal).path.states
    b = modify(s.original_path(), s.checker(), paper_settings(s, 5), s.start, s.goal).path.states
    c = modify(s.original_path(), s.checker(), paper_settings(s, 6), s.start, s.goal).path.states
    assert np.array_equal(a, b)
    assert not (a.shape == c.shape and np.array_equal(a, c))


def test_added_nodes_connect_to_the_previous_modified_node():
    s = load_scene("narrow")
    c = s.checker()
    p = s.original_path()
    r = modify(p, c, paper_settings(s, 1), s.start, s.goal)
    q = r.path.states
    ok_before = c.valid_batch(p.states)
    first_bad = int(np.argmin(ok_before))
    # the run of new nodes starts right after the last valid node; each edge among them is valid
    new = q[first_bad:first_bad + r.attempts[0].segments[1].nodes_out + 1]
    assert c.edges_valid(np.vstack([p.states[first_bad - 1], new[:-1]])).all()


def test_a_segment_it_cannot_fix_is_reported():
    s = load_scene("walls")
    r = modify(s.original_path(), s.checker(), paper_settings(s, 0, max_steps=1, step_size=0.01), s.start, s.goal)
    mods = [x for x in r.attempts[0].segments if x.decision == "modify"]
    assert any(x.fixed is False for x in mods)
    assert not r.accepted and r.verdict.reasons


def test_invalid_parameters():
    s = load_scene("narrow")
    with pytest.raises(ValueError):
        modify(s.original_path(), s.checker(), paper_settings(s, 0, directions=0))


def test_first_node_invalid_has_no_anchor():
    s = load_scene("walls")
    q = s.original_path().states[150:220].copy()  # starts inside the first wall
    c = s.checker()
    assert not c.is_valid(q[0])
    r = modify(Path(q, s.space), c, paper_settings(s, 0), start=q[0], goal=q[-1])
    assert r.verdict.metrics.colliding_nodes == 0
    assert not r.accepted and "does not start at the start" in r.verdict.reasons
