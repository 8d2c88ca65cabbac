"""Retraction: push colliding nodes out of collision along the contact normals.

For each invalid node (and, for a bad edge between two valid nodes, the colliding states the
edge passes through, one per checking step), read MuJoCo's contacts (penetration depth and
separating normal) and move the agent so every contact point travels its depth plus a margin
along its normal: a least-squares step ``dq = W (A W)^+ d`` through the contact Jacobians
(``mj_jac``), so the same code serves a free body and a jointed arm. ``W`` weights a free body's
rotation down (rotating a long body to clear one corner tends to hit something else). A few
iterations handle contacts that a step uncovers.

Cheap for shallow penetrations, the common case in a sloppy operator path. Nodes that cannot be
freed are kept as they are (still invalid) and counted in the note, so the next strategy in the
fallback chain sees them; the outcome is ``fixed`` only if every node is free and every edge,
from the previous node of the modified segment on, is valid.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from ..parts import Context, Segment, SegmentOutcome, Strategy, param, register
from ..space import cross3, quat_from_rotvec, quat_mul, quat_normalize
from ..standard_parts import anchors
from ..search_checks import SPARSE_FACTOR
from ..validity.motion import STRICT_FACTOR, fine_resolution, motion_valid


@dataclass(frozen=True)
class RetractionParams:
    iterations: int = param(6, 1, 1000)  # contact reads per node before giving up on it
    margin: float = param(0.5, 0, 1000)  # extra distance past the contact, in units of the checker's resolution
    rotation_gain: float = param(0.3, 0, 100)  # free body: how readily a step rotates (1: as readily as it translates)
    keep_partial: bool = False  # on failure, return the freed nodes (True) or the segment as it was


class Retractor:
    """Contact-Jacobian steps on the checker's own model (so contacts mean exactly 'invalid'); needs a
    checker with ``supports_contacts``. Shared with bridge (its contact-guided corrections)."""

    def __init__(self, checker, p: RetractionParams):
        self.checker, self.p = checker, p
        m = getattr(checker, "model", None)
        m = checker.scene.model if m is None else m  # the MjModel the contacts' geom ids refer to
        self.m, self.d = m, mujoco.MjData(m)
        bodies = set(int(b) for b in checker.scene.agent_bodies)
        dofs = []
        for j in checker.scene.joint_ids:  # the space's joints (a planning group leaves others fixed)
            if int(m.jnt_bodyid[j]) in bodies:
                nd = {0: 6, 1: 3, 2: 1, 3: 1}[int(m.jnt_type[j])]
                dofs.extend(range(m.jnt_dofadr[j], m.jnt_dofadr[j] + nd))
        self.dofs = np.array(dofs)
        w = np.ones(len(dofs))
        if checker.space.kind == "se3":  # free joint: dofs 3..5 are rotations
            w[3:6] = p.rotation_gain / checker.space.rotation_weight
        self.w = w
        self.jacp = np.zeros((3, m.nv))
        self.margin = p.margin * checker.resolution
        self.max_contacts = 16
        # a model that only makes agent-world contacts (the MuJoCo checker's): collide on it directly
        self.own_collision = checker.contacts_from_model
        # by body: the checker's model may number geoms differently from scene.model
        self.agent_mask = np.isin(m.geom_bodyid, np.asarray(checker.scene.agent_bodies))
        # a lone free joint (a rigid agent): its contact Jacobian rows have a closed form
        free = [j for j in range(m.njnt) if int(m.jnt_bodyid[j]) in bodies]
        self.free_joint = free[0] if len(free) == 1 and int(m.jnt_type[free[0]]) == 0 else None
        # a rigid agent on the MuJoCo checker's C loop: its steps up to the solve in C (the same
        # values as the numpy path below, which serves every other case)
        self.c_loop = checker.c_loop if self.own_collision and self.free_joint is not None else None
        self._agent_flags = self.agent_mask.astype(np.uint8)

    def _contacts(self, q: np.ndarray):
        """(depths, separating normals, points, agent geoms, other geoms) at ``q``, with own
        kinematics at q (a checker need not leave its MjData there: FCL poses the body directly).
        The other geom of a self contact is the agent's too."""
        self.d.qpos[:] = self.checker.scene.full_qpos(q)
        mujoco.mj_kinematics(self.m, self.d)
        if self.own_collision:  # the MuJoCo checker's model: read MuJoCo's contacts as arrays
            mujoco.mj_collision(self.m, self.d)
            n = self.d.ncon
            if n == 0:
                return None
            c = self.d.contact
            g1 = c.geom1[:n]
            flip = self.agent_mask[g1]  # frame normal points from geom1 to geom2
            normal = np.where(flip[:, None], -1.0, 1.0) * c.frame[:n, :3]
            agent = np.where(flip, g1, c.geom2[:n])
            other = np.where(flip, c.geom2[:n], g1)
            return np.maximum(0.0, -c.dist[:n]), normal, np.array(c.pos[:n]), agent, other
        cs = self.checker.contacts(q)
        if not cs:
            return None
        return (np.array([x.depth for x in cs]), np.array([x.normal for x in cs]), np.array([x.pos for x in cs]),
                np.array([x.agent_geom for x in cs]), np.array([x.world_geom for x in cs]))

    def step(self, q: np.ndarray) -> np.ndarray | None:
        """The dof displacement that moves every contact of ``q`` out by its depth plus the
        margin (damped least squares); None when ``q`` has no contact."""
        got = self._contacts(q)
        if got is None:
            return None
        depth, normal, pos, agent, other = got
        if len(depth) > self.max_contacts:  # the deepest ones carry the information
            keep = np.argsort(-depth)[:self.max_contacts]
            depth, normal, pos, agent, other = depth[keep], normal[keep], pos[keep], agent[keep], other[keep]
        mujoco.mj_comPos(self.m, self.d)  # mj_jac needs cdof and subtree_com
        rows = np.empty((len(depth), len(self.dofs)))
        for k in range(len(depth)):
            mujoco.mj_jac(self.m, self.d, self.jacp, None, pos[k], int(self.m.geom_bodyid[agent[k]]))
            rows[k] = normal[k] @ self.jacp[:, self.dofs]
            if self.agent_mask[other[k]]:  # a self contact: both sides move, the row is relative
                mujoco.mj_jac(self.m, self.d, self.jacp, None, pos[k], int(self.m.geom_bodyid[other[k]]))
                rows[k] -= normal[k] @ self.jacp[:, self.dofs]
        A = rows * self.w
        b = depth + self.margin
        # damped least squares (Levenberg-Marquardt step): min-norm-like, cheap, no SVD
        H = A.T @ A + 1e-9 * (1.0 + np.trace(A.T @ A)) * np.eye(A.shape[1])
        return self.w * np.linalg.solve(H, A.T @ b)

    def steps(self, qs: np.ndarray) -> list:
        """``step`` for many configurations: the same displacements, with the least-squares
        problems of all of them solved at once (and, for a rigid agent, the contact Jacobian
        rows in closed form instead of one ``mj_jac`` call per contact)."""
        if self.free_joint is None:
            return [self.step(q) for q in qs]
        out = [None] * len(qs)
        for k, dq in zip(*self._free_steps(qs)):
            out[k] = dq
        return out

    def _free_contacts(self, qs: np.ndarray):
        """A rigid agent's contacts at each of ``qs``, the deepest ``max_contacts`` of each: (the
        indices of the states in contact, contacts per such state, depths, normals, points, the
        body's rotation matrix and the joint's anchor per such state). From the checker's batch
        (one C call) where it has one, else state by state; the same values either way."""
        body = int(self.m.jnt_bodyid[self.free_joint])
        b = self.checker.contacts_batch(qs, body, self.free_joint)
        if b is None:
            got, frames = [], []
            for k, q in enumerate(qs):
                c = self._contacts(q)
                if c is None:
                    continue
                got.append((k, *self._deepest(*c[:3])))
                frames.append((self.d.xmat[body].copy(), self.d.xanchor[self.free_joint].copy()))
            if not got:
                return (np.zeros(0, int),) + (None,) * 6
            ks = np.array([g[0] for g in got])
            counts = np.array([len(g[1]) for g in got])
            depth, normal, pos = (np.concatenate([g[i] for g in got]) for i in (1, 2, 3))
            R = np.array([f[0] for f in frames]).reshape(-1, 3, 3)
            anchor = np.array([f[1] for f in frames])
            return ks, counts, depth, normal, pos, R, anchor
        ks = np.flatnonzero(b.count)
        if not len(ks):
            return (ks,) + (None,) * 6
        counts, depth, normal, pos = b.count[ks], b.depth, b.normal, b.pos
        if (counts > self.max_contacts).any():  # per state, the same choice as _deepest
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            idx = np.concatenate([s + (np.arange(c) if c <= self.max_contacts else np.argsort(-depth[s:s + c])[:self.max_contacts])
                                  for s, c in zip(starts, counts)])
            depth, normal, pos = depth[idx], normal[idx], pos[idx]
            counts = np.minimum(counts, self.max_contacts)
        return ks, counts, depth, normal, pos, b.xmat[ks].reshape(-1, 3, 3), b.xanchor[ks]

    def _deepest(self, depth, normal, pos):
        if len(depth) > self.max_contacts:  # the deepest ones carry the information
            keep = np.argsort(-depth)[:self.max_contacts]
            depth, normal, pos = depth[keep], normal[keep], pos[keep]
        return depth, normal, pos

    def _free_steps(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """A rigid agent's ``step`` at each of ``qs``: (the indices of the states in contact, their
        displacements as rows)."""
        if self.c_loop is not None:
            body = int(self.m.jnt_bodyid[self.free_joint])
            flag, H, g = self.c_loop.rigid_steps(qs, self._agent_flags, body, self.free_joint, self.w, self.margin,
                                                 self.max_contacts)
            if not (flag == 2).any():  # else the numpy path picks the deepest contacts
                ks = np.flatnonzero(flag)
                if not len(ks):
                    return ks, None
                return ks, self.w * np.linalg.solve(H[ks], g[ks][:, :, None])[:, :, 0]
        ks, counts, depth, normal, pos, R, anchor = self._free_contacts(qs)
        if not len(ks):
            return ks, None
        owner = np.repeat(np.arange(len(ks)), counts)
        # a free joint moves a point p at v + R w x (p - anchor) (v world, w body frame): the
        # row of the contact normal n is [n, R^T ((p - anchor) x n)]
        rot = np.einsum("mi,mij->mj", cross3(pos - anchor[owner], normal), R[owner])
        A = np.hstack([normal, rot]) * self.w
        b = depth + self.margin
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        H = np.add.reduceat(A[:, :, None] * A[:, None, :], starts, axis=0)
        g = np.add.reduceat(A * b[:, None], starts, axis=0)
        H += (1e-9 * (1.0 + np.trace(H, axis1=1, axis2=2)))[:, None, None] * _EYE6
        return ks, self.w * np.linalg.solve(H, g[:, :, None])[:, :, 0]

    def apply(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        qpos = self.checker.scene.full_qpos(q)
        qvel = np.zeros(self.m.nv)
        qvel[self.dofs] = dq
        mujoco.mj_integratePos(self.m, qpos, qvel, 1.0)
        return self.checker.space.enforce_bounds(qpos[self.checker.scene.qpos_adr])

    def free(self, q: np.ndarray) -> tuple[np.ndarray, bool]:
        """(moved configuration, whether it is collision-free and in bounds)."""
        for _ in range(self.p.iterations):
            dq = self.step(q)
            if dq is None:
                return q, self.checker.space.in_bounds(q)
            q = self.apply(q, dq)
        return q, self.checker.is_valid(q)

    def correct(self, chain: np.ndarray, travel: np.ndarray | None, iterations: int, strict: bool = True,
                samples: int = 12) -> np.ndarray | None:
        """``chain`` (nodes of a path) moved by up to ``iterations`` rigid corrections until it is
        valid: every node and every state of the checker's grid and, if ``strict``, the strict
        one; None if it is still invalid after them. Each correction is the mean retraction step
        of (up to ``samples``) colliding states along the chain, without its component along
        ``travel`` (a dof direction), applied to every node: it moves a chain that is off by an
        offset into a gap. One look at the chain's states per iteration: a sparse grid first
        (most chains collide there), the full grids only when it is clean."""
        checker = self.checker
        grids = (checker.resolution, fine_resolution(checker)) if strict else (checker.resolution,)
        for i in range(iterations + 1):
            bad = checker.invalid_states(chain, (SPARSE_FACTOR * checker.resolution,))
            if len(bad) == 0:
                bad = checker.invalid_states(chain, grids, nodes=False)
                if len(bad) == 0:
                    return chain
            if i == iterations:
                return None
            chain = self._shifted(chain, bad, travel, samples)
            if chain is None:
                return None
        return None

    def _shifted(self, chain: np.ndarray, colliding: np.ndarray, travel, samples: int) -> np.ndarray | None:
        """``chain`` moved by the mean retraction step of (up to ``samples`` of) ``colliding``,
        as far as the deepest needs (None: no step to take)."""
        sp = self.checker.space
        pick = colliding[_spread(len(colliding), samples)]
        if self.free_joint is not None:
            steps = self._free_steps(pick)[1]
        else:
            steps = [d for d in self.steps(pick) if d is not None]
            steps = np.array(steps) if steps else None
        if steps is None:
            return None
        dq = np.add.reduce(steps, axis=0) / len(steps)  # np.mean's own operations, without its wrappers
        big = math.sqrt(max(float(s @ s) for s in steps))  # np.linalg.norm of a vector: sqrt(x . x)
        tn = np.linalg.norm(travel) if travel is not None else 0.0
        if tn > 0:
            u = travel / tn
            dq = dq - (dq @ u) * u
        norm = math.sqrt(dq @ dq)  # np.linalg.norm's own formula for a vector
        if norm < 1e-12:
            return None
        dq *= big / norm  # move as far as the deepest state needs, in the mean direction
        if sp.kind == "se3":  # mj_integratePos for a free joint, vectorised: p += v, q = q * exp(w)
            out = np.empty_like(chain)
            out[:, :3] = chain[:, :3] + dq[:3]
            out[:, 3:] = quat_normalize(quat_mul(chain[:, 3:], quat_from_rotvec(dq[3:6])[None]))
            return sp.enforce_bounds(out)
        return np.array([self.apply(q, dq) for q in chain])

    def travel_dofs(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The dof displacement a -> b (translation for a free body: rotation left free)."""
        if self.checker.space.kind == "se3":
            t = np.zeros(len(self.dofs))
            t[:3] = b[:3] - a[:3]
            return t
        return np.asarray(b, float) - np.asarray(a, float)


_EYE6 = np.eye(6)
_EYE6.flags.writeable = False


@functools.lru_cache(maxsize=1024)
def _spread_cached(n: int, k: int) -> np.ndarray:
    out = np.linspace(0, n - 1, min(k, n)).astype(int)
    out.flags.writeable = False
    return out


def _spread(n: int, k: int) -> np.ndarray:
    """Up to ``k`` indices spread evenly over ``range(n)``, first and last included (cached: the
    same few sizes recur in every correction)."""
    return _spread_cached(int(n), int(k))


@register("strategy", "retraction")
class Retraction(Strategy):
    node_evaluator = "collision-and-strict-edges"
    segmenter = "invalid-runs-and-edges"
    Params = RetractionParams

    def modify(self, segment: Segment, ctx: Context) -> SegmentOutcome:
        checker, states, space = ctx.checker, ctx.states, ctx.space
        original = states[segment.lo:segment.hi]
        if not checker.supports_contacts:
            return SegmentOutcome(original, False, f"checker {checker.name!r} reports no contacts: cannot retract")
        qa, qb, head, tail = anchors(segment, ctx)
        nodes = list(original)
        if not nodes and qa is not None and qb is not None:
            nodes = self._edge_collisions(qa, qb, ctx)  # a bad edge: retract where it collides
        r = Retractor(checker, self.params)
        out, unfreed, last = [], 0, qa
        for k, q in enumerate(nodes):
            if not checker.is_valid(q):
                q2, ok = r.free(np.asarray(q, float))
                unfreed += not ok
                q = q2 if ok else q
            else:
                ok = True
            if not self.params.keep_partial and (not ok or (last is not None and not motion_valid(checker, last, q))):
                # it cannot be fixed any more and would be returned as it was: stop paying for it
                why = "could not be freed" if not ok else "could not be reconnected to the previous node"
                return SegmentOutcome(original, False, f"node {k + 1} of {len(nodes)} {why}; segment left as it was")
            out.append(q)
            last = q
        full = [x for x in ([qa] if qa is not None else []) + out + ([qb] if qb is not None else [])]
        bad_edges = sum(not motion_valid(checker, a, b) for a, b in zip(full[:-1], full[1:]))
        fixed = unfreed == 0 and bad_edges == 0 and qa is not None and qb is not None
        note = f"freed {len(nodes) - unfreed} of {len(nodes)} node(s)"
        if unfreed:
            note += f"; {unfreed} could not be freed (kept)"
        if bad_edges:
            note += f"; {bad_edges} edge(s) still invalid"
        if qa is None or qb is None:
            note += "; the query's start or goal is invalid"
        if not fixed and not self.params.keep_partial:
            # the operator's own nodes are a better hint for the next strategy than nodes
            # pushed to both sides of an obstacle
            return SegmentOutcome(original, False, note + "; segment left as it was")
        return SegmentOutcome(np.array(head + out + tail).reshape(-1, space.dim), fixed, note)

    @staticmethod
    def _edge_collisions(qa, qb, ctx: Context) -> list:
        """The colliding states of the edge qa -> qb, about one per checker resolution."""
        checker, space = ctx.checker, ctx.space
        n = checker.segments(qa, qb, fine_resolution(checker))
        qs = space.interpolate(qa, qb, np.arange(1, n) / n)
        bad = np.flatnonzero(~checker.valid_batch(qs)) if len(qs) else np.zeros(0, int)
        if len(bad):
            return [qs[i] for i in bad[::int(STRICT_FACTOR)]]
        n = checker.segments(qa, qb)  # invalid only at the coarse grid's states
        qs = space.interpolate(qa, qb, np.arange(1, n) / n)
        bad = np.flatnonzero(~checker.valid_batch(qs)) if len(qs) else np.zeros(0, int)
        return [qs[i] for i in bad]
