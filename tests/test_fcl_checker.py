"""FclChecker on small hand-made MJCF models: meshes with holes, filters, primitives, arms.

(About 450 lines: those models, then the one-mesh-body fast paths and capped distances on
alpha-1.5, which share the models' helpers and the alpha fixture.)"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from pathmod.scene import Scene
from pathmod.validity.fcl_checker import FclChecker, allowed_pairs

ID = [1.0, 0.0, 0.0, 0.0]


def box_mesh(boxes):
    """Vertices and triangles (outward) of several axis-aligned boxes (lo, hi) in one mesh."""
    verts, faces = [], []
    for lo, hi in boxes:
        base = len(verts)
        for i in range(8):
            verts.append([hi[0] if i & 1 else lo[0], hi[1] if i & 2 else lo[1], hi[2] if i & 4 else lo[2]])
        for quad in ((0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)):
            a, b, c, d = (base + k for k in quad)
            faces += [[a, b, c], [a, c, d]]
    return np.array(verts, float), np.array(faces, int)


def frame_wall(hole=0.5, outer=1.5, thick=0.1, x=0.0):
    """A square wall in the y-z plane with a square hole in the middle, as four boxes."""
    h, o, t = hole / 2, outer / 2, thick / 2
    return [((x - t, -o, h), (x + t, o, o)), ((x - t, -o, -o), (x + t, o, -h)),
            ((x - t, -o, -h), (x + t, -h, h)), ((x - t, h, -h), (x + t, o, h))]


def mesh_xml(name, verts, faces):
    v = " ".join(f"{c:g}" for c in verts.ravel())
    f = " ".join(str(i) for i in faces.ravel())
    return f'<mesh name="{name}" vertex="{v}" face="{f}"/>'


def wall_scene(agent_geom='<geom type="sphere" size="0.1"/>', extra_world="", option=""):
    v, f = box_mesh(frame_wall())
    xml = f"""<mujoco>
      <option {option}/>
      <asset>{mesh_xml("wall", v, f)}</asset>
      <worldbody>
        <geom name="wall" type="mesh" mesh="wall"/>
        {extra_world}
        <body name="agent"><freejoint/>{agent_geom}</body>
      </worldbody></mujoco>"""
    return Scene.from_xml(xml, name="wall", bounds=np.array([-3, -3, -3, 3, 3, 3.0]))


def at(x, y=0.0, z=0.0, quat=ID):
    return np.array([x, y, z, *quat])


def test_wall_with_hole_mujoco_solid_fcl_has_hole():
    scene = wall_scene()
    mj, fc = scene.checker("mujoco"), scene.checker("fcl")
    through_hole = at(0.0)
    on_frame = at(0.0, 0.0, 0.5)  # inside the top bar
    far = at(1.0)
    # MuJoCo sees the convex hull: the hole is filled
    assert not mj.is_valid(through_hole)
    # FCL sees the triangles: the hole is open
    assert fc.is_valid(through_hole)
    assert not fc.is_valid(on_frame) and not mj.is_valid(on_frame)
    assert fc.is_valid(far) and mj.is_valid(far)
    # a sphere grazing the hole's edge collides with the triangles
    assert not fc.is_valid(at(0.0, 0.0, 0.25 - 0.05))
    # the straight motion through the hole is valid for FCL only
    a, b = at(-1.0), at(1.0)
    assert fc.edge_valid(a, b) and not mj.edge_valid(a, b)
    # ... but not if it passes through the frame
    assert not fc.edge_valid(at(-1.0, 0, 0.5), at(1.0, 0, 0.5))


def test_mesh_agent_through_mesh_hole():
    # the agent itself a mesh (a small cross of boxes), through the hole and into the frame
    v, f = box_mesh([((-0.1, -0.02, -0.02), (0.1, 0.02, 0.02)), ((-0.02, -0.15, -0.02), (0.02, 0.15, 0.02))])
    xml = wall_scene().xml.replace("</asset>", mesh_xml("cross", v, f) + "</asset>")
    xml = xml.replace('<geom type="sphere" size="0.1"/>', '<geom type="mesh" mesh="cross"/>')
    scene = Scene.from_xml(xml, name="cross", bounds=np.array([-3, -3, -3, 3, 3, 3.0]))
    fc = scene.checker("fcl")
    assert fc.is_valid(at(0.0))
    # rotated 90 degrees about x the 0.3 long arm points along z: still fits the 0.5 hole
    assert fc.is_valid(at(0.0, quat=[np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]))
    # shifted so an arm's end enters the side post
    assert not fc.is_valid(at(0.0, 0.2, 0.0))


def test_body_inside_closed_mesh_is_not_reported():
    # documented limitation of surface BVHs: fully inside a closed mesh, no triangle is touched
    v, f = box_mesh([((-1, -1, -1), (1, 1, 1))])
    xml = f"""<mujoco><asset>{mesh_xml("cube", v, f)}</asset><worldbody>
      <geom type="mesh" mesh="cube"/><body name="agent"><freejoint/><geom type="sphere" size="0.1"/></body>
      </worldbody></mujoco>"""
    scene = Scene.from_xml(xml, name="inside", bounds=np.array([-3, -3, -3, 3, 3, 3.0]))
    fc, mj = scene.checker("fcl"), scene.checker("mujoco")
    assert fc.is_valid(at(0.0)) and not mj.is_valid(at(0.0))
    assert not fc.is_valid(at(1.0)) and not mj.is_valid(at(1.0))  # across the surface


PRIMS = {
    "box": '<geom type="box" size="0.2 0.1 0.05"/>',
    "sphere": '<geom type="sphere" size="0.15"/>',
    "capsule": '<geom type="capsule" size="0.05 0.2"/>',
    "cylinder": '<geom type="cylinder" size="0.08 0.2"/>',
    "ellipsoid": '<geom type="ellipsoid" size="0.2 0.1 0.05"/>',
    "offset_box": '<geom type="box" size="0.1 0.1 0.1" pos="0.2 0.1 0" euler="0 30 45"/>',
}


@pytest.mark.parametrize("agent", sorted(PRIMS))
def test_primitives_agree_with_mujoco_away_from_contact(agent):
    world = """<geom type="box" size="0.3 0.4 0.2" pos="1 0 0" euler="10 20 30"/>
               <geom type="sphere" size="0.3" pos="-1 0.5 0"/>
               <geom type="capsule" size="0.1 0.4" pos="0 -1 0" euler="90 0 0"/>
               <geom type="cylinder" size="0.2 0.3" pos="0 1 1"/>
               <geom type="ellipsoid" size="0.3 0.2 0.1" pos="0.5 0.5 -1"/>
               <geom type="plane" size="1 1 0.1" pos="0 0 -1.5"/>"""
    xml = f"""<mujoco><worldbody>{world}<body name="agent"><freejoint/>{PRIMS[agent]}</body>
              </worldbody></mujoco>"""
    scene = Scene.from_xml(xml, name=agent, bounds=np.array([-2, -2, -2, 2, 2, 2.0]))
    mj, fc = scene.checker("mujoco"), scene.checker("fcl")
    rng = np.random.default_rng(7)
    Q = scene.space.sample_uniform(rng, 1500)
    a, b = mj.valid_batch(Q), fc.valid_batch(Q)
    assert 0.1 < a.mean() < 0.95  # both answers occur
    bad = np.flatnonzero(a != b)
    assert len(bad) <= 0.02 * len(Q)
    for i in bad:  # disagreements only at grazing contact
        assert fc.distance(Q[i]) < 1e-3 or mj.penetration(Q[i])[0] < 1e-3


def test_plane_is_a_half_space():
    xml = """<mujoco><worldbody><geom type="plane" size="0.1 0.1 0.1"/>
             <body name="agent"><freejoint/><geom type="sphere" size="0.1"/></body></worldbody></mujoco>"""
    scene = Scene.from_xml(xml, name="plane", bounds=np.array([-5, -5, -5, 5, 5, 5.0]))
    fc, mj = scene.checker("fcl"), scene.checker("mujoco")
    for q, ok in ((at(3, 3, 0.2), True), (at(3, 3, 0.05), False), (at(3, 3, -2.0), False)):
        assert fc.is_valid(q) == ok == mj.is_valid(q)


def filter_scene(world_attrs, agent_attrs, extra="", option=""):
    xml = f"""<mujoco><option {option}/><worldbody>
      <geom name="w" type="box" size="0.5 0.5 0.5" {world_attrs}/>
      <body name="agent"><freejoint/><geom name="a" type="sphere" size="0.2" {agent_attrs}/></body>
      </worldbody>{extra}</mujoco>"""
    return Scene.from_xml(xml, name="filters", bounds=np.array([-3, -3, -3, 3, 3, 3.0]))


@pytest.mark.parametrize("w,a,collides", [
    ('contype="1" conaffinity="1"', 'contype="1" conaffinity="1"', True),
    ('contype="0" conaffinity="0"', 'contype="1" conaffinity="1"', False),
    ('contype="2" conaffinity="0"', 'contype="0" conaffinity="2"', True),   # one side suffices
    ('contype="0" conaffinity="4"', 'contype="4" conaffinity="0"', True),
    ('contype="2" conaffinity="2"', 'contype="1" conaffinity="1"', False),
])
def test_contype_conaffinity_as_mujoco(w, a, collides):
    scene = filter_scene(w, a)
    q = at(0.3)
    fc, mj = scene.checker("fcl"), scene.checker("mujoco")
    assert fc.is_valid(q) == mj.is_valid(q) == (not collides)


def test_explicit_pair_and_disabled_contacts():
    pair = '<contact><pair geom1="w" geom2="a"/></contact>'
    scene = filter_scene('contype="0" conaffinity="0"', 'contype="0" conaffinity="0"', extra=pair)
    assert not scene.checker("fcl").is_valid(at(0.3)) and not scene.checker("mujoco").is_valid(at(0.3))
    m = filter_scene("", "").model
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    assert allowed_pairs(m, [1], [0]) == set()


def arm_xml(exclude=""):
    return f"""<mujoco><compiler angle="radian"/><worldbody>
      <geom name="post" type="box" size="0.1 0.3 0.5" pos="0.6 0 0.5"/>
      <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 0.05"/>
      <body name="base" pos="0 0 0.1">
        <geom name="base_geom" type="cylinder" size="0.1 0.1"/>
        <body name="link1" pos="0 0 0.3"><joint name="j1" type="hinge" axis="0 0 1" range="-3 3"/>
          <geom name="l1" type="box" pos="0.2 0 0" size="0.2 0.04 0.04"/>
          <body name="link2" pos="0.4 0 0"><joint name="j2" type="hinge" axis="0 1 0" range="-2 2"/>
            <geom name="l2" type="box" pos="0.2 0 0" size="0.2 0.04 0.04"/>
          </body>
        </body>
      </body></worldbody>{exclude}</mujoco>"""


def test_joint_space_arm_agrees_with_mujoco():
    # agent: link1 and its child; base (a static body, parent of link1) is world: filtered by
    # MuJoCo's parent rule only if base were not welded to the world (it is: no joint)
    scene = Scene.from_xml(arm_xml(), name="arm", agent="link1")
    mj, fc = scene.checker("mujoco"), scene.checker("fcl")
    assert fc.name == "fcl" and not fc._rigid
    rng = np.random.default_rng(3)
    Q = scene.space.sample_uniform(rng, 800)
    a, b = mj.valid_batch(Q), fc.valid_batch(Q)
    assert 0.05 < a.mean() < 0.95
    assert (a == b).mean() > 0.98
    # pointing straight at the post collides, pointing away does not
    assert not fc.is_valid(np.array([0.0, 0.0])) and fc.is_valid(np.array([2.5, 0.0]))


def test_capsule_piercing_a_box_is_a_collision():
    # MuJoCo 4.0.1's capsule-box test misses a capsule whose segment passes through a box with
    # both caps outside (ncon 0, mj_geomDistance > 0; docs/validity.md); FCL reports it
    xml = """<mujoco><worldbody><geom type="box" size="0.1 0.3 0.5"/>
      <body name="agent"><freejoint/><geom type="capsule" fromto="-0.2 0 0 0.2 0 0" size="0.04"/></body>
      </worldbody></mujoco>"""
    scene = Scene.from_xml(xml, name="pierce", bounds=np.array([-2, -2, -2, 2, 2, 2.0]))
    fc = scene.checker("fcl")
    assert not fc.is_valid(at(0.0)) and not fc.is_valid(at(0.0, 0.1, 0.2))
    assert fc.is_valid(at(0.0, 0.0, 0.6))


def test_exclude_and_parent_filters_match_mujoco():
    m = mujoco.MjModel.from_xml_string(arm_xml('<contact><exclude body1="base" body2="link1"/></contact>'))
    agent = [m.geom("l1").id, m.geom("l2").id]
    world = [g for g in range(m.ngeom) if g not in agent]
    pairs = allowed_pairs(m, agent, world)
    assert (m.geom("l1").id, m.geom("base_geom").id) not in pairs  # excluded
    assert (m.geom("l2").id, m.geom("base_geom").id) in pairs
    # a jointed parent: link2 against a geom on link1 would be parent-filtered; here link1's
    # weld parent is the world, which the parent filter exempts
    assert (m.geom("l1").id, m.geom("post").id) in pairs


def test_unsupported_geom_is_refused():
    xml = """<mujoco><asset><hfield name="h" nrow="3" ncol="3" size="1 1 0.1 0.1"/></asset><worldbody>
      <geom type="hfield" hfield="h"/><body name="agent"><freejoint/><geom type="sphere" size="0.1"/></body>
      </worldbody></mujoco>"""
    scene = Scene.from_xml(xml, name="hf", bounds=np.array([-1, -1, -1, 1, 1, 1.0]))
    with pytest.raises(ValueError, match="unsupported"):
        FclChecker(scene, 0.01)


def test_contacts_and_penetration():
    scene = filter_scene("", "")
    fc = scene.checker("fcl")
    assert fc.contacts(at(2.0)) == [] and fc.penetration(at(2.0))[0] == 0.0
    depth, normal = fc.penetration(at(0.65))  # sphere r=0.2 at x=0.65 overlaps the box face x=0.5 by 0.05
    assert depth == pytest.approx(0.05, abs=1e-3)
    assert normal == pytest.approx([1, 0, 0], abs=1e-3)  # moving +x separates
    assert fc.distance(at(1.0)) == pytest.approx(0.3, abs=1e-6)


def test_counts_and_bounds():
    scene = wall_scene()
    fc = scene.checker("fcl")
    out = fc.valid_batch(np.stack([at(0.0), at(10.0)]))  # second out of bounds
    assert out.tolist() == [True, False] and fc.stats.states == 2
    assert fc.valid_batch(np.zeros((0, 7))).shape == (0,)


def test_default_checker_follows_mesh_convexity():
    from pathmod.meshes import mesh_is_convex
    from pathmod.scenes import builtin_names, load_scene
    wall = wall_scene()
    assert not mesh_is_convex(wall.model, 0)
    assert wall.default_checker == "fcl" and wall.checker().name == "fcl"
    v, f = box_mesh([((-1, -1, -1), (1, 1, 1))])
    xml = f"""<mujoco><asset>{mesh_xml("cube", v, f)}</asset><worldbody>
      <geom type="mesh" mesh="cube"/><body name="agent"><freejoint/><geom type="sphere" size="0.1"/></body>
      </worldbody></mujoco>"""
    cube = Scene.from_xml(xml, name="cube", bounds=np.array([-3, -3, -3, 3, 3, 3.0]))
    assert mesh_is_convex(cube.model, 0) and cube.default_checker == "mujoco"
    # a non-convex mesh that never collides does not matter
    quiet = Scene.from_xml(wall.xml.replace('<geom name="wall" type="mesh" mesh="wall"/>',
                                            '<geom name="wall" type="mesh" mesh="wall" contype="0" conaffinity="0"/>'),
                           name="quiet", bounds=np.array([-3, -3, -3, 3, 3, 3.0]))
    assert quiet.default_checker == "mujoco"
    assert all(load_scene(n).default_checker == "mujoco" for n in builtin_names())


def test_mesh_thickness():
    from pathmod.meshes import mesh_thickness
    v, f = box_mesh(frame_wall(thick=0.1))
    assert mesh_thickness(v, f) == pytest.approx(0.1)
    v, f = box_mesh([((0, 0, 0), (1, 2, 0.3))])
    assert mesh_thickness(v, f) == pytest.approx(0.3)
    panel = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    assert mesh_thickness(panel, np.array([[0, 1, 2], [0, 2, 3]])) == 0.0  # a surface
    assert mesh_thickness(panel, np.zeros((0, 3), int)) == 0.0
    # the wall-with-hole scene's resolution: a quarter of the 0.1 wall (the 0.2 sphere is thicker)
    assert wall_scene().resolution == pytest.approx(0.025)


def test_non_colliding_geoms_are_not_converted():
    # a visual-only height field (contype = conaffinity = 0) must not stop the FCL checker
    xml = """<mujoco><asset><hfield name="h" nrow="3" ncol="3" size="1 1 0.1 0.1"/></asset><worldbody>
      <geom type="hfield" hfield="h" contype="0" conaffinity="0"/><geom type="box" size="0.2 0.2 0.2" pos="1 0 0"/>
      <body name="agent"><freejoint/><geom type="sphere" size="0.1"/>
        <geom type="hfield" hfield="h" contype="0" conaffinity="0"/></body>
      </worldbody></mujoco>"""
    scene = Scene.from_xml(xml, name="hfv", bounds=np.array([-2, -2, -2, 2, 2, 2.0]))
    fc = FclChecker(scene, 0.01)
    assert fc.is_valid(at(0.0, 0.0, 1.0)) and not fc.is_valid(at(0.85))


def test_first_invalid_matches_valid_batch():
    from pathmod.scenes import load_scene
    from pathmod.validity.base import Checker
    for name in ("walls", "arm_shelf"):
        scene = load_scene(name)
        c = scene.checker("fcl")
        Q = np.concatenate([scene.space.sample_uniform(np.random.default_rng(1), 300), scene.original_path().states])
        ok = c.valid_batch(Q)
        Q[5, 0] = np.nan  # out of bounds
        ok[5] = False
        for start in range(0, len(Q), 37):
            part, want = Q[start:start + 50], ok[start:start + 50]
            k = len(part) if want.all() else int(np.argmin(want))
            before = c.stats.states
            assert c.first_invalid(part) == k == Checker.first_invalid(c, part)
            assert c.stats.states - before - (min(k + 1, len(part))) == min(k + 1, len(part))  # both calls counted alike


def test_one_mesh_body_fast_path_gives_the_general_loops_answers(shared_dir):
    """A free mesh body against one environment mesh (every OMPL.app problem) takes
    ``_first_invalid_one`` and its batch twin; they answer and count as the general loop does
    (the same poses), near obstacles and out of bounds. (Old code: no such path.)"""
    import os
    from pathmod.scenes import load_scene
    from pathmod.scenes.ompl_app import noisy_path
    scene = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "alpha-1.5.cfg"))
    fast, slow = scene.checker(), scene.checker()
    assert fast._one is not None
    slow._one = None  # the general loops
    Q = noisy_path(scene, 0).states.copy()
    Q[40, 0] = scene.space.high[0] + 1  # out of bounds
    want = slow.valid_batch(Q)
    assert not want.all() and want.any()
    assert np.array_equal(fast.valid_batch(Q), want)
    for start in range(0, len(Q), 23):
        part = Q[start:start + 40]
        s0, s1 = fast.stats.states, slow.stats.states
        assert fast.first_invalid(part) == slow.first_invalid(part)
        assert fast.stats.states - s0 == slow.stats.states - s1


def test_one_mesh_body_poses_in_floats_are_the_batch_poses_bit_for_bit(shared_dir):
    """The fast path's per-state pose in Python floats (``_pose_in_floats``) is the batch's numpy
    pose (``_poses_rigid``) exactly, so the two loops place the body alike: random states with
    unnormalised quaternions and a noisy path on alpha-1.5 (its mesh has a non-trivial local
    offset and rotation). (Old code: no such pose.)"""
    import os
    from pathmod.scenes import load_scene
    from pathmod.scenes.ompl_app import noisy_path
    scene = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "alpha-1.5.cfg"))
    c = scene.checker()
    assert np.abs(c._local_pos).max() > 1 and abs(c._local_quat[0, 0]) < 0.9
    rng = np.random.default_rng(7)
    Q = np.vstack([scene.space.sample_uniform(rng, 5000), noisy_path(scene, 0).states])
    Q[:, 3:] *= rng.uniform(0.99, 1.01, (len(Q), 1))
    pos, quat = c._poses_rigid(Q)
    for row, p, q in zip(Q.tolist(), pos[:, 0].tolist(), quat[:, 0].tolist()):
        assert c._pose_one(row) == (p, q)


def test_one_mesh_body_edge_walk_is_the_batch_walk(shared_dir):
    """The mesh body's edge walk (``FclChecker.edge_first_invalid``: states interpolated and
    checked one at a time) stops where the general walk (interpolate in batches, then
    ``first_invalid``) stops, counting the same states: free, blocked and out-of-bounds edges of
    a noisy alpha-1.5 path. (Old code: the general walk only.)"""
    import os
    from pathmod.scenes import load_scene
    from pathmod.scenes.ompl_app import noisy_path
    from pathmod.validity.base import Checker
    scene = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "alpha-1.5.cfg"))
    c = scene.checker()
    assert c._one is not None
    Q = noisy_path(scene, 0).states.copy()
    Q[40, 0] = scene.space.high[0] + 1  # out of bounds
    ends = set()
    for a, b in zip(Q[:-1], Q[1:]):
        n = c.segments(a, b)
        ts = np.arange(1, n + 1) / n
        s0 = c.stats.states
        k = c.edge_first_invalid(a, b, ts)
        s1 = c.stats.states
        assert k == Checker.edge_first_invalid(c, a, b, ts)
        assert s1 - s0 == c.stats.states - s1 == min(k + 1, n)
        ends.add("free" if k == n else "blocked")
    assert ends == {"free", "blocked"}


@pytest.fixture(scope="module")
def alpha(shared_dir):
    import os
    from pathmod.scenes import load_scene
    return load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "alpha-1.5.cfg"))


def test_capped_mesh_distances_are_lower_bounds_that_reach_the_cap(alpha):
    """With a cap, the mesh body's distances come from coal's margin test where it proves one
    (``_capped_distances``): never above FCL's exact distance, just above the cap where the
    distance clears it, a fraction of it on the ladder's next rung, FCL's exact value below
    that; without a cap, FCL's exact distance. Valid states along a noisy alpha-1.5 path,
    caps drawn around each state's distance. (Old code: the exact distance everywhere.)"""
    pytest.importorskip("coal")
    from pathmod.scenes.ompl_app import noisy_path
    from pathmod.space import interpolate_pairs
    c, exact = alpha.checker(), alpha.checker()
    exact.use_coal = False
    P = noisy_path(alpha, 0).states
    Q = np.vstack([P, interpolate_pairs(alpha.space, P[:-1], P[1:], np.full(len(P) - 1, 0.5))])[::3]
    Q = Q[c.valid_batch(Q)]
    D = exact.distances(Q)
    rng = np.random.default_rng(3)
    cap = D * rng.choice([0.07, 0.2, 0.5, 0.9, 1.5, 3.0, 6.0, 12.0], len(D))
    got = c.distances(Q, cap)
    assert c._coal_state  # coal answered
    assert np.all(got <= D)
    ladder = c._LADDER
    assert ladder[0] == 1.0 and all(x > y for x, y in zip(ladder, ladder[1:]))
    done = np.zeros(len(D), bool)
    for f in ladder:  # the first rung the distance clears (a margin of 1e-4 off either side)
        at = ~done & (D >= f * cap * (1 + 1e-4))
        assert at.sum() > 3, f
        assert np.array_equal(got[at], cap[at] * f * (1 + c._ABOVE))
        done |= at | ((D >= f * cap * (1 - 1e-4)) & ~at)  # within 1e-4 of a rung: either answer
    low = D < ladder[-1] * cap
    assert low.sum() > 3
    assert np.allclose(got[low], D[low], rtol=0, atol=1e-12)
    assert np.array_equal(c.distances(Q), D)
    assert np.array_equal(exact.distances(Q, cap), D)  # use_coal False: FCL's exact distances


def test_repair_certified_through_coal_is_free_on_the_triangles_10x_finer(alpha):
    """A default repair of a noisy alpha-1.5 path, its edges certified by the sweep through
    coal's margin test: accepted, and no state 10x finer than the checker's grid touches the
    world in an independent check (FCL on the meshes' own triangles, posed by mj_kinematics:
    tests/independent.py). (Old code: the sweep without coal.)"""
    pytest.importorskip("coal")
    from independent import Independent
    from pathmod.repair import make_settings, repair
    from pathmod.scenes.ompl_app import noisy_path
    from pathmod.validity.motion import edge_states
    c = alpha.checker()
    rep = repair(alpha, noisy_path(alpha, 5), make_settings(seed=5), c)
    assert rep.accepted and c._coal_state
    P = rep.path.states
    dense = np.vstack([P, edge_states(alpha.space, P, np.arange(len(P) - 1), (c.resolution / 10,))[0]])
    assert len(dense) > 10 * len(P)
    assert not Independent(alpha, triangles=True).triangles_colliding(dense).any()
