"""The default edge-checking resolution of a scene, and what set it (docs/validity.md).

Rule: ``resolution = min(cap, max(floor, t / (4 L)))``, where

- ``t`` is the thinnest part that can touch: the smallest positive thickness among the geoms of
  the agent-world pairs a checker tests (``validity.pairs.allowed_pairs``: contype/conaffinity,
  ``<exclude>``, the parent-child rule, explicit ``<pair>``). Visual geoms (contype =
  conaffinity = 0) and geoms that can only meet their own side never count; the agent's tested
  self pairs (``validity.pairs.self_pairs``) count too: two agent parts approach at up to twice
  the lever, i.e. t / 2 per step, still less than the t + t either needs to pass the other. A mesh's thickness
  is a low percentile over area-weighted samples (``meshes.mesh_thickness``), so slivers and
  degenerate triangles do not set it; zero-thickness surfaces are skipped (crossing one still
  needs the agent part's own thickness, which the minimum includes);
- ``L`` is the lever: an upper bound on how far any agent point moves per unit of space distance.
  SE(3): 1 (the rotation weight is the agent's bounding radius). Joints: ``sqrt(sum R_j^2)``,
  ``R_j`` the farthest reach of the geoms moved by joint ``j`` (1 for a slide joint), because
  ``|dx| <= sum R_j |dq_j| <= sqrt(sum R_j^2) |dq|``. Consecutive checked states are then at most
  ``t / 4`` apart in the workspace, and no part can pass through another between two checks;
- ``floor = max(1e-4 * extent, 0.005 * agent radius / L)``: never finer than half a percent of the
  agent's size (a step that small means a mis-measured sliver, not a real part) nor a ten-
  thousandth of the space's extent;
- ``cap = 0.01 * extent`` (OMPL's default).

``pathmod_resolution`` in the MJCF or ``--resolution`` replaces the rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

G = mujoco.mjtGeom


@dataclass(frozen=True)
class ResolutionRule:
    """The rule's outcome: the resolution and why (see the module docstring)."""

    resolution: float
    reason: str  # "given", "thinnest part", "floor" or "cap"
    geom: str | None = None  # the geom whose thickness set it (reason "thinnest part")
    thickness: float = math.inf  # t
    lever: float = 1.0  # L
    floor: float = 0.0
    cap: float = math.inf
    counted: int = 0  # geoms that took part

    def text(self, units: str = "") -> str:
        u = f" {units}" if units else ""
        if self.reason == "given":
            return f"resolution {self.resolution:.4g}{u} (given)"
        why = {"thinnest part": f"a quarter of {self.geom}'s thickness {self.thickness:.4g}"
                                + (f" over a lever of {self.lever:.3g}" if self.lever != 1.0 else ""),
               "floor": f"the floor (0.5% of the agent's size, or 1e-4 of the space's extent); the thinnest "
                        f"part, {self.geom} ({self.thickness:.4g}), would give less",
               "cap": "1% of the space's extent"}[self.reason]
        return f"resolution {self.resolution:.4g}{u}: {why}; {self.counted} geom(s) can touch"


def geom_thickness(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> float:
    """Smallest full dimension of a geom (inf for planes and height fields: half-spaces; a mesh
    measured robustly, 0 for a surface)."""
    t, size = int(m.geom_type[g]), m.geom_size[g]
    if t in (int(G.mjGEOM_PLANE), int(G.mjGEOM_HFIELD)):
        return math.inf
    if t in (int(G.mjGEOM_SPHERE), int(G.mjGEOM_CAPSULE)):
        return 2.0 * float(size[0])
    if t == int(G.mjGEOM_CYLINDER):  # a disc is as thin as its height
        return 2.0 * float(min(size[0], size[1]))
    if t in (int(G.mjGEOM_BOX), int(G.mjGEOM_ELLIPSOID)):
        return 2.0 * float(np.min(size[:3]))
    if t == int(G.mjGEOM_MESH):
        from .meshes import mesh_thickness, mujoco_ray
        mid = int(m.geom_dataid[g])
        va, vn, fa, fn = m.mesh_vertadr[mid], m.mesh_vertnum[mid], m.mesh_faceadr[mid], m.mesh_facenum[mid]
        v, f = np.asarray(m.mesh_vert[va:va + vn], float), np.asarray(m.mesh_face[fa:fa + fn])
        # MuJoCo's own ray caster on the compiled model: its BVH exists already, so 2048 rays cost
        # about 40 ms even on 10^5 triangles, where building Embree's scene first cost 0.2-0.4 s
        return mesh_thickness(v, f, ray=mujoco_ray(m, d, g))
    return 2.0 * float(np.min(m.geom_aabb[g, 3:]))


def lever(scene) -> float:
    """Upper bound on an agent point's displacement per unit of space distance (module docstring)."""
    if scene.space.kind == "se3":
        return 1.0
    m = scene.model
    agent_geoms = [int(g) for g in scene.agent_geoms]
    total = 0.0
    for j in scene.joint_ids:
        if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
            total += 1.0
            continue
        bj = int(m.jnt_bodyid[j])
        reach = 0.0
        for g in agent_geoms:
            b, r = int(m.geom_bodyid[g]), float(np.linalg.norm(m.geom_pos[g]) + m.geom_rbound[g])
            while b != bj and b > 0:  # up the chain: every fixed offset, every slide's travel
                r += float(np.linalg.norm(m.body_pos[b]))
                for k in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
                    if int(m.jnt_type[k]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
                        r += float(np.max(np.abs(m.jnt_range[k])))
                b = int(m.body_parentid[b])
            if b == bj:
                reach = max(reach, r + float(np.linalg.norm(m.jnt_pos[j])))
        total += reach ** 2
    return math.sqrt(total) if total > 0 else 1.0


def resolution_rule(scene) -> ResolutionRule:
    """The default resolution of ``scene`` (module docstring), with what set it."""
    from .validity.pairs import allowed_pairs
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    agent = [int(g) for g in scene.agent_geoms]
    aset = set(agent)
    pairs = allowed_pairs(m, agent, [g for g in range(m.ngeom) if g not in aset])
    if scene.self_allowed is not None:  # both geoms of a tested self pair can touch
        from .validity.pairs import self_pairs
        pairs |= set(self_pairs(m, agent, scene.self_allowed))
    counted = sorted({g for p in pairs for g in p})
    extent = scene.space.extent
    L = lever(scene)
    cap = 0.01 * extent
    floor = min(cap, max(1e-4 * extent, 0.005 * scene.bounding_radius / L))
    best, who = math.inf, None
    for g in counted:
        t = geom_thickness(m, d, g)
        if 0 < t < best:
            best, who = t, g
    name = None if who is None else (m.geom(who).name or f"geom #{who} (body {m.body(m.geom_bodyid[who]).name})")
    kw = dict(geom=name, thickness=best, lever=L, floor=floor, cap=cap, counted=len(counted))
    if not math.isfinite(best) or best / (4 * L) >= cap:
        return ResolutionRule(cap, "cap", **kw)
    if best / (4 * L) < floor:
        return ResolutionRule(floor, "floor", **kw)
    return ResolutionRule(best / (4 * L), "thinnest part", **kw)


def expected_checks(space, states, resolution: float) -> int:
    """States a whole-path check tests at ``resolution``: every node plus every edge's interior
    states (an upper bound: edges with an invalid end are skipped)."""
    q = np.asarray(states, float)
    if len(q) < 2:
        return len(q)
    n = np.maximum(1, np.ceil(space.distance_many(q[:-1], q[1:]) / resolution - 1e-9))
    return int(len(q) + np.sum(n - 1))
