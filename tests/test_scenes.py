import numpy as np
import pytest

from pathmod.metrics import evaluate
from pathmod.scene import Scene, SceneError
from pathmod.scenes import BUILTIN, builtin_names, load_scene

PAPER = ["narrow", "walls", "hook_rigid"]


@pytest.mark.parametrize("name", PAPER)
def test_paper_scene_original_path_matches_the_paper_setup(name):
    s = load_scene(name)
    p = s.original_path()
    paper = s.paper["original"]
    assert p.nodes == paper["nodes"]
    m = evaluate(p, s.checker(), s.start, s.goal)
    assert m.colliding_nodes > 0 and m.invalid_edges >= m.colliding_nodes
    assert not m.connects
    # same order as the paper's Tables 1-3
    assert paper["collisions"] / 2 <= m.colliding_nodes <= paper["collisions"] * 2
    if name != "hook_rigid":  # see docs/scenes.md for Hook-Rigid's invalid-edge gap
        assert paper["invalid_edges"] / 2 <= m.invalid_edges <= paper["invalid_edges"] * 2
        assert m.length == pytest.approx(paper["length"], rel=0.05)
    # the query itself is valid
    c = s.checker()
    assert c.is_valid(s.start) and c.is_valid(s.goal)
    assert np.allclose(p.states[0], s.start) and np.allclose(p.states[-1], s.goal)


@pytest.mark.parametrize("name", PAPER)
def test_original_path_is_deterministic(name):
    s = load_scene(name)
    assert np.array_equal(s.original_path().states, s.original_path().states)


def test_rotation_weight_is_bounding_radius():
    s = load_scene("walls")
    assert s.space.rotation_weight == pytest.approx(0.15 * np.sqrt(3))


@pytest.mark.parametrize("name", builtin_names())
def test_exported_xml_loads_on_its_own(tmp_path, name):
    s = load_scene(name)
    f = tmp_path / f"{name}.xml"
    f.write_text(s.xml)
    t = Scene.from_file(str(f))
    assert t.agent == s.agent and t.space == s.space
    assert np.allclose(t.start, s.start) and np.allclose(t.goal, s.goal)


def test_unknown_scene():
    with pytest.raises(SceneError, match="unknown scene"):
        load_scene("atlantis")
    with pytest.raises(SceneError, match="no such"):
        load_scene("/nonexistent/scene.xml")


def test_builtin_registry_lists_the_paper_scenes():
    assert set(PAPER) <= set(BUILTIN)


def test_model_derived_bounds_grow_to_cover_the_path(tmp_path):
    """Without explicit bounds, an operator path that leaves the obstacles' box is not 'invalid'
    for that reason alone; check and repair agree on the grown space."""
    from pathmod.repair import make_settings, repair
    from pathmod.path import Path
    xml = """<mujoco><worldbody><geom type="box" pos="1 0 0" size="0.05 0.3 0.3"/>
      <body name="robot"><freejoint/><geom type="sphere" size="0.1"/></body></worldbody></mujoco>"""
    s = Scene.from_xml(xml)
    assert s.bounds_from == "model"
    q = np.zeros((40, 7)); q[:, 0] = np.linspace(0, 3, 40); q[:, 3] = 1  # ends far past the box
    assert not s.checker().is_valid(q[-1])  # out of the model-derived bounds
    g = s.covering(q)
    assert g.bounds_from == "model and path" and g.space.in_bounds_many(q).all()
    assert g.checker().is_valid(q[-1])
    r = repair(s, Path(q, s.space), make_settings(seed=0))
    assert r.accepted, r.result.verdict.reasons  # around or over the small box
    # explicit bounds are never grown
    w = load_scene("walls")
    assert w.covering(q * 100) is w
