"""An independent re-check of configurations, for tests: nothing here goes through pathmod's
collision model, pair tables or C loops.

- ``pairs``: the geom pairs MuJoCo itself would test, read off ``mj_collision`` on a copy of
  the scene's own model with a huge margin (every pair its filters let through reports a
  contact), kept when exactly one geom is the agent's, or (``self_pairs``, the default) both
  are, unless their two bodies touch at the scene's reference pose (FCL on the hulls, or raw
  ``mj_collision``) or are named in ``allowed`` (body name pairs: an SRDF's, the user's);
- ``fcl_depths``: per configuration, FCL on each geom's convex hull (scipy's hull of the mesh's
  vertices, not MuJoCo's) and FCL's primitives, posed by ``mj_kinematics``: the deepest
  penetration over those pairs (0 when touching, negative: the smallest separation);
- ``mj_colliding``: ``mj_collision`` on the scene's own model, any contact with ``dist < 0``
  on one of those pairs;
- ``triangles_colliding`` (``Independent(scene, triangles=True)``): FCL on each mesh's own
  triangles (a BVH built here from the model's mesh arrays), posed by ``mj_kinematics``: for
  the OMPL.app problems, whose meshes are far from convex (their hulls overlap everywhere).
"""

from __future__ import annotations

import copy

import fcl
import mujoco
import numpy as np
from scipy.spatial import ConvexHull

G = mujoco.mjtGeom


def _fcl_geom(m, g, triangles=False):
    t, s = int(m.geom_type[g]), m.geom_size[g]
    if t == G.mjGEOM_BOX:
        return fcl.Box(*(2 * s))
    if t == G.mjGEOM_SPHERE:
        return fcl.Sphere(float(s[0]))
    if t == G.mjGEOM_CAPSULE:
        return fcl.Capsule(float(s[0]), 2 * float(s[1]))
    if t == G.mjGEOM_CYLINDER:
        return fcl.Cylinder(float(s[0]), 2 * float(s[1]))
    if t == G.mjGEOM_ELLIPSOID:
        return fcl.Ellipsoid(*map(float, s))
    if t == G.mjGEOM_PLANE:
        return fcl.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0)
    if t == G.mjGEOM_MESH:
        mid = int(m.geom_dataid[g])
        v = np.asarray(m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]], float)
        if triangles:
            f = np.asarray(m.mesh_face[m.mesh_faceadr[mid]:m.mesh_faceadr[mid] + m.mesh_facenum[mid]])
            bvh = fcl.BVHModel()
            bvh.beginModel(len(f), len(v))
            bvh.addSubModel(v, f)
            bvh.endModel()
            return bvh
        hull = ConvexHull(v)
        faces = np.hstack([np.full((len(hull.simplices), 1), 3), hull.simplices]).ravel()
        return fcl.Convex(v, len(hull.simplices), faces)
    raise ValueError(f"independent check: geom type {t} not supported")


class Independent:
    def __init__(self, scene, self_pairs: bool = True, allowed=(), triangles: bool = False):
        self.scene = scene
        self.m = m = scene.model
        self.d = mujoco.MjData(m)
        agent = np.isin(m.geom_bodyid, scene.agent_bodies)
        probe = copy.copy(m)  # a deep copy
        probe.geom_margin[:] = 1e4
        if hasattr(probe, "body_margin"):  # the broadphase culls body pairs by these aggregates
            probe.body_margin[:] = 1e4
        probe.pair_margin[:] = 1e4
        dp = mujoco.MjData(probe)
        ref = np.array(scene.reference_qpos, float)
        dp.qpos[:] = ref
        mujoco.mj_kinematics(probe, dp)
        mujoco.mj_collision(probe, dp)
        pairs, selfs = set(), set()
        for c in dp.contact[:dp.ncon]:
            a, b = int(c.geom1), int(c.geom2)
            if agent[a] != agent[b]:
                pairs.add((a, b) if agent[a] else (b, a))
            elif self_pairs and agent[a] and agent[b]:
                selfs.add((min(a, b), max(a, b)))
        self.pairs = sorted(pairs)
        self._geoms = {g: _fcl_geom(m, g, triangles) for p in self.pairs + sorted(selfs) for g in p}
        bodies = lambda a, b: frozenset((int(m.geom_bodyid[a]), int(m.geom_bodyid[b])))
        named = {frozenset((m.body(x).id, m.body(y).id)) for x, y in allowed}
        # the reference pose, every joint of the space inside its range (out of range: the middle)
        x = ref[scene.qpos_adr]
        if scene.space.kind == "joints":
            lo, hi = np.asarray(scene.space.low), np.asarray(scene.space.high)
            ref[scene.qpos_adr] = np.where((x >= lo) & (x <= hi), x, (lo + hi) / 2)
        self.d.qpos[:] = ref
        mujoco.mj_kinematics(m, self.d)
        mujoco.mj_collision(m, self.d)
        touching = {bodies(int(c.geom1), int(c.geom2)) for c in self.d.contact[:self.d.ncon] if c.dist < 0}
        for a, b in selfs:
            if fcl.collide(self._obj(a), self._obj(b), fcl.CollisionRequest(), fcl.CollisionResult()):
                touching.add(bodies(a, b))
        #: body pairs allowed to touch: in contact at the reference pose, or named
        self.allowed = {p for p in touching | named if any(bodies(a, b) == p for a, b in selfs)}
        self.self_pairs = sorted(p for p in selfs if bodies(*p) not in self.allowed)
        self.pairs = sorted(pairs) + self.self_pairs

    def _pose(self, q):
        self.d.qpos[:] = self.scene.full_qpos(q)
        mujoco.mj_kinematics(self.m, self.d)

    def _obj(self, g):
        return fcl.CollisionObject(self._geoms[g], fcl.Transform(self.d.geom_xmat[g].reshape(3, 3).copy(),
                                                                 self.d.geom_xpos[g].copy()))

    def fcl_depths(self, qs) -> np.ndarray:
        out = np.empty(len(qs))
        for i, q in enumerate(qs):
            self._pose(q)
            worst = -np.inf
            for a, w in self.pairs:
                oa, ow = self._obj(a), self._obj(w)
                req = fcl.CollisionRequest(num_max_contacts=8, enable_contact=True)
                res = fcl.CollisionResult()
                if fcl.collide(oa, ow, req, res):
                    depth = max([c.penetration_depth for c in res.contacts] + [0.0])
                else:
                    dres = fcl.DistanceResult()
                    depth = -fcl.distance(oa, ow, fcl.DistanceRequest(), dres)
                worst = max(worst, depth)
            out[i] = worst
        return out

    def mj_colliding(self, qs) -> np.ndarray:
        want = set(self.pairs) | {(w, a) for a, w in self.pairs}
        out = np.empty(len(qs), bool)
        for i, q in enumerate(qs):
            self._pose(q)
            mujoco.mj_collision(self.m, self.d)
            out[i] = any(c.dist < 0 and (int(c.geom1), int(c.geom2)) in want for c in self.d.contact[:self.d.ncon])
        return out

    def triangles_colliding(self, qs) -> np.ndarray:
        """Per configuration: FCL finds a tested pair touching (``triangles=True``: exact
        triangle meshes; a body wholly inside a closed mesh is not seen, as with any BVH)."""
        out = np.empty(len(qs), bool)
        for i, q in enumerate(qs):
            self._pose(q)
            out[i] = any(fcl.collide(self._obj(a), self._obj(w), fcl.CollisionRequest(), fcl.CollisionResult())
                         for a, w in self.pairs)
        return out

