"""The continuous-motion certificate (pathmod.sweep) and the ``sweep`` stage: a motion whose
checked states all miss a corner that it clips in between, on a real FCL mesh scene and with
MuJoCo's distance (a free body and a hinge arm); MuJoCo's distance against quality.py's clearance
and FCL's triangles, its cap, the pairs it cannot bound (the stage then changes nothing); the
lever sampled on the Jaco and the pusher; default repairs of walls and the Jaco certified and
valid at 10x finer. The OMPL.app problems at 10x finer are in test_apartment.py."""

from __future__ import annotations

import numpy as np
import pytest

import mujoco

from pathmod.parts import Context
from pathmod.path import Path
from pathmod.quality import Clearance
from pathmod.repair import make_settings, repair
from pathmod.scene import Scene
from pathmod.scenes import load_scene
from pathmod.sweep import clearances, first_graze, first_grazes, motion_lever, sweep
from pathmod.validity.distance import AgentWorldDistance
from pathmod.validity.motion import motion_valid
from test_fcl_checker import box_mesh, mesh_xml

ID = [1.0, 0.0, 0.0, 0.0]
U = np.array([1.0, -1.0, 0.0]) / np.sqrt(2)  # along the corner's diagonal
N = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)  # away from the corner


def corner_scene() -> Scene:
    """A sphere (radius 0.1) beside a box mesh [-1, 1]^3 whose vertical edge at x = y = 1 it can clip."""
    v, f = box_mesh([((-1, -1, -1), (1, 1, 1))])
    xml = f"""<mujoco><asset>{mesh_xml("block", v, f)}</asset><worldbody>
      <geom name="block" type="mesh" mesh="block"/>
      <body name="agent"><freejoint/><geom type="sphere" size="0.1"/></body>
      </worldbody></mujoco>"""
    return Scene.from_xml(xml, name="corner", bounds=np.array([-3, -3, -3, 3, 3, 3.0]))


def at(s: float, off: float = 0.08) -> np.ndarray:
    """The sphere's centre ``off`` from the edge (0.02 deep for ``off`` 0.08), ``s`` along the diagonal."""
    return np.array([*(np.array([1.0, 1.0, 0.0]) + off * N + s * U), *ID])


@pytest.fixture(scope="module")
def scene():
    return corner_scene()


def test_a_motion_that_clips_a_corner_between_its_checked_states_is_found(scene):
    checker = scene.checker("fcl", resolution=1.2)  # one part, the strict grid at 1/4, 1/2, 3/4
    a, b = at(-0.4), at(0.6)  # the sphere touches the edge only for |s| < 0.061
    assert checker.is_valid(a) and checker.is_valid(b) and not checker.is_valid(at(0.0))
    assert motion_valid(checker, a, b)  # both grids miss it
    fine = checker.edges_valid(np.stack([a, b]), resolution=0.01)
    assert not fine.all()
    L = motion_lever(scene, scene.space)
    assert L == 1.0
    status, t = first_graze(checker, a, b, checker.distance(a), checker.distance(b), L, 1e-3)
    assert status == "hit" and not checker.is_valid(scene.space.interpolate(a, b, t))
    # passing 0.02 farther out the motion is free, and the certificate says so
    a2, b2 = at(-0.4, 0.12), at(0.6, 0.12)
    assert first_graze(checker, a2, b2, checker.distance(a2), checker.distance(b2), L, 1e-3) == ("free", 1.0)
    # a budget too small to settle it leaves it open
    assert first_graze(checker, a2, b2, checker.distance(a2), checker.distance(b2), L, 1e-9, budget=1)[0] == "unproven"


