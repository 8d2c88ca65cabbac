"""The default resolution rule (pathmod.resolution) on models whose visual meshes, slivers and
filtered geoms set the old rule (the minimum over every geom) orders of magnitude too fine."""

import math

import mujoco
import numpy as np
import pytest

from pathmod.meshes import mesh_thickness
from pathmod.resolution import expected_checks, lever
from pathmod.scene import Scene
from pathmod.scenes import load_scene


def _box(lo, hi):
    """Closed box mesh: 8 vertices, 12 outward triangles."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], float)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def _mesh(name, v, f):
    return (f'<mesh name="{name}" inertia="shell" vertex="{" ".join(f"{x:.17g}" for x in v.ravel())}" '
            f'face="{" ".join(map(str, f.ravel()))}"/>')


def _slab_with_sliver():
    """A 0.3 thick slab whose top face carries a sliver: a thin strip 1e-5 above it (a modelling
    artefact: two nearly coincident faces over 0.2% of the area)."""
    v, f = _box((-1, -1, -0.15), (1, 1, 0.15))
    s = np.array([[0, 0, 0.15001], [0.1, 0, 0.15001], [0.1, 0.02, 0.15001], [0, 0.02, 0.15001]])
    return np.concatenate([v, s]), np.concatenate([f, [[8, 9, 10], [8, 10, 11]]])


XML = """<mujoco>
  <custom><numeric name="pathmod_bounds" data="-3 -3 -3 3 3 3"/></custom>
  <asset>{plate}{slab}{visual}</asset>
  <worldbody>
    <geom name="wall" type="box" pos="1.5 0 0" size="0.1 1 1"/>
    <geom name="slab" type="mesh" mesh="slab" pos="-1.8 0 0"/>
    <!-- a visual mesh 1e-4 thick, and geoms the agent cannot touch: -->
    <geom name="visual" type="mesh" mesh="visual" contype="0" conaffinity="0" pos="0 2 0"/>
    <geom name="mismatched" type="box" size="0.5 0.5 1e-4" pos="0 -2 0" contype="2" conaffinity="2"/>
    <body name="fixture" pos="0 0 2.5"><geom name="excluded" type="box" size="0.4 0.4 1e-4"/></body>
    <body name="agent">
      <freejoint/>
      <geom name="ball" type="sphere" size="0.2"/>
      <geom name="decal" type="box" size="0.1 0.1 1e-5" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <contact><exclude body1="agent" body2="fixture"/></contact>
