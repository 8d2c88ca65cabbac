"""Configuration spaces: SE(3) for a free-flying body, a bounded real vector for joints.

(About 460 lines: the two spaces and the quaternion helpers they share, with the float paths
that must give the numpy paths' values bit for bit kept beside them.)

(About 400 lines: the two spaces, their batch and single-state fast paths, and the quaternion
helpers they share; every other module's geometry goes through here.)

A space answers the geometric questions every other part asks: distance, interpolation,
bounds, normalisation, and random sampling (always from a caller's ``numpy.random.Generator``,
so results are reproducible from a seed).

SE(3) configurations are ``x y z qw qx qy qz`` (MuJoCo's order). The distance is

    d(a, b) = |p_a - p_b| + w * angle(q_a, q_b),    angle in [0, pi]

with ``w`` the rotation weight. With ``w`` equal to the agent's bounding radius (the default the
scene picks), ``d`` bounds how far any point of the agent moves between ``a`` and ``b`` along the
interpolated motion, which is what makes a checking resolution in distance units meaningful.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np


def _as_states(q: np.ndarray, dim: int) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] != dim:
        raise ValueError(f"expected configurations of dimension {dim}, got shape {q.shape}")
    return q


def _float_pair(a, b, dim: int):
    """``a`` and ``b`` as lists of Python floats when both are float64 vectors of length ``dim``,
    else None (the caller then takes the general, validating path)."""
    if (type(a) is np.ndarray and type(b) is np.ndarray and a.dtype == np.float64 and b.dtype == np.float64
            and a.shape == (dim,) and b.shape == (dim,)):
        return a.tolist(), b.tolist()
    return None


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) with w >= 0, vectorised over the last axis."""
    q = np.asarray(q, dtype=np.float64)
    n = np.sqrt(np.add.reduce(q * q, axis=-1, keepdims=True))  # np.linalg.norm's own formula, without its overhead
    # (n < 1e-12).any() without its Python wrapper (a NaN passes either way)
    if n.size and np.minimum.reduce(n, axis=None) < 1e-12:
        raise ValueError("zero quaternion")
    q = q / n
    return np.where(q[..., :1] < 0, -q, q)


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of 3-vectors (broadcast over leading axes), bit for bit: the same products and
    differences in the same order, without ``np.cross``'s axis handling (about 100 us a call on a
    loaded machine, against 40-75; the FCL checker poses every batch with two of them)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products (w, x, y, z), broadcast over leading axes:

        w = aw bw - ax bx - ay by - az bz        x = aw bx + ax bw + ay bz - az by
        y = aw by - ax bz + ay bw + az bx        z = aw bz + ax by - ay bx + az bw

    summed left to right as written, a's component m giving every output's m-th term: four
    products of a column of ``a`` with ``b`` permuted and signed (``x - y`` is ``x + (-y)`` and
    a sign flip is exact in IEEE arithmetic, so the same values bit for bit as the 28 column
    operations written out, in a third of the numpy calls)."""
    a, b = np.asarray(a), np.asarray(b)
    out = a[..., 0:1] * b
    for m in (1, 2, 3):
        out = out + a[..., m:m + 1] * (b[..., _QPERM[m]] * _QSIGN[m])
    return out


# quat_mul's term m: which of b's components goes with a's m-th into each output, and its sign
_QPERM = (None, [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0])
_QSIGN = (None, np.array([-1.0, 1.0, -1.0, 1.0]), np.array([-1.0, 1.0, 1.0, -1.0]), np.array([-1.0, -1.0, 1.0, 1.0]))


def quat_conj(q: np.ndarray) -> np.ndarray:
    """The inverse rotation of unit quaternions (w, x, y, z)."""
    return np.asarray(q) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    if type(v) is np.ndarray and v.shape == (3,) and v.dtype == np.float64:
        return np.array(_rotvec_one(*v.tolist()))
    v = np.asarray(v, dtype=np.float64)
    theta = np.sqrt(np.add.reduce(v * v, axis=-1, keepdims=True))  # np.linalg.norm's formula
    half = 0.5 * theta
    # sin(x)/x is smooth at 0; np.sinc(x/pi) == sin(x)/x
    k = 0.5 * np.sinc(half / np.pi)
    return np.concatenate([np.cos(half), v * k], axis=-1)


def _rotvec_one(x: float, y: float, z: float) -> list:
    """``quat_from_rotvec`` of one rotation vector in Python floats: the same operations (numpy
    sums the 3 squares left to right; ``np.sinc(u)`` is ``sin(pi u) / (pi u)``, eps at 0; math's
    sin and cos are numpy's here), so the same values bit for bit (the retractor's corrections)."""
    half = 0.5 * math.sqrt(x * x + y * y + z * z)
    u = math.pi * (half / math.pi)
    u = u if u else _EPS
    k = 0.5 * (math.sin(u) / u)
    return [math.cos(half), x * k, y * k, z * k]


_EPS = float(np.finfo(np.float64).eps)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle between unit quaternions, in [0, pi] (q and -q are the same rotation)."""
    # np.sum and np.clip without their Python wrappers (the same values: |dot| >= 0 or NaN)
    dot = np.abs(np.add.reduce(np.asarray(a) * np.asarray(b), axis=-1))
    return 2.0 * np.arccos(np.minimum(dot, 1.0))


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-arc spherical interpolation; ``a``, ``b`` (4,), ``t`` (n,) -> (n, 4)."""
    t = np.asarray(t, dtype=np.float64)[:, None]
    dot = float(np.dot(a, b))
    if dot < 0.0:  # shortest arc
        b = -b
        dot = -dot
    if dot > 0.9995:  # nearly equal: linear then renormalise, avoids 0/0
        out = a + t * (b - a)
    else:
        theta = np.arccos(dot)
        s = np.sin(theta)
        out = (np.sin((1.0 - t) * theta) / s) * a + (np.sin(t * theta) / s) * b
    return quat_normalize(out)


def interpolate_pairs(space, A: np.ndarray, B: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Row-wise ``space.interpolate(A[i], B[i], t[i])``, vectorised (the same formulas)."""
    t = np.asarray(t, float)[:, None]
    if space.kind != "se3":
        return A + t * (B - A)
    out = np.empty((len(A), 7))
    out[:, :3] = A[:, :3] + t * (B[:, :3] - A[:, :3])
    qa, qb = A[:, 3:], B[:, 3:].copy()
    dot = np.sum(qa * qb, axis=1)
    flip = dot < 0
    qb[flip] *= -1
    dot = np.abs(dot)
    lin = dot > 0.9995
    theta = np.arccos(np.clip(dot, -1, 1))[:, None]
    s = np.where(lin[:, None], 1.0, np.sin(theta))
    sl = (np.sin((1.0 - t) * theta) / s) * qa + (np.sin(t * theta) / s) * qb
    q = np.where(lin[:, None], qa + t * (qb - qa), sl)
    out[:, 3:] = quat_normalize(q)
    return out