def test_the_sweep_stage_detours_the_grazing_edge_and_keeps_free_ones(scene):
    checker = scene.checker("fcl", resolution=1.2)
    q = np.stack([at(-1.4, 0.3), at(-0.4), at(0.6), at(1.6, 0.3)])  # the middle edge clips the corner
    path = Path(q, scene.space)
    ctx = Context(checker, np.random.default_rng(0), q[0], q[-1], scene=scene)
    out = sweep(path, ctx)
    assert out.metadata["sweep"] == {"grazing": 1, "left": 0}
    np.testing.assert_array_equal(out.states[:2], q[:2])  # the free edges are kept as they were
    np.testing.assert_array_equal(out.states[-2:], q[-2:])
    assert len(out) > len(q)
    assert checker.valid_batch(out.states).all()
    assert checker.edges_valid(out.states, resolution=1e-3).all()  # 1200x finer
    assert all(motion_valid(checker, x, y) for x, y in zip(out.states[:-1], out.states[1:]))
    again = Context(checker, np.random.default_rng(0), q[0], q[-1], scene=scene)
    np.testing.assert_array_equal(sweep(path, again).states, out.states)  # deterministic


# --- MuJoCo's distance --------------------------------------------------------------------------

def box_corner_scene() -> Scene:
    """``corner_scene`` with a MuJoCo box instead of the mesh: its default checker is MuJoCo's."""
    xml = """<mujoco><worldbody><geom name="block" type="box" size="1 1 1"/>
      <body name="agent"><freejoint/><geom type="sphere" size="0.1"/></body>
      </worldbody></mujoco>"""
    return Scene.from_xml(xml, name="box_corner", bounds=np.array([-3, -3, -3, 3, 3, 3.0]))


def hinge_scene() -> Scene:
    """A rod on a hinge about z, on a vertical slide, whose tip sphere (radius 0.05, 1 m out)
    passes the end of a thin bar at angle 0, height 0: it touches the bar for angles within
    about 0.06 rad of 0 (at that height); raised 0.1 it passes over."""
    xml = """<mujoco><compiler angle="radian"/><worldbody>
      <geom name="bar" type="box" pos="1.5 0 0" size="0.53 0.01 0.03"/>
      <body name="arm"><joint name="yaw" type="hinge" axis="0 0 1" range="-1.5 1.5"/>
        <joint name="lift" type="slide" axis="0 0 1" range="-0.5 0.5"/>
        <geom type="sphere" size="0.05" pos="1 0 0"/></body>
      </worldbody></mujoco>"""
    return Scene.from_xml(xml, name="hinge", agent="arm")


def test_mujoco_sweep_detours_an_edge_that_grazes_between_checked_states():
    s = box_corner_scene()
    checker = s.checker(resolution=1.2)
    assert checker.name == "mujoco" and checker.supports_distance
    a, b = at(-0.4), at(0.6)
    assert not checker.is_valid(at(0.0)) and motion_valid(checker, a, b)  # both grids miss it
    assert first_graze(checker, a, b, checker.distance(a), checker.distance(b), 1.0, 1e-3)[0] == "hit"
    q = np.stack([at(-1.4, 0.3), a, b, at(1.6, 0.3)])
    out = sweep(Path(q, s.space), Context(checker, np.random.default_rng(0), q[0], q[-1], scene=s))
    assert out.metadata["sweep"] == {"grazing": 1, "left": 0} and len(out) > len(q)
    np.testing.assert_array_equal(out.states[:2], q[:2])
    assert checker.edges_valid(out.states, resolution=1e-3).all()
    L = motion_lever(s, s.space)
    d = clearances(checker, out.states)
    assert all(first_graze(checker, x, y, dx, dy, L, 1e-3 * 1.2)[0] == "free"
               for x, y, dx, dy in zip(out.states[:-1], out.states[1:], d[:-1], d[1:]))


def test_mujoco_sweep_detours_a_hinge_arm_edge_through_the_lever():
    s = hinge_scene()
    checker = s.checker(resolution=1.3)  # one part: the strict grid checks -0.2, 0.1, 0.4
    a, b = np.array([-0.5, 0.0]), np.array([0.7, 0.0])
    assert not checker.is_valid(np.array([0.0, 0.0])) and motion_valid(checker, a, b)
    L = motion_lever(s, s.space)
    assert L == pytest.approx(np.hypot(1.05, 1.0))  # the tip sphere's far side; the slide
    assert first_graze(checker, a, b, checker.distance(a), checker.distance(b), L, 1e-3)[0] == "hit"
    q = np.array([[-1.2, 0.0], [-0.5, 0.0], [0.7, 0.0], [1.2, 0.0]])
    out = sweep(Path(q, s.space), Context(checker, np.random.default_rng(0), q[0], q[-1], scene=s))
    assert out.metadata["sweep"]["grazing"] == 1 and out.metadata["sweep"]["left"] == 0
    assert checker.edges_valid(out.states, resolution=1e-4).all()
    # a motion 0.1 above the bar all along is certified as it is
    far = np.array([[-1.2, 0.18], [1.2, 0.18]])
    assert sweep(Path(far, s.space), Context(checker, np.random.default_rng(0), far[0], far[-1], scene=s)).metadata \
        .get("sweep") is None


