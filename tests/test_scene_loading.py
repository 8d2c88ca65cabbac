"""Loading without loss: a scene file keeps its own folder whatever the working directory,
<custom> values at full precision, checkers and service workers get the user's model, and the
start/goal tolerance is relative (a near end is joined by a checked motion)."""

import os

import mujoco
import numpy as np
import pytest

from conftest import run_cli
from pathmod.metrics import end_tolerance, evaluate
from pathmod.path import Path
from pathmod.repair import make_settings, repair
from pathmod.scene import Scene
from pathmod.validity.mujoco_checker import MujocoChecker

START = "0.13813123456789012 -0.42000000000000004"


def _robot_dir(tmp_path):
    """A two-joint robot MJCF with a relative meshdir, an <include> and a 17-digit start."""
    d = tmp_path / "robot"
    (d / "assets").mkdir(parents=True)
    (d / "assets" / "link.obj").write_text(
        "v 0 -0.03 -0.03\nv 0.3 -0.03 -0.03\nv 0.3 0.03 -0.03\nv 0 0.03 -0.03\n"
        "v 0 -0.03 0.03\nv 0.3 -0.03 0.03\nv 0.3 0.03 0.03\nv 0 0.03 0.03\n"
        "f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n")
    (d / "obstacles.xml").write_text(
        '<mujoco><worldbody><geom name="post" type="box" pos="0.45 0 0" size="0.03 0.03 0.3"/></worldbody></mujoco>')
    (d / "robot_scene.xml").write_text(f"""<mujoco model="robot_scene">
  <compiler meshdir="assets" angle="radian"/>
  <custom>
    <text name="pathmod_agent" data="link1"/>
    <numeric name="pathmod_start" data="{START}"/>
    <numeric name="pathmod_goal" data="1.2 0.3"/>
  </custom>
  <asset><mesh name="link" file="link.obj"/></asset>
  <include file="obstacles.xml"/>
  <worldbody>
    <body name="link1"><joint name="j1" axis="0 0 1" range="-2 2"/><geom type="mesh" mesh="link"/>
      <body name="link2" pos="0.3 0 0"><joint name="j2" axis="0 0 1" range="-2 2"/><geom type="mesh" mesh="link"/></body>
    </body>
  </worldbody>
</mujoco>""")
    return d / "robot_scene.xml"


def test_relative_meshdir_and_include_resolve_against_the_file(tmp_path, monkeypatch):
    f = _robot_dir(tmp_path)
    monkeypatch.chdir(tmp_path)  # anywhere but the file's folder
    s = Scene.from_file(os.path.relpath(f))
    assert s.model.nmesh == 1 and s.model.geom("post").id >= 0
    assert s.source == str(f)
    # checkers copy the same spec or model: the mesh is the user's mesh, to the last bit
    c = MujocoChecker(s, 0.01)
    assert np.array_equal(c.model.mesh_vert, s.model.mesh_vert)
    assert np.array_equal(s.spec().compile().geom_size, s.model.geom_size)


def test_custom_values_are_read_at_full_precision(tmp_path):
    s = Scene.from_file(str(_robot_dir(tmp_path)))
    assert s.start.tolist() == [float(x) for x in START.split()]  # not 0.138131 (mj_saveLastXML)
    assert s.xml == open(s.source).read()  # the file's own text, not a re-written one


def test_check_a_robot_with_relative_meshdir_from_another_cwd(tmp_path):
    f = _robot_dir(tmp_path)
    s = Scene.from_file(str(f))
    q = s.space.interpolate(s.start, s.goal, np.linspace(0, 1, 50))  # sweeps link2 through the post
    Path(q, s.space).save(str(tmp_path / "path.npy"))
    r = run_cli("check", f, tmp_path / "path.npy", "--json")  # run_cli's cwd is the checkout, not tmp_path
    assert r.returncode == 0, r.stderr
    assert "resolution" in r.stderr and "checks for this path" in r.stderr
    import json
    m = json.loads(r.stdout)
    assert m["nodes"] == 50 and m["colliding_nodes"] > 0


def test_the_service_registry_loads_the_users_model(tmp_path):
    from services.net.scene_registry import SceneRegistry
    f = _robot_dir(tmp_path)
    user = Scene.from_file(str(f))
    served = SceneRegistry(str(f.parent)).get("robot_scene")
    for field in ("mesh_vert", "geom_size", "geom_pos", "body_pos", "jnt_range", "numeric_data"):
        assert np.array_equal(getattr(served.model, field), getattr(user.model, field)), field
    assert served.resolution == user.resolution


def test_a_path_ending_within_tolerance_is_joined_to_the_query():
    from pathmod.scenes import load_scene
    s = load_scene("narrow")
    c = s.checker()
    tol = end_tolerance(s.space, c.resolution)
    assert tol == c.resolution
    q = s.original_path().states.copy()
    q[0, 0] += 0.5 * tol  # as a float32 recording or a rounded file would give
    q[-1, 1] -= 0.5 * tol
    r = repair(s, Path(q, s.space), make_settings(seed=0), c)
    assert r.accepted, r.result.verdict.reasons
    assert np.array_equal(r.path.states[0], s.start) and np.array_equal(r.path.states[-1], s.goal)
    # beyond the tolerance it is not the query's path
    q[0, 0] += 3 * tol
    r = repair(s, Path(q, s.space), make_settings(seed=0), c)
    assert not r.accepted and "does not start at the start" in r.result.verdict.reasons


def test_connects_within_tolerance_needs_the_query_end_valid():
    from pathmod.scenes import load_scene
    s = load_scene("walls")
    c = s.checker()
    q = np.array([s.start, s.start]); q[:, 3:] = s.start[3:]
    q[1, 0] = 0.2
    near = q.copy(); near[0, 0] += 0.5 * c.resolution
    assert evaluate(Path(near, s.space), c, s.start, q[1]).connects
    assert not evaluate(Path(near, s.space), c, s.start, q[1], tol=1e-9).connects
