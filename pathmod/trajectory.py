"""Timed repair: a repaired path becomes a trajectory (t, q, qd, qdd) within a robot's limits.

(About 740 lines: the time law, the operator's stretches and TOPP-RA's windows are one
algorithm over one parameterised path; what it uses is in modules of its own, re-exported here:
pathmod.limits (Limits, limits_for), pathmod.timed_motion (Trajectory, its files), pathmod.spline,
pathmod.constraints (the limits as TOPP-RA's constraints, the solver).)

Where the repaired path follows the operator's own stretch (within ``follow_tol`` of the
recording), the motion keeps the operator's timing: each recorded sample is projected onto the
repaired path, and the path position reached at each instant is the operator's progress (mapped
by arc length, smoothed over ``smooth_s`` so that hand tremor does not become acceleration).
Where the repair replaced a stretch, or where the operator's own timing would break a limit, the
motion is time-parameterised with TOPP-RA (``toppra``), starting and ending at the path speeds of
its neighbours, so the junctions are continuous in velocity.

The geometric path is one C2 cubic spline through the repaired path, sampled every ``spacing``
(so it stays within a fraction of a millimetre of the repaired polyline, and rounds its corners
instead of stopping at them); :func:`retime` checks every state of the spline between the
trajectory's first and last positions with the scene's checker at its resolution, and says so.

Limits: joints, per joint ``|qd| <= vmax`` and ``|qdd| <= amax``; SE(3), the norms of the linear
velocity and acceleration and the angular rate and acceleration of the world-frame twist
(``vmax = (linear, angular)``). For SE(3) TOPP-RA is given the norms themselves: the speeds
exactly (``|v|`` and ``|omega|`` per unit path speed), each acceleration norm as a 16-gon
inscribed in its disk in the plane the acceleration lies in (within 2% of the norm in every
direction), so a replaced stretch is time-optimal to about 2% in any direction of motion; the
result is checked against the norms themselves.

Velocities and accelerations are the time derivatives of the positions: joints, of each joint;
SE(3), the world-frame twist ``(v, omega)`` and its derivative (so ``qd``/``qdd`` have 6 columns
for a 7-column ``q``). File formats: docs/path-format.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .constraints import SOLVER_MARGIN, _solver_bounds, _topp  # noqa: F401
from .limits import (DEFAULT_ANG_A, DEFAULT_ANG_V, DEFAULT_JOINT_A, DEFAULT_JOINT_V, DEFAULT_LIN_A,  # noqa: F401
                     DEFAULT_LIN_V, Limits, exceeds, limits_for, model_limits, usage, use_per_sample)
from .path import arc_lengths, validate_states
from .space import quat_normalize
from .spline import GeometricPath, _ToppraPath, coords as _coords, densify, twist as _twist  # noqa: F401
from .timed_motion import (FORMAT, VERSION, Trajectory, TrajectoryError, _check_lengths, load_timed,  # noqa: F401
                           load_trajectory, tangent_dim)


# --- the time law ------------------------------------------------------------------------
class _Timeline(_ToppraPath):
    """The path as a function of one parameter sigma: on the operator's stretches sigma is the
    operator's own clock (the path position there is the operator's smoothed, projected
    progress S(sigma)); on the others S(sigma) is a cubic Hermite from the left neighbour's path
    speed to the right one's, so x(sigma) = g(S(sigma)) is C1 across every junction. A last,
    dummy coordinate has derivative 1 on the operator's stretches and 0 elsewhere: a velocity
    limit of 1 on it is 'never faster than the operator', and TOPP-RA, being time-optimal,
    then runs at exactly the operator's pace wherever the limits allow it."""

    def __init__(self, path: GeometricPath, pieces: list, lo: float | None = None, hi: float | None = None,
                 _pp=None):
        self.path, self.pieces = path, pieces  # (kind, sigma_a, sigma_b, S(sigma, order), clock offset)
        self.starts = np.array([p[1] for p in pieces])
        self.is_op = np.array([1.0 if p[0] == "operator" else 0.0 for p in pieces])
        self.lo = pieces[0][1] if lo is None else lo
        self.hi = pieces[-1][2] if hi is None else hi
        self.Sx, self.Sc = _pp if _pp is not None else _as_ppoly(pieces)
        self._cache: dict = {}

    def window(self, a: float, b: float) -> "_Timeline":
        """The same function over [a, b] (toppra solves over its path's whole interval)."""
        return _Timeline(self.path, self.pieces, a, b, _pp=(self.Sx, self.Sc))

    def S(self, sig: np.ndarray):
        """S(sigma) and its first two derivatives (one piecewise cubic: the pieces' own
        polynomials), and the dummy's derivative (1 on the operator's stretches)."""
        from scipy.interpolate import PPoly
        sig = np.clip(np.atleast_1d(np.asarray(sig, float)), self.Sx[0], self.Sx[-1])
        pp = self._cache.get("pp")
        if pp is None:
            pp = self._cache["pp"] = PPoly(self.Sc, self.Sx)
        k = np.clip(np.searchsorted(self.starts, sig, side="right") - 1, 0, len(self.pieces) - 1)
        return pp(sig), pp(sig, 1), pp(sig, 2), self.is_op[k]

    def sample(self, limits: Limits, sig, sigd=1.0, sigdd=0.0):
        """At each sigma (with its time derivatives): s, q, qd, qdd (the twist for SE(3)), and the
        largest fraction of the velocity and of the acceleration limits used (C where built)."""
        from . import topp
        path, space = self.path, self.path.space
        if topp.available() and path.spline.c.shape[-1] <= topp._MAXDIM:
            return topp.sample(self.Sx, self.Sc, path.spline, path.lo, path.hi, space.kind == "se3", limits.vmax,
                               limits.amax, sig, sigd, sigdd)
        sig = np.asarray(sig, float)
        sigd, sigdd = np.broadcast_to(sigd, sig.shape), np.broadcast_to(sigdd, sig.shape)
        s, s1, s2, _ = self.S(sig)
        sd_t, sdd_t = s1 * sigd, s2 * sigd * sigd + s1 * sigdd
        x, x1, x2 = path(s), path(s, 1), path(s, 2)
        qd, qdd = _twist(space, x, x1 * sd_t[:, None], x2 * (sd_t * sd_t)[:, None] + x1 * sdd_t[:, None])
        q = x
        if space.kind == "se3":
            q = x.copy()
            q[:, 3:] = quat_normalize(x[:, 3:])
        vr, ar = use_per_sample(space, limits, qd, qdd)
        return s, q, qd, qdd, vr, ar

    def __call__(self, sig, order: int = 0):
        scalar = np.ndim(sig) == 0
        s, s1, s2, dummy = self.S(sig)
        g = self.path
        if order == 0:
            out = np.concatenate([g(s), np.atleast_1d(np.asarray(sig, float))[:, None]], axis=1)
        elif order == 1:
            out = np.concatenate([g(s, 1) * s1[:, None], dummy[:, None]], axis=1)
        else:
            out = np.concatenate([g(s, 2) * (s1 * s1)[:, None] + g(s, 1) * s2[:, None], np.zeros((len(s), 1))], axis=1)
        return out[0] if scalar else out

    @property
    def dof(self) -> int:
        return self.path.dof + 1