@dataclass(frozen=True)
class SE3Space:
    """Free-flying rigid body: position in an axis-aligned box, any orientation."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]
    rotation_weight: float = 1.0
    dim: int = field(default=7, init=False)
    kind: str = field(default="se3", init=False)

    def __post_init__(self):
        lo, hi = np.asarray(self.low, float), np.asarray(self.high, float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo) or not np.all(np.isfinite(lo + hi)):
            raise ValueError(f"invalid SE(3) bounds {self.low} .. {self.high}")
        if not (self.rotation_weight > 0 and np.isfinite(self.rotation_weight)):
            raise ValueError("rotation weight must be positive")

    # --- description -----------------------------------------------------------------
    def describe(self) -> dict:
        return {"type": "se3", "low": list(map(float, self.low)), "high": list(map(float, self.high)),
                "rotation_weight": float(self.rotation_weight)}

    @property
    def extent(self) -> float:
        """Largest distance between two states (OMPL's getMaximumExtent)."""
        return float(np.linalg.norm(np.subtract(self.high, self.low)) + self.rotation_weight * np.pi)

    # --- metric ----------------------------------------------------------------------
    def distance(self, a, b) -> float:
        """``distance_many`` for two states, in Python floats: the same operations in the same
        order (numpy sums 3 or 4 terms left to right; only arccos must stay numpy's), so the same
        value bit for bit, without a dozen numpy calls (``Checker.segments`` asks this per edge)."""
        pair = _float_pair(a, b, 7)
        if pair is None:
            return float(self.distance_many(a, b)[0])
        (ax, ay, az, aw, ai, aj, ak), (bx, by, bz, bw, bi, bj, bk) = pair
        dx, dy, dz = ax - bx, ay - by, az - bz
        dot = abs(aw * bw + ai * bi + aj * bj + ak * bk)
        angle = 2.0 * float(np.arccos(min(max(dot, 0.0), 1.0)))
        return math.sqrt(dx * dx + dy * dy + dz * dz) + self.rotation_weight * angle

    def distance_many(self, a, b) -> np.ndarray:
        a, b = _as_states(a, 7), _as_states(b, 7)
        d = a[:, :3] - b[:, :3]
        # np.linalg.norm(d, axis=1)'s own formula, without its overhead
        return np.sqrt(np.add.reduce(d * d, axis=1)) + self.rotation_weight * quat_angle(a[:, 3:], b[:, 3:])

    def interpolate(self, a, b, t) -> np.ndarray:
        """States at fractions ``t`` (scalar or array) from ``a`` to ``b``."""
        if type(t) in (float, np.float64) and type(a) is np.ndarray and type(b) is np.ndarray \
                and a.dtype == np.float64 and b.dtype == np.float64 and a.shape == (7,) and b.shape == (7,):
            # one state: the same values in Python floats (``interpolator``), without a dozen
            # numpy calls (bridge's samples, RRT-Connect's steps)
            return np.array(self.interpolator(a, b)(float(t)))
        a, b = np.asarray(a, float), np.asarray(b, float)
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.empty((ts.size, 7))
        out[:, :3] = a[:3] + ts[:, None] * (b[:3] - a[:3])
        out[:, 3:] = slerp(a[3:], b[3:], ts)
        return out if np.ndim(t) else out[0]

    def slerp_params(self, a, b) -> tuple[list, list, bool, float, float]:
        """``interpolate``'s edge a -> b in Python floats: (a, b with b's quaternion on a's
        hemisphere, slerp's linear case, theta, sin theta; 0 and 1 in the linear case), the
        values ``interpolator`` and the FCL mesh body's C walk compute each state from."""
        pair = _float_pair(a, b, 7)
        ra, rb = pair if pair is not None else (np.asarray(a, float).tolist(), np.asarray(b, float).tolist())
        aw, ai, aj, ak = ra[3:]
        bw, bi, bj, bk = rb[3:]
        # slerp's np.dot of the two quaternions: numpy's dot of 4 float64 sums the products left
        # to right, as written here (tests/test_space.py compares); without np.dot, np.sin and
        # the slices an interpolator cost 4.7 us, now 2.5 (32k a spirelli search of 2 seeds)
        dot = aw * bw + ai * bi + aj * bj + ak * bk
        if dot < 0.0:  # shortest arc
            rb[3:] = -bw, -bi, -bj, -bk
            dot = -dot
        if dot > 0.9995:  # slerp's linear case
            return ra, rb, True, 0.0, 1.0
        theta = float(np.arccos(dot))
        return ra, rb, False, theta, math.sin(theta)  # libm's sin is numpy's (as in ``interpolator``)

    def interpolator(self, a, b):
        """``interpolate(a, b, t)`` for one float ``t`` at a time, as a list of Python floats: the
        same operations in the same order, with numpy only for the edge's angle (``math.sin``
        gives numpy's ``sin`` values here; tests/test_space.py checks the whole state bit for
        bit), so that a walk along an edge that stops early computes only the states it checks
        (the FCL checker's mesh-body walk without its C loop: ``edge_first_invalid``)."""
        ra, rb, lin, theta, s = self.slerp_params(a, b)
        ax, ay, az, aw, ai, aj, ak = ra
        bx, by, bz, bw, bi, bj, bk = rb
        dx, dy, dz = bx - ax, by - ay, bz - az
        sqrt, sin = math.sqrt, math.sin
        if lin:
            ew, ei, ej, ek = bw - aw, bi - ai, bj - aj, bk - ak

            def at(t):
                w, i, j, k = aw + t * ew, ai + t * ei, aj + t * ej, ak + t * ek
                n = sqrt(w * w + i * i + j * j + k * k)
                w, i, j, k = w / n, i / n, j / n, k / n
                if w < 0:
                    w, i, j, k = -w, -i, -j, -k
                return [ax + t * dx, ay + t * dy, az + t * dz, w, i, j, k]
            return at

        def at(t):
            fa, fb = sin((1.0 - t) * theta) / s, sin(t * theta) / s
            w, i, j, k = fa * aw + fb * bw, fa * ai + fb * bi, fa * aj + fb * bj, fa * ak + fb * bk
            n = sqrt(w * w + i * i + j * j + k * k)
            w, i, j, k = w / n, i / n, j / n, k / n
            if w < 0:
                w, i, j, k = -w, -i, -j, -k
            return [ax + t * dx, ay + t * dy, az + t * dz, w, i, j, k]
        return at

    # --- bounds ----------------------------------------------------------------------
    def in_bounds_many(self, q) -> np.ndarray:
        q = _as_states(q, 7)
        return np.all((q[:, :3] >= self.low) & (q[:, :3] <= self.high), axis=1)

    def in_bounds(self, q) -> bool:
        return bool(self.in_bounds_many(q)[0])

    def normalize(self, q) -> np.ndarray:
        q = np.array(q, dtype=np.float64, copy=True)
        q[..., 3:] = quat_normalize(q[..., 3:])
        return q

    # --- sampling --------------------------------------------------------------------
    def sample_uniform(self, rng: np.random.Generator, n: int) -> np.ndarray:
        out = np.empty((n, 7))
        out[:, :3] = rng.uniform(self.low, self.high, size=(n, 3))
        out[:, 3:] = quat_normalize(rng.normal(size=(n, 4)))  # uniform on SO(3)
        return out

    def random_directions(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` tangent directions (v, omega) of unit length in this metric (|v| + w|omega| = 1)."""
        g = rng.normal(size=(n, 6))
        norm = np.linalg.norm(g[:, :3], axis=1) + np.linalg.norm(g[:, 3:], axis=1)
        g /= norm[:, None]
        g[:, 3:] /= self.rotation_weight
        return g

    def step(self, q, direction, size: float) -> np.ndarray:
        """Move ``q`` by ``size`` along a tangent ``direction``: translate, then rotate in the world frame."""
        q = np.asarray(q, float)
        d = np.asarray(direction, float) * size
        out = np.empty(7)
        out[:3] = q[:3] + d[:3]
        out[3:] = quat_normalize(quat_mul(quat_from_rotvec(d[3:]), q[3:]))
        return out

    def step_many(self, qs, d) -> np.ndarray:
        """``step(qs[i], d[i], 1.0)`` for each row, vectorised: the same operations, so the same
        values bit for bit (bridge's perturbations draw 32 at a time)."""
        qs, d = _as_states(qs, 7), np.asarray(d, dtype=np.float64)
        out = np.empty((len(qs), 7))
        out[:, :3] = qs[:, :3] + d[:, :3]
        out[:, 3:] = quat_normalize(quat_mul(quat_from_rotvec(d[:, 3:]), qs[:, 3:]))
        return out

    def sample_near(self, rng: np.random.Generator, q, radius: float, n: int = 1) -> np.ndarray:
        """``n`` states within distance ``radius`` of ``q`` (uniform direction, uniform size)."""
        dirs = self.random_directions(rng, n)
        sizes = rng.uniform(0.0, radius, size=n)
        return np.stack([self.step(q, d, s) for d, s in zip(dirs, sizes)])

    def enforce_bounds(self, q) -> np.ndarray:
        q = self.normalize(q)
        # np.clip(q[..., :3], self.low, self.high)'s values, without its wrappers and the bounds'
        # conversion each call (bridge's chains and samples, the retractor's corrections)
        lo, hi = self._bounds
        q[..., :3] = np.minimum(np.maximum(q[..., :3], lo), hi)
        return q

    @functools.cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.low, dtype=np.float64), np.asarray(self.high, dtype=np.float64)


@dataclass(frozen=True)
class JointSpace:
    """Bounded real vector space of hinge and slide joints (Euclidean metric, linear interpolation).

    Unlimited hinges are bounded to [-pi, pi] and not wrapped, so a motion never jumps across the
    seam: the simple choice that keeps interpolation and distance consistent.
    """

    low: tuple[float, ...]
    high: tuple[float, ...]
    names: tuple[str, ...] = ()
    kind: str = field(default="joints", init=False)

    def __post_init__(self):
        lo, hi = np.asarray(self.low, float), np.asarray(self.high, float)
        if lo.ndim != 1 or lo.shape != hi.shape or lo.size == 0 or np.any(hi <= lo):
            raise ValueError(f"invalid joint bounds {self.low} .. {self.high}")

    @property
    def dim(self) -> int:
        return len(self.low)

    def describe(self) -> dict:
        return {"type": "joints", "low": list(map(float, self.low)), "high": list(map(float, self.high)),
                "names": list(self.names)}

    @property
    def extent(self) -> float:
        return float(np.linalg.norm(np.subtract(self.high, self.low)))

    def distance(self, a, b) -> float:
        """``distance_many`` for two states, in Python floats, bit for bit (numpy sums up to 7
        squares left to right; longer rows it sums pairwise, so those stay numpy)."""
        pair = _float_pair(a, b, self.dim) if self.dim <= 7 else None
        if pair is None:
            return float(self.distance_many(a, b)[0])
        total = 0.0
        for x, y in zip(*pair):
            d = x - y
            total += d * d
        return math.sqrt(total)

    def distance_many(self, a, b) -> np.ndarray:
        a, b = _as_states(a, self.dim), _as_states(b, self.dim)
        d = a - b
        return np.sqrt(np.add.reduce(d * d, axis=1))  # np.linalg.norm(d, axis=1)'s own formula, without its overhead

    def interpolate(self, a, b, t) -> np.ndarray:
        if (isinstance(t, float) and type(a) is np.ndarray and type(b) is np.ndarray and a.ndim == 1
                and a.shape == b.shape and a.dtype == b.dtype == np.float64):
            # one fraction: the same operations per component as below, without the array of
            # fractions (a search interpolates once per extension)
            return a + t * (b - a)
        a, b = np.asarray(a, float), np.asarray(b, float)
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = a + ts[:, None] * (b - a)
        return out if np.ndim(t) else out[0]

    def in_bounds_many(self, q) -> np.ndarray:
        q = _as_states(q, self.dim)
        return np.all((q >= self.low) & (q <= self.high), axis=1)

    def in_bounds(self, q) -> bool:
        return bool(self.in_bounds_many(q)[0])

    def normalize(self, q) -> np.ndarray:
        return np.array(q, dtype=np.float64, copy=True)

    def sample_uniform(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.uniform(self.low, self.high, size=(n, self.dim))

    def random_directions(self, rng: np.random.Generator, n: int) -> np.ndarray:
        g = rng.normal(size=(n, self.dim))
        return g / np.linalg.norm(g, axis=1, keepdims=True)

    def step(self, q, direction, size: float) -> np.ndarray:
        return np.asarray(q, float) + size * np.asarray(direction, float)

    def sample_near(self, rng: np.random.Generator, q, radius: float, n: int = 1) -> np.ndarray:
        dirs = self.random_directions(rng, n)
        return np.asarray(q, float) + dirs * rng.uniform(0.0, radius, size=(n, 1))

    def enforce_bounds(self, q) -> np.ndarray:
        return np.clip(np.asarray(q, float), self.low, self.high)


Space = SE3Space | JointSpace


def space_from_description(desc: dict) -> Space:
    """Inverse of ``space.describe()``; raises ValueError on anything malformed."""
    if not isinstance(desc, dict):
        raise ValueError("space description must be a map")
    kind = desc.get("type")
    try:
        if kind == "se3":
            return SE3Space(tuple(map(float, desc["low"])), tuple(map(float, desc["high"])),
                            float(desc.get("rotation_weight", 1.0)))
        if kind == "joints":
            return JointSpace(tuple(map(float, desc["low"])), tuple(map(float, desc["high"])),
                              tuple(map(str, desc.get("names", ()))))
    except (KeyError, TypeError) as e:
        raise ValueError(f"malformed space description: {e}") from None
    raise ValueError(f"unknown space type {kind!r}")
