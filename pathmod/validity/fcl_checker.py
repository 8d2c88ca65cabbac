"""FCL validity checker: exact triangle meshes, built from the same MJCF model as the scene.

(About 650 lines: the geometry, the pair filters, the poses, the check loops and the distances
all use one checker's FCL objects; coal's margin tests mirror the same meshes.)

(About 430 lines: the geometry conversion, the per-state poses and the one-mesh-body loops share
the checker's FCL objects; split, each would rebuild or re-pass them.)

Geometry (MuJoCo geom -> FCL):

- box, sphere, capsule, cylinder, ellipsoid -> the FCL primitive of the same size (FCL's capsule
  and cylinder share MuJoCo's local z axis; the ellipsoid is tested by GJK on its implicit
  support function, exact up to GJK's tolerance);
- plane -> ``fcl.Halfspace`` (MuJoCo collides a plane as the half-space below it, ``z <= 0`` in
  the geom frame, unbounded, whatever its visual size);
- mesh -> ``fcl.BVHModel`` of the mesh's own triangles. MuJoCo collides a mesh as its convex
  hull; FCL does not, so a wall with a hole modelled as one mesh is solid to MuJoCo and has a
  hole for FCL. A BVH tests surfaces only: a body entirely inside a closed mesh, touching no
  triangle, is *not* reported as colliding;
- height fields and SDF geoms that can collide are refused (ValueError); geoms that never
  collide (contype = conaffinity = 0, say visual meshes) are not converted at all.

Which pairs are tested follows ``mj_collision``'s filters exactly: only agent-world pairs; a
pair collides iff ``(ct1 & ca2) || (ct2 & ca1)``, the two geoms are not on the same weld body,
not parent and child through welds (unless ``filterparent`` is disabled; the world body is
exempt), not excluded by ``<exclude>``; explicit ``<pair>`` elements are added regardless. Margins
are ignored (as the MuJoCo checker zeroes them): touching or penetrating is a collision.

Poses: world geoms are placed once at the scene's reference pose. For a single free body the agent geom poses are
computed for the whole batch in numpy; otherwise (joint-space arms) ``mj_kinematics`` runs per
configuration on ``scene.full_qpos(q)``. Each agent geom is queried against an FCL broadphase
(``DynamicAABBTreeCollisionManager``) holding exactly the world geoms it may collide with, so the
Python callback runs only for pairs whose bounding boxes overlap.

Penetration depth and normals: ``contacts(q)`` / ``penetration(q)`` return FCL's contacts. FCL
reports a contact normal and depth for primitive pairs; for mesh pairs the depth is a per-triangle
estimate, much less reliable than MuJoCo's (which, however, sees the convex hull). Prefer the
MuJoCo checker's values for retraction on primitive scenes.
"""

from __future__ import annotations

import math

import fcl
import mujoco
import numpy as np

from ..space import cross3, quat_mul
from .base import Checker
from .mujoco_checker import Contact
from .pairs import allowed_pairs

G = mujoco.mjtGeom


def geom_to_fcl(m: mujoco.MjModel, g: int) -> fcl.CollisionGeometry:
    """The FCL geometry of MuJoCo geom ``g``, in the geom's own frame."""
    t, s = int(m.geom_type[g]), m.geom_size[g]
    if t == G.mjGEOM_BOX:
        return fcl.Box(2 * s[0], 2 * s[1], 2 * s[2])
    if t == G.mjGEOM_SPHERE:
        return fcl.Sphere(float(s[0]))
    if t == G.mjGEOM_CAPSULE:
        return fcl.Capsule(float(s[0]), 2 * float(s[1]))
    if t == G.mjGEOM_CYLINDER:
        return fcl.Cylinder(float(s[0]), 2 * float(s[1]))
    if t == G.mjGEOM_ELLIPSOID:
        return fcl.Ellipsoid(float(s[0]), float(s[1]), float(s[2]))
    if t == G.mjGEOM_PLANE:
        return fcl.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0)
    if t == G.mjGEOM_MESH:
        mid = int(m.geom_dataid[g])
        va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
        fa, fn = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
        bvh = fcl.BVHModel()
        bvh.beginModel(fn, vn)
        bvh.addSubModel(np.asarray(m.mesh_vert[va:va + vn], float), np.asarray(m.mesh_face[fa:fa + fn]))
        bvh.endModel()
        return bvh
    name = m.geom(g).name or f"#{g}"
    raise ValueError(f"FCL checker: geom {name} has unsupported type {mujoco.mjtGeom(t).name}")


