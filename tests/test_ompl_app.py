"""OMPL.app mesh problems (../shared/scenes/ompl_app) as scenes: loading, conventions, noisy paths, CLI."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from conftest import run_cli
from pathmod.metrics import evaluate
from pathmod.scene import SceneError
from pathmod.scenes import load_scene
from pathmod.path import Path
from pathmod.scenes.ompl_app import YUP_TO_ZUP, noisy_path, read_ompl_path, shipped_path, write_ompl_path

pytest.importorskip("trimesh")
PROBLEMS = ("cubicles", "Easy")


@pytest.fixture(scope="module", params=PROBLEMS)
def problem(request, shared_dir):
    cfg = os.path.join(shared_dir, "scenes", "ompl_app", f"{request.param}.cfg")
    return load_scene(cfg)


def test_loads_as_scene_with_fcl_default(problem):
    s = problem
    assert s.space.kind == "se3" and s.space.dim == 7
    assert s.default_checker == "fcl" and s.checker().name == "fcl"
    assert s.model.ngeom == 2 and s.agent == "robot"
    assert np.all(np.isfinite(s.start)) and np.all(np.isfinite(s.goal))
    # bounds from the .cfg volume
    assert s.space.in_bounds(s.start) and s.space.in_bounds(s.goal)
    # a sensible resolution: positive, well below 1% of the extent, not degenerate
    assert 0.05 < s.resolution <= 0.01 * s.space.extent
    # the exported MJCF is self-contained: it reloads with the same query and default checker
    from pathmod.scene import Scene
    again = Scene.from_xml(s.xml, name="again")
    assert again.default_checker == "fcl"
    np.testing.assert_allclose(again.start, s.start)
    assert again.resolution == pytest.approx(s.resolution)


def test_shipped_path_is_valid_with_fcl(problem):
    s = problem
    p = shipped_path(s)
    c = s.checker("fcl")
    np.testing.assert_allclose(p.states[0], s.start, atol=1e-6)
    np.testing.assert_allclose(p.states[-1], s.goal, atol=1e-6)
    m = evaluate(p, c, s.start, s.goal)
    assert m.colliding_nodes == 0 and m.invalid_edges == 0 and m.connects
    # the convention has teeth: mapping the path's rotations through the Y-up map as well
    # (q -> (w, M v), i.e. M R M^T) makes the same path collide
    wrong = p.states.copy()
    wrong[:, 4:] = wrong[:, 4:] @ YUP_TO_ZUP.T
    m = evaluate(Path(wrong, s.space), c, s.start, s.goal)
    assert m.colliding_nodes > 0 or m.invalid_edges > 0
    # MuJoCo's convex hulls fill the free space the path uses
    assert not s.checker("mujoco").valid_batch(p.states).all()


@pytest.mark.parametrize("name,colliding", [("alpha-1.5", 4), ("spirelli", 113)])
def test_puzzle_robots_centred_as_the_problems_document(shared_dir, name, colliding):
    # shared/scenes/ompl_app/README.md: the robot is centred on the mean of its unique vertices,
    # and under that convention the shipped puzzle paths collide (repair inputs as they are);
    # robot.centre = listed (assimp's sceneCenter: the mean of the vertices as the file lists
    # them) is the other reading, under which every shipped path is valid
    from pathmod.scenes.ompl_app import load_ompl_app
    cfg = os.path.join(shared_dir, "scenes", "ompl_app", f"{name}.cfg")
    s = load_scene(cfg)
    m = evaluate(shipped_path(s), s.checker("fcl"), s.start, s.goal)
    assert m.colliding_nodes == colliding
    listed = load_ompl_app(cfg, robot_centre="listed")
    m = evaluate(shipped_path(listed), listed.checker("fcl"), listed.start, listed.goal)
    assert m.colliding_nodes == 0 and m.invalid_edges == 0 and m.connects


def test_robot_centre_in_the_cfg(shared_dir, tmp_path):
    from pathmod.scenes.ompl_app import load_ompl_app, read_cfg
    src = os.path.join(shared_dir, "scenes", "ompl_app", "alpha-1.5.cfg")
    text = open(src).read().replace("[problem]", "[problem]\nrobot.centre = listed", 1)
    for mesh in ("alpha_env-1.5.dae", "alpha_robot.dae"):
        os.symlink(os.path.join(os.path.dirname(src), mesh), tmp_path / mesh)
    (tmp_path / "alpha-1.5.cfg").write_text(text)
    assert read_cfg(str(tmp_path / "alpha-1.5.cfg"))["robot_centre"] == "listed"
    a, b = load_ompl_app(str(tmp_path / "alpha-1.5.cfg")), load_ompl_app(src, robot_centre="listed")
    assert a.xml == b.xml
    (tmp_path / "alpha-1.5.cfg").write_text(text.replace("= listed", "= middle"))
    with pytest.raises(SceneError, match="robot.centre is 'middle'"):
        read_cfg(str(tmp_path / "alpha-1.5.cfg"))


def test_noisy_path_collides_and_is_deterministic(problem):
    s = problem
    a, b, other = noisy_path(s, 0), noisy_path(s, 0), noisy_path(s, 1)
    np.testing.assert_array_equal(a.states, b.states)
    assert not np.array_equal(a.states[1:-1], other.states[1:-1]) or len(a) != len(other)
    np.testing.assert_allclose(a.states[0], s.start); np.testing.assert_allclose(a.states[-1], s.goal)
    m = evaluate(a, s.checker(), s.start, s.goal)
    assert m.colliding_nodes > 0 and m.invalid_edges > 0
    np.testing.assert_array_equal(s.original_path().states, a.states)
    # densified but with dropped nodes: more nodes than shipped, gaps larger than the spacing
    gaps = s.space.distance_many(a.states[:-1], a.states[1:])
    assert gaps.max() > 2.5 * np.median(gaps)


def test_cli_check_cfg(shared_dir, tmp_path):
    # one problem (the CLI path is the same for both); Easy is the smaller
    s = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "Easy.cfg"))
    f = tmp_path / "noisy.npy"
    s.original_path().save(str(f))
    r = run_cli("check", s.source, f, "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["colliding_nodes"] > 0 and m["nodes"] == len(s.original_path())
    g = tmp_path / "shipped.npy"
    np.save(g, shipped_path(s).states)
    r = run_cli("check", s.source, g)
    assert r.returncode == 0, r.stderr
    rows = {line.rsplit(None, 1)[0]: line.split()[-1] for line in r.stdout.splitlines()[1:] if line.strip()}
    assert "checker fcl" in r.stdout and rows["Invalid edges"] == "0" and rows["Colliding nodes"] == "0"


def test_bad_cfg_files(tmp_path, shared_dir):
    with pytest.raises(SceneError, match="no such"):
        load_scene(str(tmp_path / "missing.cfg"))
    bad = tmp_path / "bad.cfg"
    bad.write_text("[problem]\nrobot = r.dae\nworld = w.dae\nstart.x = 1\n")
    with pytest.raises(SceneError, match="missing"):
        load_scene(str(bad))
    src = open(os.path.join(shared_dir, "scenes", "ompl_app", "Easy.cfg")).read()
    nomesh = tmp_path / "nomesh.cfg"
    nomesh.write_text(src)  # meshes named relative to the .cfg: not beside this copy
    with pytest.raises(SceneError, match="mesh file not found"):
        load_scene(str(nomesh))
    garbage = tmp_path / "garbage.cfg"
    garbage.write_bytes(b"\x00\xff not an ini file")
    with pytest.raises(SceneError):
        load_scene(str(garbage))
    r = run_cli("check", str(bad), str(bad))
    assert r.returncode == 2 and "error" in r.stderr
    p = tmp_path / "x.path"
    p.write_text("1 2 3\n")
    with pytest.raises(SceneError, match="7 numbers"):
        read_ompl_path(str(p))


def test_ompl_path_round_trip(problem, tmp_path):
    p = shipped_path(problem).states
    f = str(tmp_path / "out.path")
    write_ompl_path(p, f)
    np.testing.assert_allclose(read_ompl_path(f), p, atol=1e-12)
    raw = np.loadtxt(f)
    np.testing.assert_allclose(raw[:, 6], p[:, 3])  # scalar last in OMPL's files
    with pytest.raises(ValueError):
        write_ompl_path(np.zeros((3, 6)), f)


def test_noisy_path_without_noise_is_the_densified_shipped_path(problem):
    s = problem
    p = noisy_path(s, 3, jitter=0.0, drift=0.0, drop=0.0)
    m = evaluate(p, s.checker(), s.start, s.goal)
    assert m.colliding_nodes == 0 and m.invalid_edges == 0 and m.connects
    assert len(p) > len(shipped_path(s))
    assert p.length() == pytest.approx(shipped_path(s).length(), rel=1e-6)
    q = noisy_path(s, 3)
    np.testing.assert_allclose(np.linalg.norm(q.states[:, 3:], axis=1), 1.0)
    assert s.space.in_bounds_many(q.states).all()


def test_bridge_tries_no_contact_corrected_hints_on_triangle_meshes(shared_dir):
    """FCL's contacts between two triangle meshes are per-triangle estimates
    (``contacts_estimated``), so the bridge draws no shifted hints there by default
    (``mesh_shift_fraction`` 0): the default repair of Easy is the one with ``shift_fraction``
    0, and ``mesh_shift_fraction`` brings them back. Boxes (walls) keep exact contacts."""
    from pathmod.repair import make_settings, repair
    s = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "Easy.cfg"))
    c = s.checker()
    assert c.contacts_estimated and not load_scene("walls").checker("fcl").contacts_estimated
    path = noisy_path(s, 0)
    run = lambda **b: repair(s, path, make_settings(seed=0, params={"bridge": b}), c)  # noqa: E731
    default, off, on = run(), run(shift_fraction=0.0), run(mesh_shift_fraction=0.3)
    assert default.accepted and default.result.verdict.strict_valid
    assert np.array_equal(default.path.states, off.path.states)
    assert on.accepted and not np.array_equal(on.path.states, default.path.states)
