"""MuJoCo validity checker: ``mj_kinematics`` + ``mj_collision`` on the scene's own model.

(About 410 lines: the collision model, the batch engines and the contact queries share the
checker's private model copy; the C loop is cloop.py, the pair plan pairs.py.)

The checker works on a private copy of the model whose collision filters are rewritten so that
MuJoCo itself generates only agent-world contacts and the agent's tested self pairs, which makes
"any contact" mean "invalid":

- original contype/conaffinity bits are kept in the low 16 bits for world geoms and moved to the
  high 16 bits on one side for agent geoms, so agent-world pairs collide exactly when the
  original bits say so, while world-world pairs can never match; an agent geom keeps its
  contype in the low bits too when self pairs are tested, so agent-agent pairs match as the
  original bits say, and the allowed-collision matrix's body pairs are ``<exclude>``d
  (``validity.acm``; docs/validity.md, "Self-collision");
- everything outside the space stands at the scene's reference pose (the model's ``qpos0``);
- margins and gaps are zeroed so a contact means touching or penetrating, not "near".

Batches of configurations go through one of three engines, all giving identical answers (the
same two MuJoCo calls on the same model; tests compare them):

- ``"c"``: a small C loop (``cloop.py``, built at install, else on first use) calling ``mj_kinematics`` +
  ``mj_collision`` on ``nthread`` threads: the fastest (docs/validity.md);
- ``"batch"``: ``mujoco.batch`` (mujoco >= 4), ``forward(stage=mjSTAGE_POS)`` on all cores;
- ``"loop"``: the per-configuration Python loop.

``engine="auto"`` (the default) takes the C loop when it can be built, else ``mujoco.batch``,
else the loop; batches below ``batch_threshold`` always use the loop (lowest fixed cost). Geoms on a
mocap body never collide with the world, so the agent must have joints (the scene enforces that).
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass

import mujoco
import numpy as np

from . import motion
from .base import Checker, ContactBatch
from .body_filters import refresh_body_filters


def _mjbatch():
    """``mujoco.batch``, or None (older mujoco); imported on first use (17 ms, and difflib)."""
    try:
        from mujoco import batch
    except ImportError:  # pragma: no cover - older mujoco
        return None
    return batch


def __getattr__(name: str):
    if name == "mjbatch":  # the module attribute benchmarks import
        return _mjbatch()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass
class Contact:
    depth: float  # penetration depth (>= 0)
    normal: np.ndarray  # unit vector: moving the agent along it separates the pair
    pos: np.ndarray
    agent_geom: int
    world_geom: int


def _capsules_as_cylinder_and_spheres(scene, excludes=()) -> mujoco.MjModel:
    """The scene's model with every capsule replaced by the same shape built from a cylinder and
    two end spheres (an exact union), and an ``<exclude>`` for each body pair of ``excludes``
    (ids: the allowed-collision matrix's pairs, so mj_collision itself never reports them).

    Why: MuJoCo 4.0.1's capsule-box collider misses a capsule that pierces a thin box with both
    ends sticking out (no contact, positive distance); sphere-box and the general convex
    collider used for cylinder-box do not. Capsules named in an explicit <pair> are left alone.
    """
    convex = getattr(scene, "convex_world", None)  # world meshes as convex parts (pathmod.convex)
    src = convex[1] if convex else scene.model
    capsules = [g for g in range(src.ngeom) if int(src.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_CAPSULE)]
    paired = set(src.pair_geom1.tolist()) | set(src.pair_geom2.tolist())
    capsules = [g for g in capsules if g not in paired]
    if not capsules and not excludes:
        return copy.copy(src)  # the scene's own model (its filters are rewritten on the copy)
    spec = convex[0].copy() if convex else scene.spec()
    geoms = list(spec.geoms)
    bodies = list(spec.bodies)
    if len(geoms) != src.ngeom or any(int(geoms[g].type) != int(mujoco.mjtGeom.mjGEOM_CAPSULE) for g in capsules):
        capsules = []  # cannot match spec to model: keep them as they are
    names = []  # the excluded bodies by name (the compiler may fuse static bodies: ids differ)
    for pair in excludes:
        two = []
        for b in pair:
            name = src.body(b).name
            if not name:
                if len(bodies) != src.nbody:
                    raise ValueError(f"body #{b} has no name: cannot exclude it for the allowed-collision matrix")
                name = bodies[b].name = f"pathmod_body_{b}"
            two.append(name)
        names.append(two)
    if not capsules and not excludes:
        return copy.copy(src)
    from ..space import quat_to_matrix
    for g in capsules:
        gs = geoms[g]
        if gs.frame is not None:
            gs.set_frame(None)  # compiled pos/quat below are relative to the body
        r, h = float(src.geom_size[g, 0]), float(src.geom_size[g, 1])
        pos, quat = src.geom_pos[g].copy(), src.geom_quat[g].copy()
        gs.type = mujoco.mjtGeom.mjGEOM_CYLINDER
        gs.fromto = [np.nan] * 6
        gs.pos, gs.quat, gs.size = pos, quat, [r, h, 0]
        axis = quat_to_matrix(quat)[:, 2]
        for sign in (-1.0, 1.0):
            gs.parent.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0, 0], pos=pos + sign * h * axis,
                               contype=int(src.geom_contype[g]), conaffinity=int(src.geom_conaffinity[g]),
                               group=int(src.geom_group[g]))
    for n1, n2 in names:
        e = spec.add_exclude()
        e.bodyname1, e.bodyname2 = n1, n2
    m = spec.compile()
    if convex:  # the meshes the parts replace stay in the spec: not colliding (pathmod.convex)
        from ..convex import switch_off
        switch_off(m, convex[4])
    if m.nbody != src.nbody or any(m.body(b).name != src.body(b).name for pair in excludes for b in pair):
        raise ValueError("the collision model's bodies do not match the scene's")
    return m


def collision_model(scene) -> mujoco.MjModel:
    """A copy of the scene's model whose filters only let agent-world pairs and the agent's
    tested self pairs collide, with everything outside the space at the reference pose (for a
    jointed robot, with world meshes far from convex as convex parts: ``Scene.convex_world``). Built
    once per scene (a spec compile when capsules are split or pairs excluded: 50 ms on the Jaco),
    then copied (every checker owns its copy)."""
    made = scene.__dict__.get("_collision_model")
    if made is None:
        made = scene.__dict__["_collision_model"] = _collision_model(scene)
    return copy.copy(made)


def _collision_model(scene) -> mujoco.MjModel:
    from .pairs import body_pair, self_pairs
    allowed = scene.self_allowed  # None: self pairs not tested
    excludes = ()
    if allowed:  # only the allowed pairs MuJoCo would otherwise test need an <exclude>
        src = scene.model
        excludes = sorted({body_pair(src, a, b) for a, b in self_pairs(src, scene.agent_geoms)} & allowed)
    m = _capsules_as_cylinder_and_spheres(scene, excludes)
    if np.any(m.geom_contype >= 1 << 16) or np.any(m.geom_conaffinity >= 1 << 16):
        raise ValueError("contype/conaffinity above 16 bits are not supported")
    # bodies keep their ids in the copy; geoms may not (split capsules), so go by body
    agent = np.isin(m.geom_bodyid, scene.agent_bodies)
    ct, ca = m.geom_contype.copy(), m.geom_conaffinity.copy()
    # agent-world pairs match through the high bits only; agent-agent ones, when tested, through
    # the original low bits (an agent keeps its contype there too); world-world never match
    m.geom_contype[:] = np.where(agent, (ct << 16) | (ct if allowed is not None else 0), ct)
    m.geom_conaffinity[:] = np.where(agent, ca, ca << 16)
    refresh_body_filters(m)
    m.geom_margin[:] = 0.0
    m.geom_gap[:] = 0.0
    m.qpos0[:] = scene.reference_qpos  # every MjData made from it starts there (world at the pose)
    # explicit <pair>s bypass the bit filters: keep agent-world ones and the tested self ones
    for p in range(m.npair):
        g1, g2 = m.pair_geom1[p], m.pair_geom2[p]
        if agent[g1] == agent[g2] and (not agent[g1] or allowed is None or body_pair(m, g1, g2) in allowed):
            m.pair_geom1[p] = m.pair_geom2[p] = g1  # a geom never collides with itself
        m.pair_margin[p] = 0.0
        m.pair_gap[p] = 0.0
    # no physics is run: switch off what mj_kinematics/mj_collision do not need
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
    return m


class MujocoChecker(Checker):
    name = "mujoco"
    supports_contacts = True
    contacts_from_model = True  # collision_model() keeps only agent-world and tested self pairs
    #: ``distance``/``distances``: MuJoCo's signed distance (``validity.distance``); an instance
    #: whose pairs include one that gives no lower bound sets this False (``distance_doubt`` says why)
    supports_distance = True
    threaded = True
    engines = ("auto", "c", "batch", "loop")
    #: below this many configurations the Python loop beats a batch call's fixed cost
    batch_threshold = 8

    def __init__(self, scene, resolution: float, nthread: int | None = None, batch_size: int = 8192,
                 engine: str = "auto", distmax: float | None = None, _verify: bool = True):
        super().__init__(scene.space, resolution)
        if engine not in self.engines:
            raise ValueError(f"unknown engine {engine!r} (choose from {', '.join(self.engines)})")
        self.scene = scene
        self.model = collision_model(scene)
        self.data = mujoco.MjData(self.model)
        self.adr = np.asarray(scene.qpos_adr)
        # geom ids of the collision copy (capsules may have been split), not of scene.model
        self._agent_flags = np.isin(self.model.geom_bodyid, scene.agent_bodies).astype(np.uint8)
        self.agent_geoms = set(np.flatnonzero(self._agent_flags).tolist())
        from .pairs import self_pairs
        #: agent-agent geom pairs tested (the collision model's ids); None: self-collision off
        self.self_pairs = (None if scene.self_allowed is None
                           else self_pairs(self.model, self.agent_geoms, scene.self_allowed))
        self.nthread = nthread if nthread is not None else (os.cpu_count() or 1)
        self.batch_size = batch_size
        self._batch = None
        self._cloop = None
        self.engine = self._pick_engine(engine)
        if _verify:  # once per process and engine: this MuJoCo collides as the checker needs (mujoco_support)
            from .mujoco_support import verify
            verify(type(self), type(scene), (self.engine, "loop"))  # contacts() runs mj_collision from Python whatever the engine
        from .distance import AgentWorldDistance
        if distmax is None:
            lo, hi = scene.world_aabb()
            distmax = float(np.linalg.norm(hi - lo))
        #: the pairs distances are measured over, and the cap (``distmax``; default: the world's
        #: diagonal): a capped distance is a lower bound only
        self.distance_model = AgentWorldDistance(self.model, self.agent_geoms, distmax, self_pairs=self.self_pairs)
        self.distance_doubt = self.distance_model.doubt
        from .cloop import pair_plan
        plan = self._cloop.plan if self._cloop is not None else pair_plan(self.model, self.agent_geoms,
                                                                          self.self_pairs)
        if plan is None:  # mj_collision alone decides contacts: what they are is not pairwise distance
            self.distance_doubt = "the model's collision options (flexes, overrides, sleeping) are not pairwise"
        if self.distance_doubt:
            self.supports_distance = False
        self._cdist = None

    @property
    def c_loop(self):
        return self._cloop

    def extender(self, res: float, step: float, min_step: float):
        """RRT-Connect's extension in C (``cloop.Extender``) for motions walked on grid ``res``,
        or None: no C loop, not joint space, or a subclass that checks states or motions its
        own way (the C steps would bypass it)."""
        from ..space import JointSpace
        cls = type(self)
        if (self._cloop is None or type(self.space) is not JointSpace or self._cloop.kind != "joints"
                or cls.edge_first_invalid is not MujocoChecker.edge_first_invalid
                or cls.segments is not Checker.segments):
            return None
        from .cloop import Extender
        return Extender(self._cloop, res, step, min_step)

    def _pick_engine(self, engine: str) -> str:
        if engine in ("auto", "c"):
            from .cloop import CLoop, pair_plan
            try:
                self._cloop = CLoop(self.model, self.adr, self.nthread,
                                    pair_plan(self.model, self.agent_geoms, self.self_pairs),
                                    self.space.low, self.space.high, self.space.kind)
                return "c"
            except OSError:
                if engine == "c":
                    raise
        if engine in ("auto", "batch") and _mjbatch() is not None:
            return "batch"
        if engine == "batch":
            raise OSError("mujoco.batch is not available in this mujoco version")
        return "loop"

    # --- one configuration -----------------------------------------------------------
    def _collide_one(self, q: np.ndarray) -> int:
        d = self.data
        d.qpos[self.adr] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_collision(self.model, d)
        return d.ncon

    def contacts(self, q) -> list[Contact]:
        """Agent-world contacts at ``q`` with depth and a separating normal (for retraction)."""
        self._collide_one(np.asarray(q, float))
        out = []
        for c in self.data.contact[: self.data.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            n = np.array(c.frame[:3])  # points from geom1 to geom2
            if g1 in self.agent_geoms:
                n, ag, wg = -n, g1, g2
            else:
                ag, wg = g2, g1
            out.append(Contact(max(0.0, -float(c.dist)), n, np.array(c.pos), ag, wg))
        return out

    def _collision_free_one(self, q: np.ndarray) -> bool:
        return self._collide_one(q) == 0

    def contacts_batch(self, qs, body: int = -1, joint: int = -1) -> ContactBatch | None:
        """``contacts`` of every row of ``qs`` in one C call (the C loop's ``contacts``: the same
        two MuJoCo calls on the same model, so the same contacts); None without the C loop."""
        if self._cloop is None:
            return None
        ncon, depth, normal, pos, agent, xmat, xanchor = self._cloop.contacts(self._states(qs), self._agent_flags,
                                                                               body, joint)
        return ContactBatch(ncon.astype(np.int64), depth, normal, pos, agent.astype(np.int64),
                            xmat if body >= 0 else None, xanchor if joint >= 0 else None)

    def distance(self, q) -> float:
        """Signed agent-world distance at ``q`` (negative: penetration depth), capped at
        ``distance_model.distmax``, a lower bound when ``supports_distance`` (``validity.distance``)."""
        return float(self.distances(np.asarray(q, float)[None])[0])

    def distances(self, qs, cap=None) -> np.ndarray:
        """``distance`` of each of ``qs``: one C call (``_distance.c``), else a Python loop. ``cap``
        (one value or one per state): also capped there, for a caller that needs to know only
        whether the distance reaches it (the sweep certificate): a small cap makes it cheaper."""
        from ..budget import check
        check(self.stats)  # past a repair's hard stop, no more distances either
        qs = self._states(qs)
        if not np.isfinite(qs).all():
            raise ValueError("configurations have NaN or infinite coordinates")
        if self._cdist is None:
            from .distance import CDistances
            try:
                self._cdist = CDistances(self.distance_model, self.adr)
            except OSError:
                self._cdist = False
        if self._cdist:
            return self._cdist(qs, cap)
        caps = np.broadcast_to(np.inf if cap is None else np.asarray(cap, float), (len(qs),))
        d, out = self.data, np.empty(len(qs))
        for i, q in enumerate(qs):
            d.qpos[self.adr] = q
            mujoco.mj_kinematics(self.model, d)
            out[i] = self.distance_model.at(d, caps[i])
        return out

    # --- the C loop: bounds and collisions in one call --------------------------------
    def is_valid(self, q) -> bool:
        if self._cloop is None:
            return super().is_valid(q)
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.space.dim,):
            return bool(self.valid_batch(q)[0])  # shape errors as valid_batch reports them
        self.stats.states += 1
        return self._cloop.one(q)

    def valid_batch(self, qs) -> np.ndarray:
        if self._cloop is None:
            return super().valid_batch(qs)
        qs = self._states(qs)
        self.stats.states += len(qs)
        return self._cloop.valid(qs)

    def first_invalid(self, qs) -> int:
        if self._cloop is None:
            return super().first_invalid(qs)
        qs = self._states(qs)
        k = self._cloop.first_invalid(qs)
        self.stats.states += min(k + 1, len(qs))
        return k

    def edge_first_invalid(self, a, b, ts) -> int:
        if self._cloop is None:
            return super().edge_first_invalid(a, b, ts)
        a, b = self._vector(a), self._vector(b)
        if type(ts) is not np.ndarray:
            ts = np.asarray(ts, dtype=np.float64)
        k = self._cloop.edge_first_invalid(a, b, ts)
        n = len(ts)
        self.stats.states += k + 1 if k < n else n
        return k

    def edges_interior_valid(self, states, edges, resolutions) -> np.ndarray:
        if self._cloop is None:
            return super().edges_interior_valid(states, edges, resolutions)
        states = np.asarray(states, dtype=np.float64)
        edges = np.asarray(edges, dtype=np.int64)
        a, b = states[edges], states[edges + 1]
        ok, checked = self._cloop.edges_valid(a, b, *self._edge_args(a, b, resolutions))
        self.stats.states += checked
        return ok

    def invalid_states(self, chain, resolutions, nodes: bool = True) -> np.ndarray:
        if self._cloop is None:
            return super().invalid_states(chain, resolutions, nodes)
        chain = self._states(chain)
        a, b = chain[:-1], chain[1:]
        bad, checked = self._cloop.invalid_states(chain if nodes else None, a, b, *self._edge_args(a, b, resolutions))
        self.stats.states += checked
        return bad

    def _edge_args(self, a, b, resolutions) -> tuple:
        """(counts, params) for the C loop's edge calls: on SE(3) both from one pass
        (``CLoop.se3_params``), else ``_part_counts`` and None."""
        if self.space.kind == "se3" and len(a):
            return None, self._cloop.se3_params(a, b, resolutions, self.space.rotation_weight)
        return self._part_counts(a, b, resolutions), None

    def _part_counts(self, a, b, resolutions) -> np.ndarray:
        """Edges x resolutions: the parts of each edge a[i] -> b[i], as motion.edge_states counts them."""
        d = self.space.distance_many(a, b) if len(a) else np.zeros(0)
        return np.stack([motion.part_counts(d, r) for r in resolutions], axis=1)

    def _vector(self, q) -> np.ndarray:
        if type(q) is np.ndarray and q.dtype == np.float64 and q.shape == (self.space.dim,):
            return q
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.space.dim,):
            raise ValueError(f"expected a configuration of dimension {self.space.dim}, got shape {q.shape}")
        return q

    def _states(self, qs) -> np.ndarray:
        qs = np.asarray(qs, dtype=np.float64)
        if qs.ndim == 1:
            qs = qs[None, :]
        if qs.ndim != 2 or qs.shape[1] != self.space.dim:
            raise ValueError(f"expected configurations of dimension {self.space.dim}, got shape {qs.shape}")
        return qs

    # --- many configurations, other engines --------------------------------------------
    def _collision_free(self, qs: np.ndarray) -> np.ndarray:
        if self.engine == "loop" or len(qs) < self.batch_threshold:
            return self._collision_free_loop(qs)
        return self._collision_free_batch(qs)

    def _collision_free_loop(self, qs: np.ndarray) -> np.ndarray:
        return np.fromiter((self._collide_one(q) == 0 for q in qs), dtype=bool, count=len(qs))

    def _collision_free_batch(self, qs: np.ndarray) -> np.ndarray:
        if self._batch is None:
            # not persistent: the state rows (bound qpos) are the input of every call, and one
            # MjData per thread instead of one per simulation runs about twice as fast here
            self._batch = _mjbatch().Batch(self.model, self.batch_size, self.nthread, persistent=False)
            self._qpos = self._batch.bind("qpos")
            self._qpos[:] = self.model.qpos0
            self._ncon = self._batch.bind("ncon").reshape(-1)
        b, out = self._batch, np.empty(len(qs), dtype=bool)
        for s in range(0, len(qs), self.batch_size):
            part = qs[s:s + self.batch_size]
            k = len(part)
            self._qpos[:k, self.adr] = part
            ids = None if k == self.batch_size else np.arange(k, dtype=np.int32)
            b.forward(ids, stage=mujoco.mjtStage.mjSTAGE_POS)
            out[s:s + k] = self._ncon[:k] == 0
        return out
