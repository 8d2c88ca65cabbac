"""Swept motions: whether the whole continuous motion between checked states is free, and the
``sweep`` post-processing stage that certifies a path's edges that way and detours those that
graze (docs/validity.md, "Grazing between checked states").

A motion check tests states at most ``resolution`` apart. The rule (resolution.py) makes that
enough to rule out tunnelling, not grazing: a repaired path is pulled taut against obstacles, so
some of its checked states lie a hair off a wall (cubicles: clearance 0.001-0.03 at states 0.61
apart on the strict grid), and between two of them a corner of the robot can clip a corner of
the wall (0.01-0.13 deep), which a 10x finer check then finds. A finer grid only moves the
problem; a bound on the motion between the states settles it.

The certificate is conservative advancement. Along a motion no agent point moves more than
its bound (``MotionBound``: ``lever * distance``, or on a free body the tighter screw bound), so
the clearance changes no faster: a state of clearance ``D`` frees every state within ``D`` of
travel of it, and an interval whose two ends' clearances cover its length is free. An interval that is not is split at the middle of its
uncovered part; that state is checked (a collision ends the search: the edge grazes) and
measured. Intervals shorter than ``tolerance`` are accepted: what can hide in one is a
penetration below ``tolerance / 2``. It needs a checker whose ``distance`` is a lower bound
(``supports_distance``: FCL's; MuJoCo's, ``validity.distance``, unless a pair's is doubtful); the
stage returns other checkers' paths as they are, marked unproven in the metadata.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .parts import Context, make_params, OWN_TIME_LIMIT, param, register
from .path import Path
from .search_checks import edge_key
from .space import interpolate_pairs, quat_conj, quat_mul
from .validity.motion import STRICT_FACTOR, motion_valid


def motion_lever(scene, space) -> float:
    """An upper bound on how far an agent point moves per unit of space distance: the
    resolution rule's lever (``resolution.lever``), which for SE(3) assumes a rotation weight of
    at least the agent's bounding radius (the scene's default), corrected when it is smaller."""
    if scene is None:
        return 1.0 if space.kind == "se3" else float("nan")
    L = scene.lever
    if space.kind == "se3":
        L *= max(1.0, float(scene.bounding_radius) / float(space.rotation_weight))
    return L


class MotionBound:
    """How far any agent point travels along each motion a -> b at most: what a clearance is
    divided by in the certificate. ``lever * distance`` (``motion_lever``) in general. For a free
    body whose geometry is known (``Scene.agent_points``), the screw bound, which is tighter: the
    interpolated motion is a translation ``dp`` and a rotation by ``theta`` about one fixed world
    axis ``u`` (slerp's), both at constant speed, so a point at distance ``r`` from the axis
    through the body's origin moves at a speed of at most
    ``sqrt(dp_par**2 + (|dp_perp| + theta * r)**2)`` (its rotational velocity is perpendicular
    to ``u``), with ``r`` the largest over the agent's points for that axis. Nearly equal
    orientations are interpolated linearly then normalised (``slerp``'s linear case), whose
    angular speed peaks at ``tan(theta/4) / (theta/4)`` times the average: that factor is
    included. Never above ``lever * distance`` (the smaller of two bounds is one). Random
    edges: 0.81x of it on spirelli's robot (median), 0.80x on Hook-Rigid's, 0.98x on Walls' box."""

    def __init__(self, scene, space):
        self.space = space
        self.lever = motion_lever(scene, space)
        got = getattr(scene, "agent_points", None) if space.kind == "se3" else None
        self.points, self.radii = got if got is not None else (None, None)
        if self.points is not None:
            self._sq = np.add.reduce(self.points * self.points, axis=1)

    def lengths(self, a, b) -> np.ndarray:
        a, b = np.asarray(a, float).reshape(-1, self.space.dim), np.asarray(b, float).reshape(-1, self.space.dim)
        base = self.lever * self.space.distance_many(a, b)
        if self.points is None or not len(a):
            return base
        dp = b[:, :3] - a[:, :3]
        r = quat_mul(b[:, 3:], quat_conj(a[:, 3:]))  # the world-frame rotation a -> b
        r[r[:, 0] < 0] *= -1.0  # the shortest arc, as slerp takes it (its sign is qa . qb's)
        s = np.sqrt(np.add.reduce(r[:, 1:] * r[:, 1:], axis=1))
        theta = 2.0 * np.arctan2(s, r[:, 0])
        u = r[:, 1:] / np.where(s > 0, s, 1.0)[:, None]
        # the axis in the body frame at a: u rotated by conj(qa)
        w, v = a[:, 3:4], -a[:, 4:7]
        c = np.cross(v, u)
        ub = u + 2.0 * (w * c + np.cross(v, c))
        reach = np.empty(len(a))
        for k in range(0, len(a), 256):  # the points' distances from each edge's axis
            proj = ub[k:k + 256] @ self.points.T
            reach[k:k + 256] = np.max(np.sqrt(np.maximum(self._sq - proj * proj, 0.0)) + self.radii, axis=1)
        lin = np.abs(r[:, 0]) > 0.9995 - 1e-9  # slerp's linear case (qa . qb is r's scalar part)
        q4 = np.maximum(theta / 4.0, 1e-300)
        theta = np.where(lin & (theta > 0), theta * (np.tan(q4) / q4), theta)
        par = np.abs(np.add.reduce(dp * u, axis=1)) * (s > 0)
        perp = np.sqrt(np.maximum(np.add.reduce(dp * dp, axis=1) - par * par, 0.0))
        screw = np.sqrt(par * par + (perp + theta * reach) ** 2) * (1.0 + 1e-12)
        return np.minimum(screw, base)


def _bound(lever, space) -> MotionBound:
    """``lever`` as a MotionBound: one already, or a number (a constant lever)."""
    if isinstance(lever, MotionBound):
        return lever
    out = MotionBound(None, space)
    out.lever = float(lever)
    return out


def clearances(checker, states, cap=None) -> np.ndarray:
    """The checker's agent-world distance at each state (its batched ``distances`` if it has one),
    never below 0 (a signed distance's depth frees nothing), perhaps capped at ``cap`` (one value
    per state: as much as the certificate can use there; any lower bound serves)."""
    states = np.asarray(states, float).reshape(-1, checker.space.dim)
    if hasattr(checker, "distances"):
        d = np.asarray(checker.distances(states) if cap is None else checker.distances(states, cap), float)
    else:
        d = np.array([checker.distance(q) for q in states])
    return np.maximum(d, 0.0)


def first_graze(checker, a, b, da: float, db: float, lever: float, tolerance: float,
                budget: int = 256, detail: bool = False):
    """Whether the motion a -> b (both ends valid, of clearances ``da``, ``db``) is free:
    ("free", 1.0), ("hit", t) with a colliding state at fraction ``t``, or ("unproven", t) when
    ``budget`` distance queries did not settle it (``t``: where it was still open). With
    ``detail``, a third value: whether it is covered (``first_grazes``)."""
    out = first_grazes(checker, np.asarray(a, float)[None], np.asarray(b, float)[None],
                       np.array([da], float), np.array([db], float), lever, tolerance, budget, detail)
    return (out[0][0], float(out[1][0])) + ((bool(out[2][0]),) if detail else ())


def first_grazes(checker, a, b, da, db, lever: float, tolerance: float,
                 budget: int = 256, detail: bool = False):
    """``first_graze`` of the motions a[i] -> b[i] at once: every edge's open intervals are split
    a level at a time, and a level's states are checked and measured in one batch each (the
    cost is then the checker's batch calls, about as many as the deepest edge has levels, not
    one Python round per query). Returns each edge's status and fraction; with ``detail``, also
    per edge whether it is ``covered``: free with every interval covered by its ends'
    clearances, none accepted for being shorter than ``tolerance``. A covered motion is free
    everywhere, so no discrete check of it, on any grid, can find a collision (the path
    evaluator need not check it again: ``sweep``)."""
    space = checker.space
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = len(a)
    length = _bound(lever, space).lengths(a, b) if n else np.zeros(0)
    status, where = np.zeros(n, np.int8), np.ones(n)  # 0 free, 1 hit, 2 unproven
    used = np.zeros(n, np.int64)
    live = np.flatnonzero(length > 0)
    loose = np.zeros(n, bool)  # an interval of the edge was accepted for its size alone
    E, T0, D0 = live, np.zeros(len(live)), np.asarray(da, float)[live]
    T1, D1 = np.ones(len(live)), np.asarray(db, float)[live]
    while len(E):
        Lh = length[E]
        lo, hi = T0 + D0 / Lh, T1 - D1 / Lh  # what the two ends leave uncovered
        small = (lo < hi) & ((hi - lo) * Lh < tolerance)
        loose[E[small]] = True
        keep = (lo < hi) & ~small & (status[E] == 0)
        E, T0, D0, T1, D1, lo, hi = (x[keep] for x in (E, T0, D0, T1, D1, lo, hi))
        tm = 0.5 * (lo + hi)
        # an edge whose level would take it past its budget stops, unproven where it was open
        count = np.bincount(E, minlength=n)
        over = np.flatnonzero(used + count > budget)
        if len(over):
            first = {}
            for e, t in zip(E, tm):
                first.setdefault(int(e), float(t))
            status[over], where[over] = 2, [first[int(e)] for e in over]
            keep = status[E] == 0
            E, T0, D0, T1, D1, tm, lo, hi = (x[keep] for x in (E, T0, D0, T1, D1, tm, lo, hi))
        if not len(E):
            break
        used += np.bincount(E, minlength=n)
        Q = interpolate_pairs(space, a[E], b[E], tm)
        ok = checker.valid_batch(Q)
        for k in np.flatnonzero(~ok):  # the earliest colliding state of each edge at this level
            e = E[k]
            if status[e] != 1 or tm[k] < where[e]:
                status[e], where[e] = 1, tm[k]
        go = ok & (status[E] == 0)
        E, T0, D0, T1, D1, tm, Q, half = (x[go] for x in (E, T0, D0, T1, D1, tm, Q, 0.5 * (hi - lo)))
        # as much as the state can use: the clearance that covers its whole uncovered interval
        dm = clearances(checker, Q, half * length[E]) if len(Q) else np.zeros(0)
        E, T0, D0, T1, D1 = (np.concatenate(p) for p in ((E, E), (T0, tm), (D0, dm), (tm, T1), (dm, D1)))
    names = [("free", "hit", "unproven")[k] for k in status]
    if detail:
        return names, where, (status == 0) & ~loose
    return names, where


@dataclass(frozen=True)
class SweepParams:
    tolerance: float = param(1e-3, 1e-9, 1.0)  # accepted interval, as a fraction of the checker's resolution
    budget: int = param(256, 1, 1_000_000)  # distance queries per edge before it counts as unproven
    radii: int = param(6, 1, 40)  # detour sizes tried: the strict grid's step x 1, 2, 4, ...
    samples: int = param(8, 1, 1000)  # detour states drawn per size
    depth: int = param(4, 0, 20)  # rounds of detours on a detour's own edges
    time_limit: float = param(OWN_TIME_LIMIT, 0, 3600)  # seconds of its own, 0: none (only the call's budget)


class _Sweeper:
    """One stage run: the certificate with its settings, and the detours."""

    def __init__(self, ctx: Context, p: SweepParams):
        self.ctx, self.p, self.checker = ctx, p, ctx.checker
        self.space = ctx.checker.space
        self.lever = MotionBound(getattr(ctx.checker, "scene", None) or ctx.scene, self.space)
        self.tolerance = p.tolerance * ctx.checker.resolution
        self.grazing = 0  # edges found grazing (or unproven)
        self.left = 0  # of those, left as they were (no detour found)
        self.covered = []  # (a, b) of the output's edges proven free everywhere (``first_grazes``)

    def graze(self, a, b, da, db, detail: bool = False):
        return first_graze(self.checker, a, b, da, db, self.lever, self.tolerance, self.p.budget, detail)

    def detour(self, a, b, da, db, t):
        """(m, clearance of m) with a -> m -> b valid on both grids, preferring a state whose two
        motions are free, the shortest first; None if no drawn state gives valid motions."""
        space, checker, rng = self.space, self.checker, self.ctx.rng
        qt = space.interpolate(a, b, t)
        step = checker.resolution / STRICT_FACTOR
        fallback = None
        for k in range(self.p.radii):
            cand = space.sample_near(rng, qt, step * 2.0 ** k, self.p.samples)
            cand = cand[checker.valid_batch(cand)]
            if not len(cand):
                continue
            cand = cand[np.argsort(space.distance_many(cand, a) + space.distance_many(cand, b), kind="stable")]
            dm = clearances(checker, cand)
            for m, d in zip(cand, dm):
                if not (motion_valid(checker, a, m) and motion_valid(checker, m, b)):
                    continue
                if self.graze(a, m, da, d)[0] == "free" and self.graze(m, b, d, db)[0] == "free":
                    return m, float(d)
                if fallback is None:
                    fallback = (m, float(d))
            if time.monotonic() > self.deadline:
                break
        return fallback

    def run(self, q: np.ndarray) -> np.ndarray:
        self.deadline = self.ctx.deadline_within(self.p.time_limit)
        # a node's clearance beyond what covers its longer edge is of no use to the certificate
        reach = self.lever.lengths(q[:-1], q[1:])
        d = clearances(self.checker, q, np.maximum(np.append(reach, 0.0), np.insert(reach, 0, 0.0)))
        # the path's own edges all at once (first_grazes); detours' edges one by one
        first, at, cov = first_grazes(self.checker, q[:-1], q[1:], d[:-1], d[1:], self.lever, self.tolerance,
                                      self.p.budget, detail=True)
        out, dout = [q[0]], [float(d[0])]
        pending = [(q[k], float(d[k]), 0, k - 1) for k in range(len(q) - 1, 0, -1)]  # next node on top
        while pending:
            b, db, depth, edge = pending.pop()
            a, da = out[-1], dout[-1]
            if time.monotonic() <= self.deadline:
                status, t, c = (first[edge], at[edge], cov[edge]) if edge >= 0 else self.graze(a, b, da, db, True)
                if c:
                    self.covered.append((a, b))
                if status != "free":
                    self.grazing += depth == 0
                    found = self.detour(a, b, da, db, t) if depth < self.p.depth else None
                    if found is not None:  # check a -> m, then m -> b, again (a round deeper)
                        pending += [(b, db, depth + 1, -1), (found[0], found[1], depth + 1, -1)]
                        continue
                    self.left += 1
            out.append(b)
            dout.append(db)
        return np.array(out)


@register("postprocess", "sweep", params=SweepParams)
def sweep(path: Path, ctx: Context) -> Path:
    """Certify every edge's continuous motion (``first_graze``) where the checker measures
    distance, and replace an edge that grazes by two through a nearby state (``a -> m -> b``,
    both valid on both grids, preferably free); each new edge is certified the same way. The
    edges proven free everywhere (covered) go into ``ctx.verified``, when the caller keeps one:
    the path evaluator then checks only the rest on its grids."""
    p = make_params(SweepParams, dict(ctx.params or {}), "sweep")
    if len(path) < 2:
        return path
    if not getattr(ctx.checker, "supports_distance", False):  # no bound: nothing proven, nothing changed
        why = getattr(ctx.checker, "distance_doubt", None) or f"the {ctx.checker.name} checker measures no distance"
        return Path(path.states, path.space, {**path.metadata, "sweep": {"unproven": len(path) - 1, "why": why}})
    s = _Sweeper(ctx, p)
    q = s.run(path.states)
    if ctx.verified is not None:  # proven free everywhere: the path evaluator need not check them
        ctx.verified.update(edge_key(a, b) for a, b in s.covered)
    meta = dict(path.metadata)
    if s.grazing:
        meta["sweep"] = {"grazing": s.grazing, "left": s.left}
    return Path(q, path.space, meta)