def _as_ppoly(pieces) -> tuple[np.ndarray, np.ndarray]:
    """The pieces' S(sigma) as one piecewise cubic (breakpoints, scipy PPoly coefficients):
    an operator piece is its own spline shifted; a Hermite one polynomial."""
    xs, cs = [np.array([pieces[0][1]])], []
    for kind, a, b, f, _ in pieces:
        if isinstance(f, _Shifted):  # its own polynomials, on the part of its clock it runs
            c0, c1 = a - f.off, b - f.off
            eps = 1e-12 * max(1.0, abs(c1))
            starts = np.concatenate([[c0], f.spl.x[(f.spl.x > c0 + eps) & (f.spl.x < c1 - eps)]])
            bp = a + (np.append(starts, c1) - c0)
            bp[-1] = b
            xs.append(bp[1:])
            cs.append(np.stack([f.spl(starts, 3) / 6, f.spl(starts, 2) / 2, f.spl(starts, 1), f.spl(starts, 0)]))
        else:  # a cubic: its Taylor coefficients at a
            lam = b - a
            d2a, d2b = float(f(a, 2)), float(f(b, 2))
            xs.append(np.array([b]))
            cs.append(np.array([[(d2b - d2a) / (6 * lam)], [0.5 * d2a], [float(f(a, 1))], [float(f(a, 0))]]))
    return np.concatenate(xs), np.concatenate(cs, axis=1)


def _hermite(sa: float, sb: float, ra: float, rb: float, lam: float, a: float):
    """S(sigma) on [a, a + lam] from sa to sb with slopes ra, rb (cubic Hermite)."""
    def f(x, order):
        u = (x - a) / lam
        if order == 0:
            h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
            return h00 * sa + h10 * lam * ra + h01 * sb + h11 * lam * rb
        if order == 1:
            h00, h10, h01, h11 = 6 * u**2 - 6 * u, 3 * u**2 - 4 * u + 1, -6 * u**2 + 6 * u, 3 * u**2 - 2 * u
            return (h00 * sa + h01 * sb) / lam + h10 * ra + h11 * rb
        h00, h10, h01, h11 = 12 * u - 6, 6 * u - 4, -12 * u + 6, 6 * u - 2
        return (h00 * sa + h01 * sb) / lam**2 + (h10 * ra + h11 * rb) / lam
    return f