@pytest.mark.parametrize("name", ["walls", "jaco_shelf", "pusher_table"])
def test_mujoco_distance_agrees_with_quality_clearance(name):
    """The checker's distance (C, its collision model: capsules split, pairs rejected by bounds)
    against quality.py's own loop over the same pairs on the scene's model (Python, every pair),
    at valid states, many near obstacles; quality's clearance on these scenes is the checker's."""
    s = load_scene(name)
    checker, clear = s.checker(), Clearance(s)
    rng = np.random.default_rng(3)
    q = s.space.sample_uniform(rng, 600)
    q = q[checker.valid_batch(q)][:200]
    d = checker.distances(q)
    # the checker's distance counts its tested self pairs at half (validity/distance.py); the
    # reference measures the same pairs on the scene's own model
    from pathmod.validity.pairs import self_pairs
    own = AgentWorldDistance(s.model, s.agent_geoms, clear.distmax, slack=0.0,
                             self_pairs=self_pairs(s.model, s.agent_geoms, s.self_allowed))
    data = mujoco.MjData(s.model)
    ref = []
    for x in q:
        data.qpos[:] = s.full_qpos(x)
        mujoco.mj_kinematics(s.model, data)
        ref.append(own.at(data))
    ref = np.array(ref)
    assert (ref < 0.05).sum() >= 5 and np.all(d > 0)
    assert np.all(d <= ref + 1e-9)  # the slack: never above the measure
    np.testing.assert_allclose(d, ref, atol=1e-5)  # GJK on split capsules vs the scene's own pairs
    assert [clear.at(x) for x in q[:20]] == d[:20].tolist() and checker.distance(q[0]) == d[0]


def test_mujoco_distance_of_a_concave_mesh_is_a_lower_bound_of_the_triangles():
    """MuJoCo measures a mesh as its convex hull, which holds every vertex: never farther than
    FCL's triangles (an L-shaped mesh, whose hull fills the notch)."""
    v, f = box_mesh([((-1, -1, -1), (1, -0.6, 1)), ((-1, -0.6, -1), (-0.6, 1, 1))])
    xml = f"""<mujoco><asset>{mesh_xml("ell", v, f)}</asset><worldbody>
      <geom name="ell" type="mesh" mesh="ell"/>
      <body name="agent"><freejoint/><geom type="box" size="0.1 0.05 0.08"/></body>
      </worldbody></mujoco>"""
    s = Scene.from_xml(xml, name="ell", bounds=np.array([-2, -2, -2, 2, 2, 2.0]))
    mj, fc = s.checker("mujoco", resolution=0.05), s.checker("fcl", resolution=0.05)
    assert mj.supports_distance
    q = s.space.sample_uniform(np.random.default_rng(0), 400)
    q = q[fc.valid_batch(q)]
    dm, df = mj.distances(q), fc.distances(q)
    assert np.all(dm <= df + 1e-9)
    assert np.any(dm < df - 0.1)  # in the notch: the hull is nearer than the triangles


