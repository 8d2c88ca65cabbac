"""The continuous-motion certificate (pathmod.sweep) and the ``sweep`` stage: a motion whose
checked states all miss a corner that it clips in between, on a real FCL mesh scene; the
default repairs of the OMPL.app problems at 10x finer are in test_apartment.py."""

from __future__ import annotations

import numpy as np
import pytest

from pathmod.parts import Context
from pathmod.path import Path
from pathmod.scene import Scene
from pathmod.sweep import first_graze, motion_lever, sweep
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
    # a checker that measures no distance: the stage leaves the path alone
    mj = Context(scene.checker("mujoco", resolution=1.2), np.random.default_rng(0), q[0], q[-1], scene=scene)
    assert sweep(path, mj) is path