def _smooth(y: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing (sigma in samples) with odd-reflected ends, so a constant speed at an
    end survives; then the ends are put back exactly."""
    if sigma <= 0 or len(y) < 3:
        return y.copy()
    r = int(min(3 * sigma, len(y) - 1))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.concatenate([2 * y[0] - y[r:0:-1], y, 2 * y[-1] - y[-2:-r - 2:-1]])
    out = np.convolve(pad, k, mode="valid")
    ramp = np.linspace(0.0, 1.0, len(y))
    return out + (y[0] - out[0]) * (1 - ramp) + (y[-1] - out[-1]) * ramp


def _weights(space) -> np.ndarray:
    if space.kind == "se3":
        return np.array([1.0, 1.0, 1.0] + [space.rotation_weight] * 4)
    return np.ones(space.dim)


def project(space, dense: np.ndarray, u: np.ndarray, q_op: np.ndarray,
            within: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Each operator state's nearest dense point of the repaired path: (its arc position,
    distance in the spline's weighted coordinates). States farther than ``within`` get
    distance inf and the arc position of the last state before them that was nearer (0 at
    first): they say nothing of the operator's progress (and a k-d tree search for a far
    point's neighbour visits most of the tree: bounded, it is 10x faster on the arm)."""
    from scipy.spatial import cKDTree
    w = _weights(space)
    pts, x = _coords(space, dense) * w, _coords(space, q_op) * w
    if space.kind == "se3":
        # q and -q are one rotation: both sides in the hemisphere w >= 0, where two unit
        # quaternions with w >= 1/sqrt(2) each are nearer than either is to the other's negative;
        # so the path's states with a smaller w are in the tree with both signs, and only the
        # recording's states with a smaller w are looked up with both
        pts[:, 3:] *= np.where(pts[:, 3:4] < 0, -1.0, 1.0)
        x[:, 3:] *= np.where(x[:, 3:4] < 0, -1.0, 1.0)
        c = space.rotation_weight / math.sqrt(2)
        low = np.flatnonzero(pts[:, 3] < c)
        flip = pts[low].copy()
        flip[:, 3:] *= -1
        owner = np.concatenate([np.arange(len(pts)), low])
        tree = cKDTree(np.concatenate([pts, flip]))
        d, i = tree.query(x, distance_upper_bound=within)
        both = np.flatnonzero(x[:, 3] < c)
        if len(both):
            alt = x[both].copy()
            alt[:, 3:] *= -1
            d2, i2 = tree.query(alt, distance_upper_bound=within)
            better = d2 < d[both]
            d[both[better]], i[both[better]] = d2[better], i2[better]
        i = np.where(i < len(owner), owner[np.minimum(i, len(owner) - 1)], len(u))
    else:
        d, i = cKDTree(pts).query(x, distance_upper_bound=within)
    found = np.isfinite(d)
    last = np.maximum.accumulate(np.where(found, np.arange(len(d)), -1))
    uu = np.where(last >= 0, u[np.clip(i[np.maximum(last, 0)], 0, len(u) - 1)], 0.0)
    return uu, d


@dataclass(frozen=True)
class RetimeSettings:
    """``dt``: output sample period (default: the recording's mean period, else 1 ms).
    ``follow_tol``: how near the repaired path must stay to the recording for its timing to be
    kept (default: twice the checking resolution when given, else 1% of the path's length).
    ``spacing``: spline knots (default: path length / 2000, at most the resolution).
    ``smooth_s``: the operator's progress smoothed over this (Gaussian sigma; hand tremor is
    7-12 Hz). ``grid_hz``: TOPP-RA grid points per second of the operator's stretches,
    ``grid_per_unit`` per metre (radian) of the others. ``min_stretch_s``: shorter runs near the
    path are not kept as the operator's."""

    dt: float | None = None
    follow_tol: float | None = None
    spacing: float | None = None
    smooth_s: float = 0.05
    grid_hz: float = 100.0
    grid_per_unit: float = 400.0
    min_grid: int = 20
    max_grid: int = 6000
    budget_s: float = 20.0
    min_stretch_s: float = 0.1
    pad_s: float = 0.25
    check_every: int = 4


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index runs where ``mask`` is True."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _operator_runs(space, dense, path, t_op, q_op, tol, settings):
    """(sigma_a, sigma_b, S spline over the operator's clock) for each run of recorded samples
    that stays within ``tol`` of the path and moves forward along it."""
    from scipy.interpolate import CubicSpline
    # projected every few samples (the recording moves far less than a knot per sample)
    k = max(1, min(8, int(len(q_op) / max(len(dense), 1))))
    idx = np.unique(np.append(np.arange(0, len(q_op), k), len(q_op) - 1))
    # beyond 4 tol a state is far from the path whatever its nearest point (project)
    u_k, d_k = project(space, dense, path.u, q_op[idx], within=4 * tol)
    d_k = np.where(np.isfinite(d_k), d_k, 1e300)
    u_op, dist = np.interp(np.arange(len(q_op)), idx, u_k), np.interp(np.arange(len(q_op)), idx, d_k)
    um = np.maximum.accumulate(u_op)
    near = (dist <= tol) & (u_op >= um - tol)
    runs, last = [], -np.inf
    dt = float(t_op[-1] - t_op[0]) / (len(t_op) - 1)
    for a, b in _runs(near):
        if b - a < 3 or t_op[b - 1] - t_op[a] < settings.min_stretch_s:
            continue
        tt, uu = t_op[a:b], um[a:b]
        if uu[0] <= last + 1e-9:  # starts where an earlier run ended: only what is new
            keep = uu > last + 1e-9
            if keep.sum() < 3:
                continue
            tt, uu = tt[keep], uu[keep]
        if uu[-1] - uu[0] <= 1e-9 or tt[-1] - tt[0] < settings.min_stretch_s:
            continue
        n = int(math.floor((tt[-1] - tt[0]) / dt)) + 1
        grid = tt[0] + np.arange(n) * dt
        s = _smooth(np.interp(grid, tt, uu), settings.smooth_s / dt)
        knots = max(4, int(round((grid[-1] - grid[0]) / 0.01)) + 1)  # a knot every 10 ms: C2
        kt = np.linspace(grid[0], grid[-1], knots)
        spl = CubicSpline(kt, np.interp(kt, grid, s))
        runs.append((float(kt[0]), float(kt[-1]), spl))
        last = float(s[-1])
    return _within_path(runs, path, dt, settings)


def _within_path(runs, path, dt, settings):
    """The runs cut where their progress S leaves [0, L]: the spline through the smoothed
    progress can pass the path's end by a hair while the operator still moves (the progress
    saturates at L), and past it the positions stand still while S' says they move. The last
    run ends where S reaches L, the first starts where S reaches 0 (a run left shorter than
    ``min_stretch_s`` is dropped)."""
    def crossing(spl, a, b, level, rising):
        g = np.linspace(a, b, max(3, int(math.ceil((b - a) / dt)) + 1))  # every sample
        out = spl(g) > level if rising else spl(g) < level
        if not out.any():
            return None
        k = int(np.argmax(out)) if rising else len(g) - 1 - int(np.argmax(out[::-1]))
        if rising and k == 0 or not rising and k == len(g) - 1:
            return a if rising else b
        lo, hi = (g[k - 1], g[k]) if rising else (g[k], g[k + 1])
        for _ in range(60):  # bisection to the crossing: lo and hi each side of it
            mid = 0.5 * (lo + hi)
            if (spl(mid) > level if rising else spl(mid) < level) == rising:
                hi = mid
            else:
                lo = mid
        return lo if rising else hi
    if runs:
        ta, tb, spl = runs[-1]
        c = crossing(spl, ta, tb, path.hi, True)
        if c is not None:
            runs[-1] = (ta, float(c), spl)
    if runs:
        ta, tb, spl = runs[0]
        c = crossing(spl, ta, tb, path.lo, False)
        if c is not None:
            runs[0] = (float(c), tb, spl)
    return [r for r in runs if r[1] - r[0] >= settings.min_stretch_s]


def retime(space, states, limits: Limits, times=None, operator=None, settings: RetimeSettings = RetimeSettings(),
           resolution: float | None = None, checker=None) -> Trajectory:
    """Time the path ``states`` (the repaired path) within ``limits``.

    ``operator``: the recording ``(t, q)`` (seconds, N x D) whose timing the result keeps where
    the path follows it; ``times``: the path's own times (``states`` then is the recording);
    neither: the path is timed from rest to rest. ``checker``: every state the motion passes is
    checked at its resolution; where the spline's rounded corners are not valid, the knots are
    made 4x denser (twice at most: the spline then stays within a sixteenth of the first
    spacing of the polyline), and ``metadata['valid']`` says what the last check found.
    """
    resolution = resolution or (checker.resolution if checker is not None else None)
    fine: list = []
    t_end = time.monotonic() + settings.budget_s
    for attempt in range(3):
        try:
            traj = _retime(space, states, limits, times, operator, settings, resolution, settings.spacing, fine)
        except TrajectoryError as e:
            if "TOPP-RA" not in str(e):
                raise
            traj = stop_at_nodes(space, states, limits, settings.dt or 1e-3, reason=str(e))
        if checker is None or traj.metadata.get("fallback"):
            if checker is not None:
                ok, n = check_valid(traj, checker)
                traj.metadata.update({"valid": ok, "states_checked": n, "resolution": float(checker.resolution)})
            return traj
        ok, n, bad_u = check_valid(traj, checker, where=True)
        traj.metadata.update({"valid": ok, "states_checked": n, "resolution": float(checker.resolution),
                              "fine_knots": [list(map(float, f)) for f in fine]})
        if ok or time.monotonic() > t_end:
            return traj
        # knots 8x denser around each invalid state (the rounded corner hugs the polyline)
        h = traj.metadata["spacing"]
        f = 8.0 ** (attempt + 1)
        fine = fine + [(u - 10 * h, u + 10 * h, h / f) for u in bad_u]
    return traj


def stop_at_nodes(space, states, limits: Limits, dt: float, reason: str = "") -> Trajectory:
    """The fallback that always exists: each edge of the polyline from rest to rest, a
    trapezoidal (or triangular) profile of the fraction along it within the limits, so every
    position is on the path itself. Slow (it stops at every node), and said so in the metadata."""
    states = validate_states(states, space.dim)
    d = space.distance_many(states[:-1], states[1:])
    states = np.concatenate([states[:1], states[1:][d > 1e-12]])
    ts, qs, qds, qdds, clock, stretches = [], [], [], [], 0.0, []
    for a, b in zip(states[:-1], states[1:]):
        if space.kind == "se3":
            from .space import quat_angle
            lp, th = float(np.linalg.norm(b[:3] - a[:3])), float(quat_angle(a[3:], b[3:]))
            vf = min(limits.vmax[0] / lp if lp > 0 else np.inf, limits.vmax[1] / th if th > 0 else np.inf)
            af = min(limits.amax[0] / lp if lp > 0 else np.inf, limits.amax[1] / th if th > 0 else np.inf)
        else:
            dq = np.abs(b - a)
            with np.errstate(divide="ignore"):
                vf, af = float(np.min(np.asarray(limits.vmax) / dq)), float(np.min(np.asarray(limits.amax) / dq))
        vf, af = vf * SOLVER_MARGIN, af * SOLVER_MARGIN
        ta = vf / af
        if af * ta * ta >= 1.0:  # triangular: never reaches vf
            ta = math.sqrt(1.0 / af)
            tc, vpk = 0.0, af * ta
        else:
            vpk = vf
            tc = (1.0 - af * ta * ta) / vf
        T = 2 * ta + tc
        tt = np.arange(int(math.floor(T / dt)) + 1) * dt
        f = np.where(tt < ta, 0.5 * af * tt * tt, np.where(tt < ta + tc, 0.5 * af * ta * ta + vpk * (tt - ta),
                                                                1.0 - 0.5 * af * np.maximum(T - tt, 0) ** 2))
        fd = np.where(tt < ta, af * tt, np.where(tt < ta + tc, vpk, af * np.maximum(T - tt, 0)))
        fdd = np.where(tt < ta, af, np.where(tt < ta + tc, 0.0, -af))
        q = space.interpolate(a, b, np.clip(f, 0, 1))
        if space.kind == "se3":
            from .space import quat_conj, quat_mul
            rel = quat_mul(b[3:], quat_conj(a[3:]))
            rel = rel * (-1.0 if rel[0] < 0 else 1.0)
            ang = 2 * math.atan2(float(np.linalg.norm(rel[1:])), float(rel[0]))
            axis = rel[1:] / np.linalg.norm(rel[1:]) if np.linalg.norm(rel[1:]) > 0 else np.zeros(3)
            tang = np.concatenate([b[:3] - a[:3], axis * ang])
        else:
            tang = b - a
        ts.append(clock + tt); qs.append(q); qds.append(fd[:, None] * tang); qdds.append(fdd[:, None] * tang)
        stretches.append({"kind": "retimed", "t": [clock, clock + T]})
        clock += T
    ts.append([clock]); qs.append(states[-1:]); qds.append(np.zeros((1, tangent_dim(space))))
    qdds.append(np.zeros((1, tangent_dim(space))))
    t = np.concatenate(ts)
    keep = np.concatenate([[True], np.diff(t) > 1e-12])
    q, qd, qdd = np.concatenate(qs)[keep], np.concatenate(qds)[keep], np.concatenate(qdds)[keep]
    vr, ar = usage(space, limits, qd, qdd)
    meta = {"limits": limits.describe(), "dt": dt, "duration": clock, "fallback": "stop at every node: " + reason,
            "within_limits": bool(vr <= 1 + 1e-6 and ar <= 1 + 1e-6), "velocity_use": vr, "acceleration_use": ar,
            "operator_duration": None, "topp_windows": []}
    return Trajectory(t[keep], q, qd, qdd, space, meta, stretches)


def _retime(space, states, limits, times, operator, settings, resolution, spacing, fine=()) -> Trajectory:
    states = validate_states(states, space.dim)
    if len(states) < 2:
        raise TrajectoryError("a path to time needs at least two states")
    if times is not None:
        operator = (np.asarray(times, float), states)
    total = float(arc_lengths(states, space)[-1])
    if total <= 0:
        raise TrajectoryError("the path does not move (zero length)")
    spacing = spacing or min(total / 2000, resolution or np.inf)
    dense = densify(space, states, spacing, fine)
    path = GeometricPath(space, dense)
    path.fine, path.spacing = list(fine), spacing
    L = path.hi
    tol = settings.follow_tol or (2 * resolution if resolution else 0.01 * total)
    vb, ab = _solver_bounds(space, limits)
    t_op = None
    if operator is not None:
        t_op, q_op = np.asarray(operator[0], float), validate_states(operator[1], space.dim)
        if t_op.shape != (len(q_op),) or len(t_op) < 2:
            raise TrajectoryError("the recording's times and states differ in length (or fewer than 2)")
        _check_lengths(t_op, q_op, q_op, q_op)
    # the recording's mean period (a device that fell behind sends bursts: the median lies)
    dt = settings.dt or (float(t_op[-1] - t_op[0]) / (len(t_op) - 1) if t_op is not None else 1e-3)
    runs = _operator_runs(space, dense, path, t_op, q_op, tol, settings) if t_op is not None else []
    # the pieces over sigma: operator runs on their own clock, the gaps between as Hermites
    pieces, sig, s_at, r_at = [], 0.0, 0.0, 0.0
    r_nom = L / (t_op[-1] - t_op[0]) if t_op is not None and t_op[-1] > t_op[0] else 1.0
    floor = 1e-6 * max(r_nom, 1e-9)

    def gap(sa, sb, ra, rb):
        nonlocal sig
        if sb - sa <= 1e-9 * max(1.0, L):  # nothing left (rounding at the operator's last sample)
            return
        ra, rb = max(ra, floor), max(rb, floor)
        lam = (sb - sa) / max(0.5 * (ra + rb), r_nom)
        pieces.append(("retimed", sig, sig + lam, _hermite(sa, sb, ra, rb, lam, sig), None))
        sig += lam

    for ta, tb, spl in runs:
        sa, sb = float(spl(ta)), float(spl(tb))
        gap(s_at, sa, r_at, float(spl(ta, 1)))
        off = sig - ta
        pieces.append(("operator", sig, sig + (tb - ta), _Shifted(spl, off), off))
        sig += tb - ta
        s_at, r_at = sb, float(spl(tb, 1))
    gap(s_at, L, r_at, 0.0)
    line = _Timeline(path, pieces)
    t0 = float(t_op[0]) if t_op is not None else 0.0
    extra, scale = [], 1.0
    deadline = time.monotonic() + settings.budget_s
    for attempt in range(4):
        ss, sd, sdd, tgrid, windows = _time_law(space, line, limits, vb, ab, dt, settings, extra, scale)
        tt, s, q, qd, qdd, sig_t, vr_t, ar_t = _sample(space, line, limits, ss, sd, sdd, tgrid, dt)
        over = (vr_t > 1 + 1e-6) | (ar_t > 1 + 1e-6)
        if not over.any():
            break
        # between TOPP-RA's grid points, or between the operator check's samples: retime
        # around each such moment on a grid twice as fine, and check again
        extra = extra + [[sig_t[i] - 0.02, sig_t[min(j, len(sig_t) - 1)] + 0.02] for i, j in _runs(over)]
        scale *= 2.0
        # and a margin as large as the overshoot (a corner's curvature peaking between two grid
        # points of the finer grid still)
        vr, ar = float(vr_t.max()), float(ar_t.max())
        vb, ab = vb / min(1.1, max(1.0, vr)) * 0.99, ab / min(1.1, max(1.0, ar)) * 0.99  # 10% a round at most
        if time.monotonic() > deadline:
            break
    dur = float(tgrid[-1])
    # the stretches: where each piece starts and ends in time (sigma -> t through the grid)
    t_of = lambda v: float(np.interp(v, ss, tgrid)) + t0  # noqa: E731
    stretches = []
    for kind, a, b, f, off in pieces:
        st = {"kind": kind, "s": [float(f(a, 0)), float(f(b, 0))], "t": [t_of(a), t_of(b)]}
        if kind == "operator":  # the same stretch on the recording's clock, and how much of it
            st["operator_t"] = [float(a - off), float(b - off)]  # runs at exactly its pace
            st["kept_s"] = float((b - a) - sum(max(0.0, min(b, w1) - max(a, w0)) for w0, w1 in windows))
        stretches.append(st)
    vr, ar = float(vr_t.max()), float(ar_t.max())
    meta = {"limits": limits.describe(), "dt": dt, "follow_tol": tol, "spacing": spacing,
            "path_length": L, "duration": dur, "topp_windows": windows, "rounds": attempt + 1,
            "window_solves": line._cache.get("window_solves", []),  # noqa: SLF001
            "within_limits": bool(vr <= 1 + 1e-6 and ar <= 1 + 1e-6), "velocity_use": vr, "acceleration_use": ar,
            "operator_duration": float(t_op[-1] - t_op[0]) if t_op is not None else None}
    traj = Trajectory(tt + t0, q, qd, qdd, space, meta, stretches)
    traj._path, traj._s = path, s  # noqa: SLF001 (check_valid samples the spline, not only the samples)
    return traj


def _sample(space, line, limits, ss, sd, sdd, tgrid, dt):
    """The time law's rows sampled every ``dt``: times (from 0), s, q, qd, qdd, sigma, and the
    fractions of the limits used."""
    dur = float(tgrid[-1])
    tt = np.arange(int(math.floor(dur / dt + 1e-9)) + 1) * dt
    if tt[-1] < dur - 1e-9:
        tt = np.append(tt, dur)
    i = np.clip(np.searchsorted(tgrid, tt, side="right") - 1, 0, len(tgrid) - 2)
    h = tt - tgrid[i]
    sig_t = np.minimum(ss[i] + sd[i] * h + 0.5 * sdd[i] * h * h, ss[-1])
    sigd = sd[i] + sdd[i] * h
    sigdd = sdd[i]
    s, q, qd, qdd, vr, ar = line.sample(limits, sig_t, sigd, sigdd)
    return tt, s, q, qd, qdd, sig_t, vr, ar


def _time_law(space, line: _Timeline, limits, vb, ab, dt, settings, extra=(), scale: float = 1.0):
    """sigma's time law as rows (sigma, sigma-dot, sigma-ddot, t), constant acceleration from
    one row to the next: sigma-dot = 1 (the operator's pace) on the operator's stretches
    wherever that keeps every limit; TOPP-RA in windows around the rest (the replaced
    stretches, and the operator's moments beyond the limits, padded by ``settings.pad_s`` into
    the operator's time on each side, where it starts and ends at the operator's pace). A
    window TOPP-RA cannot solve grows (its pad doubles) until it covers the path."""
    lo, hi = line.lo, line.hi
    bad = [list(e) for e in extra] + _over_limits(line, limits, dt, settings)  # sigma intervals to retime
    # each interval's own pad: a window TOPP-RA cannot solve grows (0.25 -> 1 -> 4 s into the
    # operator's time on each side) without touching the others; past that it becomes the whole
    # path from rest to rest
    bad = sorted(bad)
    pads = [settings.pad_s] * len(bad)
    done: dict = {}  # (a, b) -> solution, kept across rounds
    while True:
        wins, members = [], []
        for i, (a, b) in enumerate(bad):
            a, b = max(lo, a - pads[i]), min(hi, b + pads[i])
            if wins and a <= wins[-1][1]:
                wins[-1][1] = max(wins[-1][1], b)
                members[-1].append(i)
            else:
                wins.append([a, b])
                members.append([i])
        solved, failed = [], None
        for k, (a, b) in enumerate(wins):
            key = (a, b)
            if key not in done:
                done[key] = _checked_window(space, line, limits, vb, ab, a, b, settings, scale,
                                            (a <= lo and line.pieces[0][0] != "operator",
                                             b >= hi and line.pieces[-1][0] != "operator"), extra, dt)
            if done[key] is None:
                failed = k
                break
            solved.append(done[key])
        if failed is None:
            break
        grown = [i for i in members[failed]]
        if max(pads[i] for i in grown) > min(hi - lo, 4.0):
            res = _checked_window(space, line, limits, vb, ab, lo, hi, settings, scale, (True, True), extra, dt)
            if res is None:
                raise TrajectoryError("TOPP-RA found no time law for this path within the limits")
            wins, solved = [[lo, hi]], [res]
            break
        for i in grown:
            pads[i] *= 4
    # the rows: sigma-dot = 1 between the windows
    rows_s, rows_sd, rows_sdd, rows_dt = [], [], [], []
    cur = lo
    for (a, b), (ss, sd, sdd, tg) in zip(wins, solved):
        if a > cur:
            rows_s.append([cur]); rows_sd.append([1.0]); rows_sdd.append([0.0]); rows_dt.append([a - cur])
        rows_s.append(ss[:-1]); rows_sd.append(sd[:-1]); rows_sdd.append(sdd[:-1]); rows_dt.append(np.diff(tg))
        cur = b
    if cur < hi:
        rows_s.append([cur]); rows_sd.append([1.0]); rows_sdd.append([0.0]); rows_dt.append([hi - cur])
    ss = np.concatenate(rows_s + [[hi]])
    sd = np.concatenate(rows_sd + [[solved[-1][1][-1] if wins and wins[-1][1] >= hi else 1.0]])
    sdd = np.concatenate(rows_sdd + [[0.0]])
    tg = np.concatenate([[0.0], np.cumsum(np.concatenate(rows_dt))])
    return ss, sd, sdd, tg, [[float(a), float(b)] for a, b in wins]


def _over_limits(line: _Timeline, limits, dt, settings) -> list:
    """The replaced stretches, and the operator's moments beyond the limits (sigma intervals;
    the same for every round of one timeline, so kept on it)."""
    key = ("over", dt, settings.check_every)
    if key in line._cache:  # noqa: SLF001
        return [list(b) for b in line._cache[key]]  # noqa: SLF001
    bad = []
    for kind, a, b, f, _ in line.pieces:
        if kind != "operator":
            bad.append([a, b])
            continue
        sg = np.linspace(a, b, max(3, int(math.ceil((b - a) / (settings.check_every * dt))) + 1))
        _, _, _, _, vr, ar = line.sample(limits, sg)
        over = (vr > 0.98) | (ar > 0.98)  # 2% below: it is checked every few samples
        for i, j in _runs(over):
            bad.append([sg[i], sg[min(j, len(sg) - 1)]])
    line._cache[key] = [list(b) for b in bad]  # noqa: SLF001
    return bad


def _checked_window(space, line, limits, vb, ab, a, b, settings, scale, at_rest, dense, dt, rounds: int = 3):
    """A window's time law (:func:`_topp_window`), its motion sampled every ``dt`` and checked
    against every limit; where it overshoots (between two grid points: a tight corner where the
    motion nearly stops), the window alone is solved again on a grid twice as fine there and a
    margin as large as the overshoot, so one window's corner costs that window, not a round of
    the whole trajectory."""
    res = None
    solves = line._cache.setdefault("window_solves", [])  # noqa: SLF001 ([a, b, solves], metadata)
    solves.append([float(a), float(b), 0])
    for _ in range(rounds):
        res = _topp_window(line, vb, ab, a, b, settings, scale, at_rest, dense=dense)
        solves[-1][2] += 1
        if res is None:
            return None
        *_, sig_t, vr, ar = _sample(space, line, limits, *res, dt)
        over = (vr > 1 + 1e-6) | (ar > 1 + 1e-6)
        if not over.any():
            return res
        dense = list(dense) + [[sig_t[i] - 0.02, sig_t[min(j, len(sig_t) - 1)] + 0.02] for i, j in _runs(over)]
        scale *= 2.0
        v, u = float(vr.max()), float(ar.max())
        vb, ab = vb / min(1.1, max(1.0, v)) * 0.99, ab / min(1.1, max(1.0, u)) * 0.99
    return res  # the whole trajectory's check decides what next


def _topp_window(line, vb, ab, a, b, settings, scale, at_rest, dense=()):
    n_op = n_rt = 0
    for kind, pa, pb, f, _ in line.pieces:
        ov = min(b, pb) - max(a, pa)
        if ov <= 0:
            continue
        if kind == "operator":
            n_op += ov * settings.grid_hz
        else:
            # at least a grid point per knot: the curvature of a rounded corner lives between them
            per = max(settings.grid_per_unit, 1.0 / max(line.path.spacing, 1e-9))
            n_rt += abs(float(f(min(b, pb), 0)) - float(f(max(a, pa), 0))) * per
    # bounded: toppra costs ~0.1 ms a grid point; a coarse grid's overshoot between its points is
    # caught by the check after sampling, and the margin grows to match
    n = min(settings.max_grid, max(settings.min_grid, int(math.ceil(scale * (n_op + n_rt)))))
    sd0 = 0.0 if at_rest[0] else 1.0
    sd1 = 0.0 if at_rest[1] else 1.0
    # every junction inside the window is a grid point: S'' jumps there, and TOPP-RA keeps the
    # limits at its grid points only
    joints = [p[1] for p in line.pieces if a < p[1] < b]
    # every spline knot is a grid point too: a rounded corner's curvature peaks at its knots
    sg = np.linspace(a, b, 20001)
    s_of = np.maximum.accumulate(line.S(sg)[0])
    knots = line.path.u[(line.path.u > s_of[0]) & (line.path.u < s_of[-1])]
    if len(knots) > settings.max_grid:
        knots = knots[:: int(math.ceil(len(knots) / settings.max_grid))]
    extra = [np.interp(knots, s_of, sg)]
    for e0, e1 in dense:  # where a sampled motion overshot: a grid as fine as the samples, and finer
        if e1 > a and e0 < b:
            extra.append(np.linspace(max(a, e0), min(b, e1), int(50 * scale) + 2))
    grid = np.unique(np.concatenate([np.linspace(a, b, n + 1), joints, *extra]))
    grid = grid[np.concatenate([[True], np.diff(grid) > 1e-9 * max(1.0, b - a)])]
    grid[0], grid[-1] = a, b  # exactly the window's ends (toppra insists)
    try:
        return _topp(line.window(a, b), vb, ab, grid, sd0, sd1)
    except TrajectoryError:
        return None


class _Shifted:
    """S(sigma) = spl(sigma - off): an operator run's progress on the timeline's clock."""

    def __init__(self, spl, off: float):
        self.spl, self.off = spl, off

    def __call__(self, x, order):
        return self.spl(x - self.off, order)


def check_valid(traj: Trajectory, checker, where: bool = False):
    """Every position the trajectory passes (the spline from its first to its last position,
    every half knot and at most every half resolution, each edge checked at the resolution):
    (all valid, states checked), and with ``where`` the arc positions of the invalid edges."""
    path = getattr(traj, "_path", None)
    if path is None:
        states, u = traj.q, None
    else:
        # as finely as the knots (the spline bends between them) and the resolution, whichever
        # is finer; each edge between two such states is checked at the resolution
        step = checker.resolution * 0.5
        n = max(2, int(math.ceil(path.length / step)) + 1)
        k = path.u
        # and every sample of the trajectory itself (a rounded corner can dip a fraction of a
        # millimetre past a chord between two of the others)
        u = np.unique(np.concatenate([np.linspace(path.lo, path.hi, n), k, 0.5 * (k[1:] + k[:-1]),
                                      getattr(traj, "_s", np.zeros(0))]))
        states = path.positions(u)
    before = checker.stats.states
    ok_edges = checker.edges_valid(states)
    ok = bool(np.all(ok_edges))
    checked = int(checker.stats.states - before)
    if not where:
        return ok, checked
    bad = [] if u is None else [float(x) for x in u[:-1][~ok_edges]]
    merged = []
    for x in bad:  # one entry per run
        if not merged or x - merged[-1] > 2 * step:
            merged.append(x)
    return ok, checked, merged


def summary_text(traj: Trajectory, valid: bool | None = None, checked: int = 0, resolution: float | None = None) -> str:
    """The lines ``pathmod retime`` prints."""
    m = traj.metadata
    lim = m["limits"]
    ops = [s for s in traj.stretches if s["kind"] == "operator"]
    kept = sum(s["t"][1] - s["t"][0] for s in ops)
    lines = [f"limits ({lim['source']}): vmax {lim['vmax']}, amax {lim['amax']}"
             + (" (SE(3): linear, angular)" if traj.space.kind == "se3" else ""),
             f"duration {traj.duration:.3f} s" + (f" (the recording's {m['operator_duration']:.3f} s: "
                                                    f"{traj.duration / m['operator_duration']:.3f}x)" if m.get("operator_duration") else ""),
             f"{len(ops)} stretch(es) at the operator's timing ({kept:.3f} s), "
             f"{len(traj.stretches) - len(ops)} retimed by TOPP-RA; {len(traj.t)} samples every {m['dt'] * 1e3:.3g} ms",
             f"limits used: velocity {m['velocity_use']:.3f}, acceleration {m['acceleration_use']:.3f} of the limits"
             f" ({'within' if m['within_limits'] else 'NOT within'})"]
    if valid is not None:
        lines.append(f"every state the motion passes: {'valid' if valid else 'NOT valid'} at resolution {resolution:g}"
                     f" ({checked:,} states checked)")
    return "\n".join(lines)
