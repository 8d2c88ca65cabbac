import numpy as np
import pytest

from pathmod.scene import Scene, SceneError
from pathmod.scenes import load_scene
from pathmod.validity import bisection_order

WALL = """<mujoco>
  <custom><numeric name="pathmod_bounds" data="-2 -2 -2 2 2 2"/></custom>
  <worldbody>
    <geom name="wall" type="box" pos="0 0 0" size="0.02 1 1"/>
    <geom name="ghost" type="box" pos="1 0 0" size="0.1 0.1 0.1" contype="2" conaffinity="2"/>
    <body name="agent"><freejoint/>
      <geom name="a1" type="box" size="0.05 0.05 0.05"/>
      <geom name="a2" type="box" pos="0.08 0 0" size="0.05 0.05 0.05"/>
    </body>
  </worldbody>
</mujoco>"""


@pytest.fixture
def wall():
    return Scene.from_xml(WALL, name="wall")


def q(x, y=0.0, z=0.0):
    return np.array([x, y, z, 1, 0, 0, 0.0])


def test_collision_and_bounds(wall):
    c = wall.checker()
    assert not c.is_valid(q(0))  # inside the wall
    assert c.is_valid(q(-0.5))
    assert not c.is_valid(q(-2.5))  # out of bounds
    # overlapping agent geoms (a1/a2) never count: agent-agent pairs are ignored
    assert c.is_valid(q(0.5))
    # the ghost box's contype/conaffinity do not match the agent's: no collision
    assert c.is_valid(q(1.0))
    assert c.stats.states == 5


def test_default_resolution_prevents_tunnelling(wall):
    c = wall.checker()
    # the thinnest part is the 0.04 wall: a quarter of it
    assert wall.thinnest_part == pytest.approx(0.04)
    assert c.resolution == pytest.approx(0.01)
    # an edge jumping right over the wall: both ends free, the middle is not
    assert c.is_valid(q(-0.3)) and c.is_valid(q(0.3))
    assert not c.edge_valid(q(-0.3), q(0.3))
    # at a coarse resolution (here only the two ends are checked) it tunnels
    coarse = wall.checker(resolution=0.7)
    assert coarse.edge_valid(q(-0.3), q(0.3))


def test_edge_checking_finds_collision_early(wall):
    c = wall.checker()
    before = c.stats.states
    assert not c.edge_valid(q(-1), q(1))  # the wall is at the midpoint: found at once
    assert c.stats.states - before <= 3
    ok, t = c.edge_last_valid(q(-1), q(1))
    assert not ok and 0.4 < t < 0.5
    assert c.edge_last_valid(q(-1), q(-0.5)) == (True, 1.0)


def test_bisection_order_covers_each_index_once():
    for n in (1, 2, 3, 8, 13, 100):
        o = bisection_order(n)
        assert sorted(o) == list(range(1, n))
    assert bisection_order(8)[0] == 4


def test_batch_matches_loop_on_random_configurations():
    scene = load_scene("walls")
    c = scene.checker()
    rng = np.random.default_rng(3)
    qs = scene.space.sample_uniform(rng, 3000)
    qs[:, 0] = rng.choice([2.5, 5.5, 8.5], size=3000) + rng.normal(0, 0.2, 3000)  # near walls
    batch = c.valid_batch(qs)
    loop = np.array([c.valid_batch(x)[0] for x in qs])  # one at a time: the per-config path
    assert np.array_equal(batch, loop)
    assert 0.05 < batch.mean() < 0.95


def test_contacts_give_depth_and_separating_normal(wall):
    c = wall.checker()
    depth, n = c.penetration(q(-0.1))  # a2 spans -0.07..0.03: overlaps the wall, mostly on its -x side
    assert depth > 0
    assert n[0] < -0.9  # moving the agent toward -x separates it
    assert c.penetration(q(-0.5))[0] == 0


def test_edges_valid_matches_edge_valid():
    scene = load_scene("narrow")
    c = scene.checker()
    qs = scene.original_path().states[::10]
    fast = c.edges_valid(qs)
    slow = np.array([c.edge_valid(a, b) for a, b in zip(qs[:-1], qs[1:])])
    assert np.array_equal(fast, slow)
    assert not fast.all() and fast.any()


def test_scene_errors():
    with pytest.raises(SceneError, match="no body"):
        Scene.from_xml(WALL, agent="nobody")
    with pytest.raises(SceneError):
        Scene.from_xml("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
    with pytest.raises(SceneError, match="cannot load"):
        Scene.from_xml("<mujoco><nonsense/></mujoco>")


def test_joint_space_agent():
    xml = """<mujoco><worldbody><geom type="box" pos="0 0.6 0" size="0.5 0.05 0.5"/>
      <body name="arm"><joint name="j1" type="hinge" axis="0 0 1" range="-1.5 1.5"/>
        <geom type="capsule" fromto="0 0 0 1 0 0" size="0.03"/></body></worldbody></mujoco>"""
    s = Scene.from_xml(xml, agent="arm")
    assert s.space.kind == "joints" and s.space.dim == 1
    c = s.checker()
    assert c.is_valid([0.0])
    assert not c.is_valid([1.0])  # swung into the plate at y=0.6
    assert not c.is_valid([2.0])  # outside the joint range


def test_capsule_piercing_a_thin_box_is_a_collision():
    """MuJoCo 4.0.1's capsule-box collider misses this case; the checker splits capsules into a
    cylinder and two spheres (the same shape) so it is caught."""
    xml = """<mujoco><worldbody><geom name="board" type="box" size="0.5 0.5 0.02"/>
      <body name="agent"><freejoint/><geom type="capsule" fromto="0 0 -0.3 0 0 0.3" size="0.03"/></body>
      </worldbody></mujoco>"""
    s = Scene.from_xml(xml, bounds=np.array([-2, -2, -2, 2, 2, 2.0]))
    c = s.checker("mujoco")
    pierce = np.array([0, 0, 0, 1, 0, 0, 0.0])
    assert not c.is_valid(pierce)
    assert c.valid_batch(np.repeat(pierce[None], 100, 0)).sum() == 0  # batch engines agree
    assert not c.is_valid([0, 0, 0.31, 1, 0, 0, 0])  # the spherical end cap touches the board
    assert c.is_valid([0, 0, 0.36, 1, 0, 0, 0])
    assert c.penetration(pierce)[0] > 0
    # the agent's geoms (now three) are still the agent's: no self-contacts reported
    assert all(x.agent_geom in c.agent_geoms for x in c.contacts(pierce))