def test_edges_certified_together_as_one_by_one_and_capped_distances():
    s = box_corner_scene()
    checker = s.checker(resolution=1.2)
    A = np.stack([at(-0.4), at(-0.4, 0.12), at(-1.4, 0.3), at(0.6, 0.3)])
    B = np.stack([at(0.6), at(0.6, 0.12), at(-0.4, 0.3), at(0.6, 0.3)])  # the last: no motion
    dA, dB = clearances(checker, A), clearances(checker, B)
    status, t = first_grazes(checker, A, B, dA, dB, 1.0, 1e-3)
    assert status == ["hit", "free", "free", "free"] and not checker.is_valid(s.space.interpolate(A[0], B[0], t[0]))
    assert [first_graze(checker, a, b, x, y, 1.0, 1e-3)[0] for a, b, x, y in zip(A, B, dA, dB)] == status
    full = checker.distances(A)
    capped = checker.distances(A, np.array([0.01, 1.0, 0.05, 0.0]))
    assert np.all(capped <= np.minimum(full, [0.01, 1.0, 0.05, 0.0]) + 1e-12)
    np.testing.assert_allclose(capped, np.minimum(full, [0.01, 1.0, 0.05, 0.0]), atol=2e-6)
    with pytest.raises(ValueError):
        checker.distances(np.full((1, 7), np.nan))


def test_a_capped_distance_is_a_lower_bound_only():
    s = box_corner_scene()
    capped = s.checker(resolution=1.2, distmax=0.05)
    full = s.checker(resolution=1.2)
    far = at(0.0, 1.5)
    assert full.distance(far) > 1.0 and capped.distance(far) == pytest.approx(0.05)
    a, b = at(-0.4), at(0.6)
    assert first_graze(capped, a, b, capped.distance(a), capped.distance(b), 1.0, 1e-3)[0] == "hit"
    a2, b2 = at(-0.4, 0.12), at(0.6, 0.12)
    assert first_graze(capped, a2, b2, capped.distance(a2), capped.distance(b2), 1.0, 1e-3) == ("free", 1.0)


@pytest.mark.parametrize("case", ["capsule-box pair", "nativeccd off"])
def test_pairs_mujoco_cannot_bound_leave_the_path_unproven(case):
    """A capsule in an explicit <pair> with a box (MuJoCo's capsule-box collider), or box-box
    without nativeccd (the legacy distance): no certificate, the path is returned as it was."""
    if case == "capsule-box pair":
        agent, extra = '<geom name="rod" type="capsule" size="0.05 0.2"/>', '<contact><pair geom1="rod" geom2="block"/></contact>'
        option = ""
    else:
        agent, extra, option = '<geom type="box" size="0.1 0.1 0.1"/>', "", '<option><flag nativeccd="disable"/></option>'
    xml = f"""<mujoco>{option}<worldbody><geom name="block" type="box" size="1 1 1"/>
      <body name="agent"><freejoint/>{agent}</body></worldbody>{extra}</mujoco>"""
    s = Scene.from_xml(xml, name="doubt", bounds=np.array([-3, -3, -3, 3, 3, 3.0]))
    checker = s.checker(resolution=1.2)
    assert not checker.supports_distance
    assert ("capsule-box" if case == "capsule-box pair" else "nativeccd") in checker.distance_doubt
    q = np.stack([at(-1.4, 0.3), at(-0.4, 0.3), at(0.6, 0.3)])
    out = sweep(Path(q, s.space), Context(checker, np.random.default_rng(0), q[0], q[-1], scene=s))
    np.testing.assert_array_equal(out.states, q)
    assert out.metadata["sweep"]["unproven"] == 2 and out.metadata["sweep"]["why"] == checker.distance_doubt


def _point_travel(scene, a, b, local, steps=48):
    """How far each point ``local`` (per agent geom, in its frame) travels along a -> b."""
    m, d = scene.model, mujoco.MjData(scene.model)
    g = np.asarray(sorted(scene.agent_geoms))
    prev, travel = None, np.zeros(local.shape[:2])
    for t in np.linspace(0.0, 1.0, steps + 1):
        d.qpos[:] = scene.full_qpos(scene.space.interpolate(a, b, t))
        mujoco.mj_kinematics(m, d)
        x = d.geom_xpos[g][:, None, :] + np.einsum("gij,gkj->gki", d.geom_xmat[g].reshape(-1, 3, 3), local)
        if prev is not None:
            travel += np.linalg.norm(x - prev, axis=2)
        prev = x
    return travel