</mujoco>"""


def scene():
    plate = _mesh("plate", *_box((0, 0, 0), (1, 1, 1e-4)))  # unused asset, thin too
    return Scene.from_xml(XML.format(plate=plate, slab=_mesh("slab", *_slab_with_sliver()),
                                     visual=_mesh("visual", *_box((-0.5, -0.5, 0), (0.5, 0.5, 1e-4)))))


def test_only_geoms_that_can_touch_count_and_slivers_do_not_set_it():
    s = scene()
    m = s.model
    # the old rule, the smallest thickness over every geom, would have been set by the slivers
    # and the filtered geoms: a quarter of 1e-5
    assert min(float(2 * m.geom_size[g, 2]) for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX) < 1e-3
    rule = s.resolution_rule
    assert rule.reason == "thinnest part" and rule.geom == "wall"
    assert rule.resolution == pytest.approx(0.05) and s.resolution == rule.resolution
    assert rule.counted == 3  # wall, slab, ball: not the visual mesh, the mismatched box, the excluded one, the decal
    # the slab mesh measures its real 0.3 (its minimum local thickness is the 1e-5 sliver)
    v, f = _slab_with_sliver()
    assert mesh_thickness(v, f, cache=False) == pytest.approx(0.3)
    assert "wall" in rule.text() and "0.05" in rule.text()


def test_mesh_thickness_without_embree_uses_mujocos_ray_caster():
    from pathmod.meshes import _measure, _standalone_mujoco_ray, mujoco_ray
    v, f = _slab_with_sliver()
    assert _measure(v, f, _standalone_mujoco_ray(v, f)) == pytest.approx(0.3)
    # on a scene's compiled model, in the mesh's own (recentred) frame
    s = scene()
    m, d = s.model, mujoco.MjData(s.model)
    mujoco.mj_kinematics(m, d)
    g = m.geom("slab").id
    mid = m.geom_dataid[g]
    mv = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
    mf = m.mesh_face[m.mesh_faceadr[mid]:m.mesh_faceadr[mid] + m.mesh_facenum[mid]]
    assert _measure(np.asarray(mv, float), np.asarray(mf), mujoco_ray(m, d, g)) == pytest.approx(0.3)


def test_the_floor_stops_a_real_sliver_part():
    """A part that really is 1e-6 thick cannot drive the resolution below the floor."""
    xml = XML.replace('size="0.1 1 1"', 'size="5e-7 1 1"').format(plate="", slab=_mesh("slab", *_slab_with_sliver()),
                                                                   visual=_mesh("visual", *_box((0, 0, 0), (1, 1, 1e-4))))
    s = Scene.from_xml(xml)
    rule = s.resolution_rule
    assert rule.reason == "floor" and rule.geom == "wall"
    assert rule.resolution == pytest.approx(max(1e-4 * s.space.extent, 0.005 * s.bounding_radius))


def test_joint_space_resolution_bounds_every_points_motion():
    """In joint space the rule divides by the lever: consecutive checked states move no geom of
    the arm by more than a quarter of the thinnest part."""
    s = load_scene("arm_shelf")
    rule = s.resolution_rule
    assert rule.lever > 1.0 and rule.resolution == pytest.approx(rule.thickness / 4 / rule.lever)
    m, d = s.model, mujoco.MjData(s.model)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(300):
        a = s.space.sample_uniform(rng, 1)[0]
        u = rng.normal(size=s.space.dim)
        b = a + rule.resolution * u / np.linalg.norm(u)
        pts = []
        for q in (a, b):
            d.qpos[:] = s.full_qpos(q)
            mujoco.mj_kinematics(m, d)
            # the far ends of every agent capsule
            ends = [d.geom_xpos[g] + sgn * d.geom_xmat[g].reshape(3, 3)[:, 2] * m.geom_size[g, 1]
                    for g in s.agent_geoms for sgn in (-1, 1)]
            pts.append(np.array(ends))
        worst = max(worst, float(np.linalg.norm(pts[1] - pts[0], axis=1).max()))
    assert 0 < worst <= rule.thickness / 4


def test_lever_of_a_free_body_is_one():
    assert lever(load_scene("walls")) == 1.0


def test_expected_checks_counts_nodes_and_edge_interiors():
    s = load_scene("walls")
    q = np.zeros((3, 7)); q[:, 3] = 1; q[1, 0] = 0.5; q[2, 0] = 0.6  # edges 0.5 and 0.1
    assert expected_checks(s.space, q, 0.05) == 3 + 9 + 1
    c = s.checker()
    c.edges_valid(q)
    assert c.stats.states == expected_checks(s.space, q, c.resolution)


def test_given_resolution_never_measures_meshes(tmp_path):
    s = scene()
    c = s.checker(resolution=0.1)
    assert c.resolution == 0.1 and "resolution_rule" not in s.__dict__
    assert math.isfinite(s.thinnest_part)


def test_thickness_is_cached_by_content(tmp_path, monkeypatch):
    import os
    from pathmod import meshes
    monkeypatch.setenv("PATHMOD_CACHE", str(tmp_path))
    v, f = _slab_with_sliver()
    assert mesh_thickness(v, f) == pytest.approx(0.3)
    assert len(os.listdir(tmp_path / "thickness")) == 1
    monkeypatch.setattr(meshes, "_measure", lambda *a: pytest.fail("measured again despite the cache"))
    assert mesh_thickness(v, f) == pytest.approx(0.3)  # read back exactly, not measured
    w = v.copy()
    w[0, 0] += 1e-9  # other content, other key
    assert meshes._key(w, f) != meshes._key(v, f)


def test_surface_sampler_is_trimeshs_bit_for_bit_without_importing_it():
    """``meshes.sample_surface`` draws what trimesh's ``sample.sample_surface`` draws from the same
    generator (so a thickness, and the resolution it sets, is the same with or without trimesh
    installed), on a real link mesh and on a mesh with slivers and a zero-area face."""
    import subprocess
    import sys
    trimesh = pytest.importorskip("trimesh")
    from pathmod.meshes import sample_surface
    m = load_scene("jaco_shelf").model
    k = int(np.argmax(m.mesh_facenum))
    v = np.asarray(m.mesh_vert[m.mesh_vertadr[k]:m.mesh_vertadr[k] + m.mesh_vertnum[k]], float)
    f = np.asarray(m.mesh_face[m.mesh_faceadr[k]:m.mesh_faceadr[k] + m.mesh_facenum[k]], np.int64)
    rng = np.random.default_rng(5)
    sv = rng.normal(size=(40, 3))
    sf = np.vstack([rng.integers(0, 40, size=(60, 3)), [[0, 0, 1]], [[3, 4, 3]]])
    for verts, faces in ((v, f), (sv, sf)):
        mine = sample_surface(verts, faces, 1024, np.random.default_rng(0))
        theirs = trimesh.sample.sample_surface(trimesh.Trimesh(verts, faces, process=False), 1024,
                                               seed=np.random.default_rng(0))
        assert np.array_equal(mine[0], theirs[0]) and np.array_equal(mine[1], theirs[1])
    # measuring a thickness does not import trimesh (a cold load's second or so)
    code = ("import sys, numpy as np; from pathmod.meshes import mesh_thickness;"
            "v = np.array([[0,0,0],[1,0,0],[0,1,0],[0,0,1.]]); f = np.array([[0,2,1],[0,1,3],[0,3,2],[1,2,3]]);"
            "mesh_thickness(v, f, ray=lambda o, d: np.full(len(o), 0.5), cache=False);"
            "print('trimesh' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
