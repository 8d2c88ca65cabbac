"""The large mesh problem (the synthetic Apartment, benchmarks.support.apartment) and the safety of the
default resolution on the OMPL.app problems: default repairs re-checked 10x finer."""

from __future__ import annotations

import os

import numpy as np
import pytest

from pathmod.metrics import evaluate
from pathmod.repair import make_settings, repair
from pathmod.scenes import load_scene
from pathmod.scenes.ompl_app import noisy_path, read_cfg, read_ompl_path, shipped_path
from pathmod.standard_parts import strict_valid

pytest.importorskip("trimesh")


@pytest.fixture(scope="module")
def apartment(tmp_path_factory):
    from benchmarks.support.apartment import write_apartment
    d = tmp_path_factory.mktemp("apartment")
    cfg = write_apartment(str(d), triangles=4000)  # the real layout, coarser chair legs
    return load_scene(cfg)


def test_apartment_is_read_as_ompl_app_reads_its_files(apartment):
    s = apartment
    cfg = read_cfg(s.source)
    assert cfg["bounds"] is None  # like Apartment.cfg: no volume, the environment's box instead
    from pathmod.scenes.ompl_app import read_mesh
    env, _ = read_mesh(cfg["world"])
    lo, hi = np.asarray(s.space.low), np.asarray(s.space.high)
    np.testing.assert_allclose(lo, env.min(0), atol=1e-3)
    np.testing.assert_allclose(hi, env.max(0), atol=1e-3)
    assert 650 < s.space.extent < 720  # Apartment's is about 681
    text = open(cfg["world"]).read()
    assert "<instance_node" in text and "<matrix>" in text and "<lines" in text
    # the start and goal of Apartment.cfg, upright (a turn about -z)
    np.testing.assert_allclose(s.start[:3], [241.81, 106.15, 36.46])
    np.testing.assert_allclose(np.abs(s.start[[3, 6]]), [0.00872654, 0.999962], atol=1e-6)


def test_slivers_do_not_set_the_resolution(apartment):
    from pathmod.meshes import mesh_thickness
    s = apartment
    rule = s.resolution_rule
    assert rule.resolution >= 0.25 and rule.thickness >= 0.99  # the piano's lid (1), not the slivers
    # the defects are there: a zero-area triangle, the picture 0.0006 off the wall at y = 160
    from pathmod.scenes.ompl_app import read_mesh
    v, f = read_mesh(read_cfg(s.source)["world"])
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert (area < 1e-9).sum() >= 1
    assert np.isclose(v[:, 1], 160 - 0.0006, atol=5e-5).any() and np.isclose(v[:, 1], 160, atol=1e-5).any()
    assert mesh_thickness(v, f, cache=False) >= 1.0


def test_shipped_path_is_a_valid_solution_in_ompls_printout_format(apartment):
    s = apartment
    text = open(os.path.splitext(s.source)[0] + ".path").read()
    assert text.startswith("Compound state [\nRealVectorState [")
    p = shipped_path(s)
    np.testing.assert_allclose(p.states[0], s.start, atol=1e-5)
    np.testing.assert_allclose(p.states[-1], s.goal, atol=1e-5)
    fine = s.checker(resolution=s.resolution / 10)
    m = evaluate(p, fine, s.start, s.goal)
    assert m.connects and m.colliding_nodes == 0 and m.invalid_edges == 0
    # it turns a quarter between the doors: the piano does not pass the second door sideways
    yaw = 2 * np.arctan2(p.states[:, 6], p.states[:, 3])
    assert np.ptp(np.unwrap(yaw)) > 1.4


def test_compound_and_line_path_formats_read_alike(tmp_path, apartment):
    from pathmod.scenes.ompl_app import write_ompl_path
    p = read_ompl_path(os.path.splitext(apartment.source)[0] + ".path")
    f = str(tmp_path / "lines.path")
    write_ompl_path(p, f)
    np.testing.assert_allclose(read_ompl_path(f), p, atol=1e-12)
    bad = tmp_path / "bad.path"
    bad.write_text("Compound state [\nRealVectorState [1 2]\nSO3State [0 0 0 1]\n]\n")
    from pathmod.scene import SceneError
    with pytest.raises(SceneError, match="RealVectorState"):
        read_ompl_path(str(bad))


def test_default_repair_of_the_operator_path_is_accepted_and_does_not_tunnel(apartment):
    s = apartment
    q = noisy_path(s, 0)
    checker = s.checker()
    m = evaluate(q, checker, s.start, s.goal)
    assert m.colliding_nodes > 10 and m.invalid_edges > 10  # an operator's path through furniture
    rep = repair(s, q, make_settings(seed=0), checker)
    assert rep.accepted and strict_valid(rep.path, checker)
    fine = evaluate(rep.path, s.checker(resolution=s.resolution / 10), s.start, s.goal)
    assert fine.connects and fine.colliding_nodes == 0 and fine.invalid_edges == 0


@pytest.mark.parametrize("name", ["cubicles", "Easy"])
def test_default_resolution_of_the_ompl_app_problems_does_not_tunnel(shared_dir, name):
    """cubicles' resolution is 2.44 (a quarter of its 9.75-thick walls): no edge of the noisy
    inputs that it passes collides when checked 10x finer, and the default repair is valid at 10x
    finer too: the ``sweep`` stage certifies the continuous motion of every edge (before it, a
    repaired edge hugging a wall could clip a corner between two checked states: 3 of 36 seeds
    on cubicles)."""
    s = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", f"{name}.cfg"))
    checker = s.checker()
    assert s.resolution_rule.reason == "thinnest part" and s.resolution > 2.0
    for seed in (0, 1):
        q = noisy_path(s, seed).states
        coarse, fine = checker.edges_valid(q), checker.edges_valid(q, resolution=s.resolution / 10)
        assert (~coarse).sum() > 0 and not (coarse & ~fine).any()
    rep = repair(s, s.original_path(), make_settings(seed=0), checker)
    assert rep.accepted and rep.result.verdict.strict_valid
    fine = evaluate(rep.path, s.checker(resolution=s.resolution / 10), s.start, s.goal)
    assert fine.connects and fine.colliding_nodes == 0 and fine.invalid_edges == 0


@pytest.mark.parametrize("seed", [7, 8, 29])
def test_default_repairs_that_grazed_a_wall_on_cubicles_are_valid_10x_finer(shared_dir, seed):
    """The seeds whose default repair (operator path and repair seeded alike) had one edge clip a
    wall's corner between checked states before the ``sweep`` stage (with partial-shortcut in the
    pipeline; 7, 17 and 23 without it): every node and edge is valid at a tenth of the
    resolution now."""
    s = load_scene(os.path.join(shared_dir, "scenes", "ompl_app", "cubicles.cfg"))
    rep = repair(s, noisy_path(s, seed), make_settings(seed=seed), s.checker())
    assert rep.accepted and rep.result.verdict.strict_valid
    fine = evaluate(rep.path, s.checker(resolution=s.resolution / 10), s.start, s.goal)
    assert fine.connects and fine.colliding_nodes == 0 and fine.invalid_edges == 0