@pytest.mark.parametrize("name", ["jaco_shelf", "pusher_table"])
def test_the_lever_bounds_every_agent_point_per_unit_of_joint_distance(name):
    """Points on every agent geom's bounding sphere (which holds the geom) travel no farther than
    ``lever`` times the joint-space distance, on long and short random motions (measured: at most
    0.51 of the lever on the Jaco, 0.44 on the pusher)."""
    s = load_scene(name)
    L = motion_lever(s, s.space)
    g = np.asarray(sorted(s.agent_geoms))
    rng = np.random.default_rng(0)
    u = rng.normal(size=(len(g), 12, 3))
    local = u / np.linalg.norm(u, axis=2, keepdims=True) * s.model.geom_rbound[g][:, None, None]
    worst = 0.0
    for k in range(16):
        a, b = s.space.sample_uniform(rng, 2)
        if k % 2:
            b = s.space.interpolate(a, b, 0.05)
        worst = max(worst, _point_travel(s, a, b, local).max() / s.space.distance(a, b))
    assert 0.2 * L < worst <= L


@pytest.mark.parametrize("name", ["walls", "jaco_shelf"])
def test_default_mujoco_repairs_are_certified_and_valid_10x_finer(name):
    s = load_scene(name)
    checker = s.checker()
    rep = repair(s, s.original_path(), make_settings(seed=0), checker)
    assert rep.accepted and rep.result.verdict.strict_valid
    P = rep.path.states
    L, tol = motion_lever(s, s.space), 1e-3 * checker.resolution
    d = clearances(checker, P)
    status = [first_graze(checker, x, y, dx, dy, L, tol, budget=4096)[0]
              for x, y, dx, dy in zip(P[:-1], P[1:], d[:-1], d[1:])]
    assert status == ["free"] * (len(P) - 1)
    fine = s.checker(resolution=s.resolution / 10)
    assert fine.valid_batch(P).all() and fine.edges_valid(P).all()


def test_covered_edges_are_free_everywhere_and_tolerance_accepted_ones_are_not(scene):
    """``detail``: a motion far from the box is covered by its ends' clearances; one that passes
    within the tolerance of the edge is free but relies on the tolerance, so it is not covered
    (the path evaluator must still check it); a grazing one is neither."""
    checker = scene.checker("fcl", resolution=1.2)
    L = motion_lever(scene, scene.space)
    far_a, far_b = at(-0.4, 1.0), at(0.6, 1.0)
    graze_a, graze_b = at(-0.4), at(0.6)
    skim_a, skim_b = at(-0.4, 0.1 + 1e-7), at(0.6, 0.1 + 1e-7)  # 1e-7 off the box at the corner
    A, B = np.stack([far_a, graze_a, skim_a]), np.stack([far_b, graze_b, skim_b])
    dA, dB = clearances(checker, A), clearances(checker, B)
    status, _, covered = first_grazes(checker, A, B, dA, dB, L, 1e-3, detail=True)
    assert status == ["free", "hit", "free"]
    assert covered.tolist() == [True, False, False]
    assert first_graze(checker, far_a, far_b, dA[0], dB[0], L, 1e-3, detail=True) == ("free", 1.0, True)


def test_the_final_verdict_skips_what_the_sweep_proved_and_the_path_stays_valid():
    """Default repairs: the evaluator's judgement of the post-processed path checks only the
    edges that no earlier stage proved valid (``sweep``'s covered motions, the strategy's
    verified edges), so it costs a fraction of a full check; the path is the same as with every
    edge checked, and a fresh checker finds it valid and strict-valid."""
    from pathmod.metrics import evaluate
    from pathmod.standard_parts import strict_valid
    scene = load_scene("walls")
    checker = scene.checker()
    rep = repair(scene, scene.original_path(), make_settings(seed=1), checker)
    by_stage = rep.checks_by_stage()
    fresh = scene.checker()
    evaluate(rep.path, fresh, scene.start, scene.goal)
    strict_valid(rep.path, fresh)
    assert rep.accepted and by_stage["final verdict"] < fresh.stats.states / 4
    m = evaluate(rep.path, fresh, scene.start, scene.goal)
    assert m.connects and strict_valid(rep.path, fresh)


