"""MuJoCo and FCL agree on every built-in scene, except within a small distance of contact."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from pathmod.scenes import builtin_names, load_scene
from pathmod.validity.fcl_checker import allowed_pairs

N_UNIFORM, N_NEAR = 3000, 3000


def near_obstacle_samples(scene, rng, n):
    """Configurations whose agent origin is within about one agent radius of a world geom's box
    surface, with random orientations: both answers occur often, and so does grazing contact."""
    m, d = scene.model, mujoco.MjData(scene.model)
    q = scene.space.sample_uniform(rng, n)
    if scene.space.kind != "se3":  # joint spaces: near the original path's nodes instead
        nodes = scene.original_path().states if scene.original_factory else q
        return np.concatenate([scene.space.sample_near(rng, nodes[rng.integers(len(nodes))], 0.1 * scene.space.extent)
                               for _ in range(n)])
    mujoco.mj_kinematics(m, d)
    unbounded = (int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_HFIELD))
    world = [g for g in range(m.ngeom) if g not in set(scene.agent_geoms) and int(m.geom_type[g]) not in unbounded]
    r = scene.bounding_radius
    for i in range(n):
        g = world[rng.integers(len(world))]
        c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        R = d.geom_xmat[g].reshape(3, 3)
        local = rng.uniform(-h, h)
        axis = rng.integers(3)
        local[axis] = np.sign(rng.uniform(-1, 1)) * h[axis] + rng.normal(0, r)  # near a face
        q[i, :3] = d.geom_xpos[g] + R @ (c + local)
    lo, hi = np.array(scene.space.low), np.array(scene.space.high)
    q[:, :3] = np.clip(q[:, :3], lo, hi)
    return q


def boundary_samples(scene, checker, free, hit, iters=30):
    """Bisect the motion between free and colliding configurations (by ``checker``) down to
    contact: pairs of configurations a hair's breadth either side of the contact boundary."""
    n = min(len(free), len(hit))
    lo, hi = np.zeros(n), np.ones(n)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        qs = np.stack([scene.space.interpolate(free[i], hit[i], [mid[i]])[0] for i in range(n)])
        ok = checker.valid_batch(qs)
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    at = lambda t: np.stack([scene.space.interpolate(free[i], hit[i], [t[i]])[0] for i in range(n)])
    return np.concatenate([at(lo), at(hi)])


def signed_distance(scene, pairs, q, cap):
    """Smallest signed agent-world distance (MuJoCo's mj_geomDistance), capped at ``cap``."""
    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = scene.full_qpos(q)
    mujoco.mj_kinematics(m, d)
    return min(mujoco.mj_geomDistance(m, d, a, w, cap, None) for a, w in pairs)


def _primitive_scenes() -> list[str]:
    """Built-ins where MuJoCo is exact: no colliding non-convex mesh (a robot's link meshes collide
    as convex hulls in MuJoCo and as triangles in FCL: they differ by design, docs/validity.md)."""
    from pathmod.scene import nonconvex_mesh
    return [n for n in builtin_names() if nonconvex_mesh(load_scene(n).model) is None]


@pytest.mark.parametrize("name", _primitive_scenes())
def test_mujoco_and_fcl_agree(name):
    scene = load_scene(name)
    mj, fc = scene.checker("mujoco"), scene.checker("fcl")
    rng = np.random.default_rng([11, len(name)])
    Q = np.concatenate([scene.space.sample_uniform(rng, N_UNIFORM), near_obstacle_samples(scene, rng, N_NEAR)])
    a, b = mj.valid_batch(Q), fc.valid_batch(Q)
    # both answers occur in numbers
    assert 0.02 < a.mean() < 0.98, (name, a.mean())
    agree = (a == b).mean()
    assert agree > 0.995, (name, agree)
    # and right at the contact boundary, where disagreement is allowed (but must be close)
    free, hit = Q[a & b], Q[~a & ~b]
    B = boundary_samples(scene, mj, free[:300], hit[rng.permutation(len(hit))[:300]])
    Q = np.concatenate([Q, B])
    a, b = np.concatenate([a, mj.valid_batch(B)]), np.concatenate([b, fc.valid_batch(B)])
    # every disagreement is at grazing contact: |signed distance| below a tolerance that is
    # tiny against the scene (1e-3 of the agent's bounding radius)
    tol = 1e-3 * scene.bounding_radius
    agent = [int(g) for g in scene.agent_geoms]
    world = [g for g in range(scene.model.ngeom) if g not in agent]
    pairs = sorted(allowed_pairs(scene.model, agent, world)) + list(fc.self_pairs or ())  # both test self pairs
    for i in np.flatnonzero(a != b):
        dist = signed_distance(scene, pairs, Q[i], cap=1.0)
        # (a deep disagreement may be MuJoCo's capsule-piercing-box miss: docs/validity.md)
        assert abs(dist) < tol, (f"{name}: config {Q[i].tolist()} mujoco valid={a[i]} fcl valid={b[i]}, "
                                 f"signed distance {dist:.3g} (tolerance {tol:.3g})")
