"""A robot's limits as TOPP-RA's constraints, and the time-optimal law under them.

At each grid point of a parameterised path (pathmod.trajectory's timeline: positions and their
first and second derivatives in the spline's coordinates, plus the operator's pace as a dummy
coordinate) the limits become a cap on the path speed (:func:`_speed_cap`: per joint; SE(3), the
linear speed and the angular rate exactly) and acceleration rows ``lo <= A u + B x <= hi``
(:func:`_accel_rows`: per joint; SE(3), each norm kept by a 16-gon inscribed in its disk), a
margin (``SOLVER_MARGIN``) below the limits. :func:`_topp` solves the law with pathmod.topp's C
passes, or toppra's own where no compiler is found (:func:`_toppra`).
"""

from __future__ import annotations

import math

import numpy as np

from .limits import Limits
from .spline import twist
from .timed_motion import TrajectoryError


#: the limits TOPP-RA is given, as a fraction of the real ones: it enforces them at its grid
#: points only, and the spline between two of them may ask a little more
SOLVER_MARGIN = 0.9


def _solver_bounds(space, limits: Limits) -> tuple[np.ndarray, np.ndarray]:
    """The bounds TOPP-RA is given: per joint, or SE(3)'s (linear, angular) norms
    (:func:`_speed_cap`, :func:`_accel_rows`), a margin below the limits."""
    return np.asarray(limits.vmax, float) * SOLVER_MARGIN, np.asarray(limits.amax, float) * SOLVER_MARGIN


