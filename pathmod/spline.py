"""The geometric path a trajectory follows: one C2 cubic spline through the path, by arc length.

:func:`densify` gives the polyline's states every ``spacing`` at most (nodes nearer than a
quarter of it dropped, so a 1 kHz recording's tremor is not followed); :class:`GeometricPath`
is the natural cubic spline through them over the space's arc length, with toppra's path
interface; :func:`twist` turns its coordinates and their derivatives into velocities and
accelerations (SE(3): the world-frame twist, the quaternion normalised).
"""

from __future__ import annotations

import math

import numpy as np

from .path import arc_lengths
from .space import quat_mul, quat_normalize

def coords(space, states: np.ndarray) -> np.ndarray:
    """Spline coordinates: joints as they are; SE(3) position and a sign-continuous quaternion."""
    x = np.array(states, float)
    if space.kind == "se3":
        q = x[:, 3:]
        flips = np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1.0, 1.0))
        q[1:] *= flips[:, None]
    return x


def densify(space, states: np.ndarray, spacing: float, fine=()) -> np.ndarray:
    """The polyline's own states every ``spacing`` at most (its nodes kept, duplicates dropped);
    ``fine``: (u0, u1, spacing) arc-length intervals knotted more densely."""
    states = np.asarray(states, float)
    # a node nearer than a quarter knot to the last one kept is dropped (a 1 kHz recording has
    # thousands per knot: the spline through all of them would follow the hand's tremor)
    cum = arc_lengths(states, space)
    keep = np.zeros(len(states), bool)
    keep[0] = True
    last = 0.0
    for i in np.flatnonzero(np.diff(cum, prepend=-np.inf) > 0):  # in order; a Python loop on nodes
        if cum[i] - last >= 0.25 * spacing:
            keep[i], last = True, cum[i]
    if not keep[-1] and cum[-1] > 0:  # the last node always, in place of the last kept one
        kept = np.flatnonzero(keep)
        if len(kept) > 1:
            keep[kept[-1]] = False
        keep[-1] = True
    states = states[keep]
    d = space.distance_many(states[:-1], states[1:]) if len(states) > 1 else np.zeros(0)
    at = np.concatenate([[0.0], np.cumsum(d)])
    out = [states[:1]]
    for i, di in enumerate(d):
        h = spacing
        for u0, u1, hf in fine:
            if at[i] <= u1 and at[i + 1] >= u0:
                h = min(h, hf)
        n = max(1, int(math.ceil(di / h)))
        out.append(space.interpolate(states[i], states[i + 1], np.arange(1, n + 1) / n))
    return np.concatenate(out)


class _ToppraPath:
    """toppra's path interface over ``[lo, hi]`` (no waypoints: toppra picks its own grid)."""

    lo: float
    hi: float

    @property
    def path_interval(self):
        return np.array([self.lo, self.hi])

    @property
    def waypoints(self):
        return None


class GeometricPath(_ToppraPath):
    """C2 cubic spline through ``states`` by arc length (the space's distance), with toppra's
    path interface (``__call__(s, order)``, ``dof``, ``path_interval``) over ``[lo, hi]``."""

    def __init__(self, space, states: np.ndarray, spline=None, lo: float | None = None, hi: float | None = None):
        from scipy.interpolate import CubicSpline
        self.space = space
        if spline is None:
            self.nodes = np.asarray(states, float)
            self.u = arc_lengths(self.nodes, space)
            spline = CubicSpline(self.u, coords(space, self.nodes), bc_type="natural")
        self.spline = spline
        self.fine: list = []  # (u0, u1, spacing) where the knots are denser
        self.spacing = float(np.median(np.diff(spline.x))) if len(spline.x) > 1 else 1.0
        self.lo = float(spline.x[0] if lo is None else lo)
        self.hi = float(spline.x[-1] if hi is None else hi)

    @property
    def length(self) -> float:
        return self.hi - self.lo

    def __call__(self, s, order: int = 0):
        return self.spline(np.clip(s, self.lo, self.hi), order)

    @property
    def dof(self) -> int:
        return self.spline.c.shape[-1]

    def positions(self, s) -> np.ndarray:
        x = self(s)
        if self.space.kind == "se3":
            x = x.copy()
            x[..., 3:] = quat_normalize(x[..., 3:])
        return x


def twist(space, x, xd, xdd=None):
    """Joints: (xd, xdd). SE(3): world-frame (v, omega) and (a, alpha) from the spline's
    coordinates and their derivatives (the quaternion normalised: omega = 2 vec(d(q/|q|) q*))."""
    if space.kind != "se3":
        return xd, xdd
    q, qd = x[:, 3:], xd[:, 3:]
    n = np.linalg.norm(q, axis=1, keepdims=True)
    u = q / n
    ud = qd / n - u * np.sum(u * qd, axis=1, keepdims=True) / n
    conj = u * np.array([1.0, -1.0, -1.0, -1.0])
    w = 2.0 * quat_mul(ud, conj)[:, 1:]
    v = np.concatenate([xd[:, :3], w], axis=1)
    if xdd is None:
        return v, None
    qdd = xdd[:, 3:]
    # d/dt of ud: differentiate the normalisation once more
    a1 = np.sum(u * qd, axis=1, keepdims=True)
    udd = (qdd - ud * a1 - u * (np.sum(ud * qd, axis=1, keepdims=True) + np.sum(u * qdd, axis=1, keepdims=True))) / n \
        - ud * a1 / n
    alpha = 2.0 * quat_mul(udd, conj)[:, 1:]  # the ud x ud* term is real: no vector part
    return v, np.concatenate([xdd[:, :3], alpha], axis=1)