def _geom_vertices(m, g):
    """Geom ``g``'s own vertices in its frame, from the model (a mesh's, a box's corners)."""
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        mid = m.geom_dataid[g]
        return np.asarray(m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]], float)
    assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
    return np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * m.geom_size[g]


@pytest.mark.parametrize("name", ["spirelli", "hook_rigid"])
def test_the_screw_bound_covers_every_agent_vertex_and_is_tighter(name, shared_dir):
    """MotionBound's per-edge length against the path every vertex of the agent travels, posed
    by MuJoCo's own kinematics along ``interpolate`` (screw motions, large turns, and orientations
    within slerp's linear case): never exceeded, and shorter than ``lever * distance``."""
    from pathmod.sweep import MotionBound
    import os
    scene = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "spirelli.cfg") if name == "spirelli" else name)
    sp, m = scene.space, scene.model
    bound = MotionBound(scene, sp)
    rng = np.random.default_rng(3)
    A = sp.sample_uniform(rng, 24)
    B = A.copy()
    B[:, :3] += rng.normal(size=(24, 3)) * 0.5
    B[:12, 3:] = sp.sample_uniform(rng, 12)[:, 3:]  # large turns
    B[12:, 3:] = A[12:, 3:] + rng.normal(size=(12, 4)) * 0.004  # slerp's linear case (|dot| > 0.9995)
    B[12:, 3:] /= np.linalg.norm(B[12:, 3:], axis=1)[:, None]
    assert np.all(np.abs(np.sum(A[12:, 3:] * B[12:, 3:], axis=1)) > 0.9995)
    L = bound.lengths(A, B)
    base = motion_lever(scene, sp) * sp.distance_many(A, B)
    d = mujoco.MjData(m)
    geoms = [int(g) for g in scene.agent_geoms]
    verts = {g: _geom_vertices(m, g) for g in geoms}
    adr = int(m.jnt_qposadr[scene.joint_ids[0]])
    ratio = []
    for a, b, lim in zip(A, B, L):
        last, travelled = None, 0.0
        for q in sp.interpolate(a, b, np.linspace(0.0, 1.0, 401)):
            d.qpos[adr:adr + 7] = q
            mujoco.mj_kinematics(m, d)
            now = np.vstack([d.geom_xpos[g] + verts[g] @ d.geom_xmat[g].reshape(3, 3).T for g in geoms])
            if last is not None:
                travelled = travelled + np.linalg.norm(now - last, axis=1)
            last = now
        ratio.append(float(np.max(travelled)) / lim)
    assert max(ratio) <= 1.0 + 1e-9
    assert min(ratio) > 0.5  # a bound, not a vacuous one
    assert np.all(L <= base * (1 + 1e-12)) and np.median(L / base) < 0.9


def test_a_mesh_hull_cut_short_gives_every_vertex():
    """``Scene.agent_points`` takes a mesh's hull vertices from MuJoCo only when every vertex lies
    inside that hull: an octahedron with a dent (a vertex inside its hull) gives its 6 corners;
    with ``maxhullvert`` 4 the compiled hull is a tetrahedron that leaves corners out, and the
    points are all 7 vertices."""
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0.2, 0.2, 0.2]], float) * 0.2
    # the face 0-2-4 dented through vertex 6
    f = np.array([[0, 2, 6], [2, 4, 6], [4, 0, 6], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                  [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    for hull, expect in (("", 6), (' maxhullvert="4"', 7)):
        xml = f"""<mujoco><asset><mesh name="oct"{hull} vertex="{' '.join(map(str, v.ravel()))}"
          face="{' '.join(map(str, f.ravel()))}"/></asset><worldbody><geom type="box" size="1 1 0.1" pos="0 0 -3"/>
          <body name="agent"><freejoint/><geom type="mesh" mesh="oct"/></body></worldbody></mujoco>"""
        s = Scene.from_xml(xml, name="oct", bounds=np.array([-3, -3, -3, 3, 3, 3.0]))
        pts, rad = s.agent_points
        assert len(pts) == expect
        assert np.max(np.linalg.norm(pts, axis=1)) <= 0.2 + 1e-6