def _speed_cap(space, vb, x1: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
    """The largest path speed (d sigma / dt) each derivative row ``x1`` (spline coordinates
    and the dummy; SE(3): at positions ``x``) allows: joints, per joint; SE(3), the norm of the
    linear velocity and the angular rate |omega| of the normalised quaternion (exactly, not per
    axis); the dummy, 1 (the operator's pace)."""
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        if space.kind == "se3":
            w, _ = twist(space, x[:, :7], x1[:, :7])
            caps = [vb[0] / _norm(x1[:, :3]), vb[1] / _norm(w[:, 3:])]
        else:
            caps = [np.min(vb[None, :] / np.abs(x1[:, :-1]), axis=1)]
        caps.append(1.0 / np.abs(x1[:, -1]))
    return np.minimum(np.min(np.stack(caps), axis=0), 1e6)


def _make_speed_bound():
    import toppra.constraint as constraint

    class SpeedBound(constraint.LinearConstraint):
        """A velocity constraint as toppra's own (an upper bound on sigma-dot squared per grid
        point), from :func:`_speed_cap`."""

        def __init__(self, space, vb, dof):
            super().__init__()
            self.space, self.vb, self.dof = space, vb, dof

        def compute_constraint_params(self, path, gridpoints):
            cap = _speed_cap(self.space, self.vb, path(gridpoints, 1), path(gridpoints, 0))
            xbound = np.stack([np.zeros(len(gridpoints)), cap * cap], axis=1)
            return None, None, None, None, None, None, xbound

    class RowsBound(constraint.JointAccelerationConstraint):
        """:func:`_accel_rows` as toppra's acceleration constraint (its rows in place of the
        joints: toppra's own formulation, interpolation scheme)."""

        def __init__(self, space, ab):
            self.space, self.ab = space, ab
            m = 2 * _POLYGON if space.kind == "se3" else len(ab)
            super().__init__(np.zeros((m, 2)))

        def compute_constraint_params(self, path, gridpoints, *args, **kwargs):
            x, x1, x2 = path(gridpoints, 0), path(gridpoints, 1), path(gridpoints, 2)
            A, B, lo, hi = _accel_rows(self.space, self.ab, x, x1, x2)
            self.alim = np.stack([lo, hi], axis=1)
            return super().compute_constraint_params(_Rows(A, B, gridpoints), gridpoints, *args, **kwargs)

    return SpeedBound, RowsBound


class _Rows:
    """Rows as a toppra path whose derivatives are the rows' coefficients (RowsBound)."""

    def __init__(self, A, B, grid):
        self.A, self.B, self.grid, self.dof = A, B, grid, A.shape[1]

    def __call__(self, s, order=0):
        i = np.searchsorted(self.grid, s)
        return self.A[i] if order == 1 else self.B[i]


def _SpeedBound(space, vb, dof):
    global _BOUNDS
    if _BOUNDS is None:
        _BOUNDS = _make_speed_bound()
    return _BOUNDS[0](space, vb, dof)


def _RowsBound(space, ab):
    global _BOUNDS
    if _BOUNDS is None:
        _BOUNDS = _make_speed_bound()
    return _BOUNDS[1](space, ab)


_BOUNDS = None
#: SE(3): each norm bound |A u + B x| <= r is kept by this many two-sided rows: the 2K-gon
#: inscribed in the disk of radius r in the plane of A and B (where the acceleration lies)
_POLYGON = 8


def _norm(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->i", x, x))


def _polygon_rows(A: np.ndarray, B: np.ndarray, r: float):
    """Rows ``-h <= a u + b x <= h`` (h = r cos(pi / 2K)) whose polygon lies inside the disk
    |A u + B x| <= r for every (u, x): A u + B x = (alpha1 u + beta1 x) e1 + beta2 x e2 in the
    orthonormal basis (e1, e2) of span(A, B), and the rows are its components along K
    directions spread over half a turn."""
    nA = _norm(A)
    ok = nA > 1e-12 * max(1.0, float(nA.max(initial=0.0)))
    e1 = np.where(ok[:, None], A / np.where(ok, nA, 1.0)[:, None], 0.0)
    a1 = np.where(ok, nA, 0.0)
    b1 = np.where(ok, np.einsum("ij,ij->i", B, e1), _norm(B))  # where A vanishes: along B
    b2 = np.where(ok, _norm(B - b1[:, None] * e1), 0.0)
    th = np.arange(_POLYGON) * math.pi / _POLYGON
    c, sn = np.cos(th), np.sin(th)
    c[np.abs(c) < 1e-12] = 0.0  # cos(pi/2): a row on x alone, not one with a vanishing u term
    h = r * math.cos(math.pi / (2 * _POLYGON))
    return a1[:, None] * c, b1[:, None] * c + b2[:, None] * sn, np.full(_POLYGON, -h), np.full(_POLYGON, h)


def _accel_rows(space, ab, x: np.ndarray, x1: np.ndarray, x2: np.ndarray):
    """The acceleration rows ``lo <= A u + B x <= hi`` at each grid point (pathmod.topp), from
    the positions and derivatives of the spline coordinates (the dummy dropped: it has no
    limit). Joints: q' u + q'' x per joint. SE(3): the linear acceleration is p' u + p'' x, the
    angular one omega_s u + alpha_s x (the twist of the normalised quaternion per unit path
    speed, and its quadratic term: :func:`_twist` at s-dot = 1, s-ddot = 0); each norm within
    its bound through :func:`_polygon_rows`."""
    if space.kind != "se3":
        return x1[:, :-1], x2[:, :-1], -np.asarray(ab, float), np.asarray(ab, float)
    w, al = twist(space, x[:, :7], x1[:, :7], x2[:, :7])
    lin = _polygon_rows(x1[:, :3], x2[:, :3], float(ab[0]))
    ang = _polygon_rows(w[:, 3:], al[:, 3:], float(ab[1]))
    return tuple(np.concatenate([p, q], axis=-1) for p, q in zip(lin, ang))


def _topp(line, vb, ab, grid: np.ndarray, sd_start: float = 0.0, sd_end: float = 0.0):
    from . import topp
    m = 2 * _POLYGON if line.path.space.kind == "se3" else len(ab)
    if topp.available() and 4 * m + 2 <= topp._MAXROWS:  # (127 joints at most in C)
        space = line.path.space
        x, x1, x2 = line(grid, 0), line(grid, 1), line(grid, 2)
        A, B, lo, hi = _accel_rows(space, ab, x, x1, x2)
        cap = _speed_cap(space, vb, x1, x)
        try:
            x, _, _ = topp.solve(grid, A, B, lo, hi, cap * cap, sd_start ** 2, sd_end ** 2)
        except topp.ToppFailed as e:
            raise TrajectoryError(f"TOPP-RA found no time law within the limits ({e})") from None
        ss, sd = np.asarray(grid, float), np.sqrt(np.maximum(x, 0.0))
    else:
        ss, sd = _toppra(line, vb, ab, grid, sd_start, sd_end)
    ds = np.diff(ss)
    v = sd[:-1] + sd[1:]
    if np.any(v <= 0):
        raise TrajectoryError("TOPP-RA's time law stops inside the path")
    times = np.concatenate([[0.0], np.cumsum(2 * ds / v)])
    sdd = (sd[1:] ** 2 - sd[:-1] ** 2) / (2 * ds)
    return ss, sd, np.append(sdd, 0.0), times


def _toppra(line, vb, ab, grid: np.ndarray, sd_start: float, sd_end: float):
    """The same law from toppra's own passes (where pathmod.topp's C is not available)."""
    import toppra
    import toppra.algorithm as algo
    toppra.setup_logging("ERROR")
    pc_vel = _SpeedBound(line.path.space, vb, line.dof)
    pc_acc = _RowsBound(line.path.space, ab)
    try:
        inst = algo.TOPPRA([pc_vel, pc_acc], line, gridpoints=grid, parametrizer="ParametrizeConstAccel")
        inst.compute_parameterization(sd_start, sd_end)
    except Exception as e:  # toppra raises on degenerate inputs
        raise TrajectoryError(f"TOPP-RA failed: {e}") from None
    data = inst.problem_data
    if data.return_code != algo.ParameterizationReturnCode.Ok or data.sd_vec is None:
        raise TrajectoryError(f"TOPP-RA found no time law within the limits ({data.return_code})")
    return np.asarray(data.gridpoints, float), np.sqrt(np.maximum(np.asarray(data.sd_vec, float), 0.0) ** 2)