def _pose_in_floats(local_pos, local_quat):
    """``FclChecker._poses_rigid`` for one geom and one state, in Python floats: the same
    operations in the same order, so the same values bit for bit (checked on 200,000 random
    states), at about 2 us a state against 50-65 us per numpy call. ``row``: x y z qw qx qy qz."""
    lx, ly, lz = local_pos
    bw, bx, by, bz = local_quat
    sqrt = math.sqrt

    def pose(row):
        px, py, pz, w, x, y, z = row
        n = sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / n, x / n, y / n, z / n
        t0, t1, t2 = 2.0 * (y * lz - z * ly), 2.0 * (z * lx - x * lz), 2.0 * (x * ly - y * lx)
        return ([px + lx + w * t0 + (y * t2 - z * t1), py + ly + w * t1 + (z * t0 - x * t2),
                 pz + lz + w * t2 + (x * t1 - y * t0)],
                [w * bw - x * bx - y * by - z * bz, w * bx + x * bw + y * bz - z * by,
                 w * by - x * bz + y * bw + z * bx, w * bz + x * by - y * bx + z * bw])
    return pose


class FclChecker(Checker):
    """Exact (triangle-level) collision checking with python-fcl. Not thread safe."""

    name = "fcl"
    supports_contacts = True
    supports_distance = True

    def __init__(self, scene, resolution: float):
        super().__init__(scene.space, resolution)
        self.scene = scene
        m = self.model = scene.model
        self.adr = np.asarray(scene.qpos_adr)
        self.data = mujoco.MjData(m)
        self.data.qpos[:] = scene.reference_qpos
        mujoco.mj_kinematics(m, self.data)  # world poses at the reference pose
        agent = [int(g) for g in scene.agent_geoms]
        aset = set(agent)
        world = [g for g in range(m.ngeom) if g not in aset]
        pairs = allowed_pairs(m, agent, world)
        self._geoms: dict[int, fcl.CollisionGeometry] = {}
        self.world_objects: dict[int, fcl.CollisionObject] = {}
        for w in sorted({w for _, w in pairs}):
            obj = fcl.CollisionObject(self._geom(w))
            self._place(obj, self.data.geom_xpos[w], self.data.geom_xmat[w])
            self.world_objects[w] = obj
        # one broadphase per distinct set of partner world geoms (usually a single one)
        managers: dict[tuple[int, ...], fcl.DynamicAABBTreeCollisionManager] = {}
        self.agent_objects: dict[int, fcl.CollisionObject] = {}
        # (agent geom, its object, broadphase of its bounded partners or None, unbounded partners)
        self._queries: list[tuple] = []
        self.partners: dict[int, tuple[int, ...]] = {}
        # half-spaces have infinite bounding boxes, which crash FCL's AABB tree: test them pairwise
        unbounded = {w for w in self.world_objects if m.geom_type[w] == G.mjGEOM_PLANE}
        # FCL's distance between a mesh (BVH) and a Halfspace crashes (python-fcl 0.7, seen with a
        # Jaco over a plane floor): distances to a plane are taken to a 2 km box whose top face is
        # the plane, the same distance anywhere within a kilometre of the geom's origin
        self._distance_objects = dict(self.world_objects)
        for w in unbounded:
            R = self.data.geom_xmat[w].reshape(3, 3)
            half = 1e3
            obj = fcl.CollisionObject(fcl.Box(2 * half, 2 * half, 2 * half))
            self._place(obj, self.data.geom_xpos[w] - half * R[:, 2], self.data.geom_xmat[w])
            self._distance_objects[w] = obj
        mesh = lambda g: m.geom_type[g] == G.mjGEOM_MESH  # noqa: E731
        # FCL's contact between two BVHs is a per-triangle estimate (``contacts``)
        self.contacts_estimated = any(mesh(a) and mesh(w) for a, w in pairs)
        for a in agent:
            partners = tuple(sorted(w for aa, w in pairs if aa == a))
            self.partners[a] = partners
            if not partners:  # never collides (e.g. a visual-only geom): no FCL geometry needed
                continue
            obj = fcl.CollisionObject(self._geom(a))
            self.agent_objects[a] = obj
            bounded = tuple(w for w in partners if w not in unbounded)
            if bounded and bounded not in managers:
                mgr = fcl.DynamicAABBTreeCollisionManager()
                mgr.registerObjects([self.world_objects[w] for w in bounded])
                mgr.setup()
                managers[bounded] = mgr
            direct = [self.world_objects[w] for w in partners if w in unbounded]
            mgr = managers.get(bounded)
            if len(bounded) == 1:  # one partner (a mesh scene's environment): no broadphase, no callback
                direct.append(self.world_objects[bounded[0]])
                mgr = None
            self._queries.append((a, obj, mgr, direct))
        self._managers = managers
        # the agent's tested self pairs (validity/pairs.self_pairs, minus the allowed-collision
        # matrix), tested pairwise after the world: both objects move
        from .pairs import self_pairs
        self.self_pairs = (None if scene.self_allowed is None
                           else self_pairs(m, agent, scene.self_allowed))
        for g in {g for p in self.self_pairs or () for g in p}:
            if g not in self.agent_objects:
                self.agent_objects[g] = fcl.CollisionObject(self._geom(g))
        self._self = [(self.agent_objects[a], self.agent_objects[b]) for a, b in self.self_pairs or ()]
        queried = {q[0] for q in self._queries}
        self._posed_extra = [(g, o) for g, o in self.agent_objects.items() if g not in queried]
        self._request = fcl.CollisionRequest()
        # the one mesh body's walks (``_first_invalid_one``): a result FCL fills and nothing
        # reads, and the position setTranslation copies from (np.array per state cost 0.2 us more)
        self._result, self._position = fcl.CollisionResult(), np.empty(3)
        self._body_fns, self._body_ts = None, np.empty(0)  # the mesh body's C poses (``_body_c``)
        # single free body: geom poses = body pose * fixed local offset, vectorised per batch
        self._rigid = scene.space.kind == "se3" and len(scene.agent_bodies) == 1
        # one free body, one agent geom, no self pairs, no broad phase: ``_first_invalid_one``
        self._one = None
        if self._rigid and len(self._queries) == 1 and not self._self and self._queries[0][2] is None:
            self._one = (self._queries[0][1], list(self._queries[0][3]))
        if self._rigid:
            q_idx = [q[0] for q in self._queries]
            self._local_pos = np.asarray(m.geom_pos[q_idx], float)
            self._local_quat = np.asarray(m.geom_quat[q_idx], float)
        if self._one is not None:
            self._pose_one = _pose_in_floats(self._local_pos[0].tolist(), self._local_quat[0].tolist())

    def _geom(self, g: int) -> fcl.CollisionGeometry:
        # share one FCL geometry between objects of the same geom (BVH building is the costly part)
        if g not in self._geoms:
            self._geoms[g] = geom_to_fcl(self.model, g)
        return self._geoms[g]

    @staticmethod
    def _place(obj: fcl.CollisionObject, pos, xmat) -> None:
        obj.setRotation(xmat.reshape(3, 3))
        obj.setTranslation(pos)

    # --- poses -----------------------------------------------------------------------
    def _poses_rigid(self, qs: np.ndarray):
        """(n, k, 3) positions and (n, k, 4) quaternions of the queried agent geoms."""
        p, q = qs[:, None, :3], qs[:, None, 3:7]
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        lp = self._local_pos[None]
        # rotate local offsets by q: v + 2 w (u x v) + 2 u x (u x v), u = vector part
        w, u = q[..., :1], q[..., 1:]
        t = 2.0 * cross3(u, lp)
        pos = p + lp + w * t + cross3(u, t)
        quat = quat_mul(q, self._local_quat[None])
        return pos, quat

    def _collides_now(self) -> bool:
        req, collide, Result = self._request, fcl.collide, fcl.CollisionResult
        for o1, o2 in self._self:
            if collide(o1, o2, req, Result()):
                return True
        for _, obj, mgr, direct in self._queries:
            for w in direct:
                if collide(obj, w, req, Result()):
                    return True
            if mgr is not None:
                hit = [False]

                def cb(o1, o2, _):
                    if collide(o1, o2, req, Result()):
                        hit[0] = True
                    return hit[0]

                mgr.collide(obj, None, cb)
                if hit[0]:
                    return True
        return False

    def _collision_free(self, qs: np.ndarray) -> np.ndarray:
        out = np.empty(len(qs), dtype=bool)
        if not self._queries and not self._self:
            out[:] = True
            return out
        if self._one is not None:  # (``_first_invalid_one``'s fast path)
            obj, direct = self._one
            req, collide, res = self._request, fcl.collide, self._result
            setq, sett, p = obj.setQuatRotation, obj.setTranslation, self._position
            posed = self._posed_rows(qs)  # (quaternion, position) rows from C (``_walk_posed``) ...
            if posed is None:  # ... or from the Python floats
                posed = [[*quat, *pos] for pos, quat in map(self._pose_one, qs.tolist())]
            for i, r in enumerate(posed):
                setq(r)  # FCL reads the quaternion's 4 values, the row's first
                p[0], p[1], p[2] = r[4], r[5], r[6]
                sett(p)
                free = True
                for w in direct:
                    if collide(obj, w, req, res):
                        free, res = False, fcl.CollisionResult()  # (``_first_invalid_one``)
                        break
                out[i] = free
            self._result = res
            return out
        if self._rigid:
            pos, quat = self._poses_rigid(qs)
            objs = [q[1] for q in self._queries]
            for i in range(len(qs)):
                for k, obj in enumerate(objs):
                    obj.setQuatRotation(quat[i, k])
                    obj.setTranslation(pos[i, k])
                out[i] = not self._collides_now()
            return out
        for i, q in enumerate(qs):
            self._pose_from_kinematics(q)
            out[i] = not self._collides_now()
        return out

    def first_invalid(self, qs) -> int:
        """The first of ``qs`` out of bounds or colliding (``len(qs)`` if none), one state at a
        time with the poses ``valid_batch`` uses (so the same answers), stopping there."""
        qs = np.asarray(qs, dtype=np.float64)
        if qs.ndim == 1:
            qs = qs[None, :]
        if self._one is not None:
            fns = self._body_c()
            if fns is None:
                return self._first_invalid_one(qs.tolist())
            qs = np.ascontiguousarray(qs)
            n, base = len(qs), qs.ctypes.data
            _, _, c, o = self._body_io
            for c0 in range(0, n, 8):
                m = min(n - c0, 8)
                k = fns[1](base + 56 * c0, m, c, 1, o)
                if k < 0:  # a zero quaternion: the Python walk from there raises where it did
                    return c0 + self._first_invalid_one(qs[c0:].tolist())
                j = self._walk_posed(k, m)
                if j < m:
                    return c0 + j
            return n
        inb = self.space.in_bounds_many(qs)
        n, k = len(qs), len(qs)
        if self._rigid and self._queries:
            stop = n if inb.all() else int(np.argmin(inb))  # poses of the states before the first out of bounds
            pos, quat = self._poses_rigid(qs[:stop])
            objs = [q[1] for q in self._queries]
        for i in range(n):
            # counted as it is checked (``k + 1`` in all), so that a time budget's hard stop
            # (``pathmod.budget``) falls between two states, not after a whole strict edge
            self.stats.states += 1
            if not inb[i]:
                k = i
                break
            if not self._queries and not self._self:
                continue
            if self._rigid:
                for j, obj in enumerate(objs):
                    obj.setQuatRotation(quat[i, j])
                    obj.setTranslation(pos[i, j])
            else:
                self._pose_from_kinematics(qs[i])
            if self._collides_now():
                k = i
                break
        return k

    def _first_invalid_one(self, rows) -> int:
        """``first_invalid`` for one free body against one world object set without a broad
        phase (``_one``: every mesh scene), with the same poses and answers: the bounds, the
        pose (``_pose_in_floats``) and FCL per state in Python floats, only as far as the walk
        goes. The per-state Python was about a third of a spirelli bridge's time, and the
        batch's numpy pose 50-65 us a call where a walk checks 3-4 states on average. ``rows``:
        states as lists of floats, in order (an iterator is read only as far as the walk)."""
        obj, direct = self._one
        stats, req, collide, pose, res = self.stats, self._request, fcl.collide, self._pose_one, self._result
        setq, sett, p = obj.setQuatRotation, obj.setTranslation, self._position
        first, rest = direct[0], direct[1:]
        (lx, hx), (ly, hy), (lz, hz) = self._bounds
        i = -1
        for i, row in enumerate(rows):
            # counted as checked (see ``first_invalid``), 16 at a time: the count's hook
            # (``budget.hard_stop``) cost 0.6 us a state, a tenth of the walk's Python
            if i & 15 == 15:
                stats.states += 16
            if not (lx <= row[0] <= hx and ly <= row[1] <= hy and lz <= row[2] <= hz):  # NaN too
                break
            (p[0], p[1], p[2]), quat = pose(row)
            setq(quat)
            sett(p)
            # one result for every call until a collision adds its contact to it (python-fcl
            # fills it; nothing here reads it): a new one then
            if collide(obj, first, req, res) or (rest and any(collide(obj, w, req, res) for w in rest)):
                self._result = fcl.CollisionResult()
                break
        else:  # every state valid
            i += 1
            if i & 15:
                stats.states += i & 15
            return i
        if (i + 1) & 15:
            stats.states += (i + 1) & 15
        return i

    def edge_first_invalid(self, a, b, ts) -> int:
        """``Checker.edge_first_invalid``; for the one mesh body (``_one``) the states are
        interpolated and posed in C 8 at a time (``pathmod_body_edge``: ``SE3Space.interpolator``'s
        states and ``_pose_in_floats``' poses bit for bit) and checked by FCL one at a time, so a
        blocked edge computes little more than the states it checks (the Python's interpolation
        and pose were 2.1 us a state, the batch interpolation before them 25 us a call). Without
        the C loops, the same in Python floats (``_first_invalid_one``)."""
        if self._one is None:
            return super().edge_first_invalid(a, b, ts)
        fns = self._body_c()
        if fns is None:
            return self._first_invalid_one(map(self.space.interpolator(a, b), np.asarray(ts, dtype=np.float64).tolist()))
        ts = np.asarray(ts, dtype=np.float64)
        n = len(ts)
        ra, rb, lin, theta, s = self.space.slerp_params(a, b)
        self._body_edge[:] = [*ra, *rb, lin, theta, s]
        self._posing(n)
        self._body_ts[:n] = ts
        e, t, c, o = self._body_io
        edge = fns[0]
        for c0 in range(0, n, 8):  # 8 states at a time: a spirelli walk stops after 5 of 23 on average
            m = min(n - c0, 8)
            k = edge(e, t + 8 * c0, m, c, o)
            if k < 0:  # a zero quaternion: the Python walk from there raises where it did
                return c0 + self._first_invalid_one(map(self.space.interpolator(a, b), ts[c0:].tolist()))
            j = self._walk_posed(k, m)
            if j < m:
                return c0 + j
        return n

    def _body_c(self):
        """``_collide.c``'s (``pathmod_body_edge``, ``pathmod_body_rows``): the one mesh body's
        states and poses in C, the Python's floats bit for bit; None without the C loops (no
        compiler, ``PATHMOD_NO_CLOOP``): the Python walk then (``_first_invalid_one``)."""
        got = self._body_fns
        if got is None:
            from . import cloop
            lib = cloop.load()
            got = self._body_fns = False if lib is None else (lib.pathmod_body_edge, lib.pathmod_body_rows)
            (lx, hx), (ly, hy), (lz, hz) = self._bounds
            self._body_const = np.array([*self._local_pos[0].tolist(), *self._local_quat[0].tolist(), lx, ly, lz, hx, hy, hz])
            self._body_edge = np.empty(17)
            self._posing(64)
        return got or None

    def _posing(self, n: int) -> np.ndarray:
        """The C poses' buffer (and the fractions'), for at least ``n`` states."""
        if n > len(self._body_ts):
            self._body_out = np.empty((max(n, 2 * len(self._body_ts)), 7))
            self._body_ts = np.empty(len(self._body_out))
            self._body_io = (self._body_edge.ctypes.data, self._body_ts.ctypes.data,
                             self._body_const.ctypes.data, self._body_out.ctypes.data)
        return self._body_out

    def _posed_rows(self, qs: np.ndarray):
        """The C poses of ``qs`` as lists (quaternion, then position), or None (no C loops)."""
        fns = self._body_c()
        if fns is None or not len(qs):
            return None
        qs = np.ascontiguousarray(qs, dtype=np.float64)
        out = self._posing(len(qs))
        k = fns[1](qs.ctypes.data, len(qs), self._body_io[2], 0, self._body_io[3])
        return out[:k].tolist() if k == len(qs) else None

    def _walk_posed(self, k: int, n: int) -> int:
        """``_first_invalid_one``'s walk over up to 8 states whose poses C computed
        (``_body_out``: the first ``k`` of ``n`` are in bounds): FCL per state, stopping at the
        first collision, or at state ``k`` when it is out of bounds; counted once checked."""
        obj, direct = self._one
        req, collide, res, p = self._request, fcl.collide, self._result, self._position
        setq, sett = obj.setQuatRotation, obj.setTranslation
        first, rest = direct[0], direct[1:]
        for j, r in enumerate(self._body_out[:k].tolist()):
            setq(r)  # FCL reads the quaternion's 4 values, the row's first
            p[0], p[1], p[2] = r[4], r[5], r[6]
            sett(p)
            if collide(obj, first, req, res) or (rest and any(collide(obj, w, req, res) for w in rest)):
                self._result = fcl.CollisionResult()  # (``_first_invalid_one``)
                self.stats.states += j + 1
                return j
        self.stats.states += k + (k < n)  # with the state out of bounds, checked
        return k

    def _collision_free_one(self, q: np.ndarray) -> bool:
        if not self._queries and not self._self:
            return True
        self._pose_from_kinematics(q)  # one mj_kinematics beats the vectorised path for one state
        return not self._collides_now()

    def _pose_from_kinematics(self, q: np.ndarray) -> None:
        d = self.data
        d.qpos[self.adr] = q
        mujoco.mj_kinematics(self.model, d)
        for a, obj, *_ in self._queries:
            self._place(obj, d.geom_xpos[a], d.geom_xmat[a])
        for a, obj in self._posed_extra:
            self._place(obj, d.geom_xpos[a], d.geom_xmat[a])

    def _set_pose(self, q: np.ndarray) -> None:
        q = np.asarray(q, float)
        if self._rigid:
            pos, quat = self._poses_rigid(q[None])
            for k, (_, obj, *_) in enumerate(self._queries):
                obj.setQuatRotation(quat[0, k])
                obj.setTranslation(pos[0, k])
        else:
            self._pose_from_kinematics(q)

    # --- diagnostics -----------------------------------------------------------------
    def contacts(self, q, max_per_pair: int = 4) -> list[Contact]:
        """Agent-world contacts at ``q`` (pairwise, slow; for diagnostics and retraction).

        ``normal`` is the direction that separates the agent; ``depth`` is FCL's penetration
        estimate (exact for primitive pairs, a per-triangle estimate for meshes).
        """
        self._set_pose(q)
        req = fcl.CollisionRequest(num_max_contacts=max_per_pair, enable_contact=True)
        out = []
        for a, obj, *_ in self._queries:
            for w in self.partners[a]:
                res = fcl.CollisionResult()
                if fcl.collide(obj, self.world_objects[w], req, res):
                    for c in res.contacts:
                        n = -np.asarray(c.normal, float)  # FCL's normal points from o1 (agent) to o2
                        nn = np.linalg.norm(n)
                        out.append(Contact(max(0.0, float(c.penetration_depth)), n / nn if nn > 0 else n,
                                           np.asarray(c.pos, float), a, w))
        for (a, b), (o1, o2) in zip(self.self_pairs or (), self._self):
            res = fcl.CollisionResult()
            if fcl.collide(o1, o2, req, res):
                for c in res.contacts:
                    n = -np.asarray(c.normal, float)
                    nn = np.linalg.norm(n)
                    out.append(Contact(max(0.0, float(c.penetration_depth)), n / nn if nn > 0 else n,
                                       np.asarray(c.pos, float), a, b))
        return out

    def distance(self, q) -> float:
        """Smallest agent-world distance at ``q`` over the tested pairs (0 when in contact), and
        half of each tested self pair's (two agent points approach at up to twice the lever:
        ``validity.distance``)."""
        return float(self.distances(np.asarray(q, float)[None])[0])

    def distances(self, qs, cap=None) -> np.ndarray:
        """``distance`` of each of ``qs``, with the poses ``valid_batch`` uses (a free body's for
        the whole batch in numpy: one state's pose through ``_set_pose`` cost 4x FCL's distance
        query itself on cubicles). ``cap`` (one value for all states, or one per state): a lower
        bound that reaches it is enough there (the sweep's certificate uses no more). For the
        one mesh body with coal installed (``_capped_distances``) a state is then given a
        value just above its cap, or a fraction of it, where a margin test proves the distance
        at least that; elsewhere, and without a cap, FCL measures the whole distance."""
        qs = np.asarray(qs, dtype=np.float64).reshape(-1, self.space.dim)
        out = np.full(len(qs), np.inf)
        if not self._queries and not self._self:
            return out
        if cap is not None and self.use_coal:
            mirror = self._coal_mirror()
            if mirror is not None:
                return self._capped_distances(mirror, qs, cap)
        req, dist, Result = fcl.DistanceRequest(), fcl.distance, fcl.DistanceResult
        pairs = [(obj, [self._distance_objects[w] for w in self.partners[a]]) for a, obj, *_ in self._queries]
        if self._rigid:
            pos, quat = self._poses_rigid(qs)
        from ..budget import check
        for i in range(len(qs)):
            if i % 64 == 0:
                check(self.stats)  # a repair's time budget bounds distances too (the sweep's, 49 s on an arm)
            if self._rigid:
                for k, (obj, _) in enumerate(pairs):
                    obj.setQuatRotation(quat[i, k])
                    obj.setTranslation(pos[i, k])
            else:
                self._pose_from_kinematics(qs[i])
            out[i] = min([dist(obj, w, req, Result()) for obj, ws in pairs for w in ws]
                         + [0.5 * dist(o1, o2, req, Result()) for o1, o2 in self._self])
        return np.maximum(out, 0.0)

    # --- distances capped, through coal's margin test -------------------------------
    #: answer capped distances with coal's margin test where it can (``_coal_mirror``);
    #: False: FCL's exact distance always (tests compare the two)
    use_coal = True
    #: the margins tried, as fractions of a state's cap, before FCL's exact distance. The sweep's
    #: distance time on spirelli seeds 2, 4, 6 (same run): FCL alone 0.57, 0.55, 0.51 s; (1,)
    #: 0.45, 0.42, 0.39; (1, 0.5) 0.38, 0.37, 0.30, for 14-17 more of the sweep's checks (a
    #: bound below the distance leaves more of an edge to split); (1, 0.35) 0.36, 0.29, 0.25 but
    #: 160-260 more checks, which spirelli's checks target (at OMPL's median) could not spare.
    #: With the sweep's screw bound (fewer states, 30-45% fewer of its checks) the deeper ladder
    #: pays: spirelli seeds 1-4, 8, 9 together, (1, 0.5) -> (1, 0.5, 0.25, 0.125): FCL's exact
    #: distances 1,913 -> 271 (540 us each), margin tests 11.9k -> 15.4k (55-130 us), the
    #: sweep's checks 3,972 -> 4,437, the same paths
    _LADDER = (1.0, 0.5, 0.25, 0.125)
    #: coal's GJK between two triangles stops within a relative gap of 1e-6 of the distance
    #: (its default ``gjk_tolerance``), so a margin test finds "free" only where the distance is
    #: at least ``margin * (1 - 1e-6)``: the margin is the bound widened by ``_WIDEN``, and the
    #: value reported the bound times ``1 + _ABOVE``: below what the test proved, and above the
    #: bound (so that the sweep's interval at the cap is covered whatever the rounding)
    _WIDEN, _ABOVE = 1e-5, 1e-6

    def _coal_mirror(self):
        """(coal, agent BVH, [(world BVH, its transform)], a transform to pose) of the one free
        mesh body against meshes only (``_one`` with every partner a mesh: the OMPL.app
        problems), built on the first capped query (60 ms of import and 60 ms of BVHs on
        spirelli, which plain checks never need); None where coal is not installed or a geom
        is not a mesh. Both BVHs are OBBRSS of the same triangles as FCL's."""
        got = getattr(self, "_coal_state", None)
        if got is not None:
            return got or None
        self._coal_state = False
        if self._one is None:
            return None
        m = self.model
        a = self._queries[0][0]
        if m.geom_type[a] != G.mjGEOM_MESH or any(m.geom_type[w] != G.mjGEOM_MESH for w in self.partners[a]):
            return None
        try:
            import coal
        except ImportError:
            return None

        def bvh(g):
            mid = int(m.geom_dataid[g])
            va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
            fa, fn = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
            b = coal.BVHModelOBBRSS()
            b.beginModel(fn, vn)
            b.addVertices(np.asarray(m.mesh_vert[va:va + vn], float))
            b.addTriangles(np.asarray(m.mesh_face[fa:fa + fn], np.int64))
            b.endModel()
            return b

        world = [(bvh(w), coal.Transform3s(np.array(self.data.geom_xmat[w].reshape(3, 3)),
                                           np.array(self.data.geom_xpos[w]))) for w in self.partners[a]]
        self._coal_state = (coal, bvh(a), world, coal.Transform3s())
        return self._coal_state

    def _capped_distances(self, mirror, qs: np.ndarray, cap) -> np.ndarray:
        """``distances`` with a cap, for the one mesh body: per state, coal's collision test
        with a security margin (is the body within it of the world?) at each of ``_LADDER``'s
        fractions of the cap, the first that finds it free giving the bound; FCL's exact
        distance where none does. A margin test costs 65-100 us on alpha-1.5 and spirelli,
        FCL's distance 250-330 us (coal's own exact distance was no faster than FCL's here);
        about half of the sweep's states have a distance above their cap."""
        coal, agent, world, T = mirror
        n = len(qs)
        caps = np.broadcast_to(np.asarray(cap, float), (n,)).tolist()
        pos, quat = self._poses_rigid(qs)
        P, Q = pos[:, 0], quat[:, 0].tolist()
        creq = coal.CollisionRequest()
        creq.num_max_contacts = 1
        collide, Quat, CResult = coal.collide, coal.Quaternion, coal.CollisionResult
        obj = self._one[0]
        setq, sett = obj.setQuatRotation, obj.setTranslation
        fdist, freq, FResult = fcl.distance, fcl.DistanceRequest(), fcl.DistanceResult
        exact = [self._distance_objects[w] for w in self.partners[self._queries[0][0]]]
        widen, above = 1.0 + self._WIDEN, 1.0 + self._ABOVE
        from ..budget import check
        out = np.empty(n)
        for i in range(n):
            if i % 64 == 0:
                check(self.stats)  # a repair's time budget bounds distances too
            c, bound = caps[i], None
            if c > 0.0 and math.isfinite(c):
                T.setQuatRotation(Quat(*Q[i]))
                T.setTranslation(P[i])
                for f in self._LADDER:
                    creq.security_margin = c * f * widen
                    if not any(collide(agent, T, w, Tw, creq, CResult()) for w, Tw in world):
                        bound = c * f * above
                        break
            if bound is None:
                setq(Q[i])
                sett(P[i])
                bound = min([fdist(obj, w, freq, FResult()) for w in exact])
            out[i] = bound
        return np.maximum(out, 0.0)
