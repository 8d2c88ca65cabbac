"""TOPP-RA's two passes in C (``_topp.c``) for :mod:`pathmod.trajectory`, with toppra as the
fallback where no C compiler is found.

The problem is toppra's: on a grid s_0 .. s_{n-1}, find x_i = s-dot^2 >= 0 and u_i = s-ddot
with x_{i+1} = x_i + 2 (s_{i+1} - s_i) u_i, x_i <= xmax_i, and at every grid point the rows
``lo_j <= A_ij u + B_ij x <= hi_j``, with toppra's interpolation scheme (stage i also keeps
stage i+1's rows, written through x_{i+1}); x_0 and x_{n-1} given. The backward pass computes the
controllable sets K_i, the forward pass takes the largest u that stays in K_{i+1}: the
time-optimal law, as toppra's seidel solver finds it, about 100x faster here (toppra's passes
are Python loops; Fourier-Motzkin elimination of u solves each two-variable stage exactly).
``PATHMOD_TOPP=toppra`` forces the fallback.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import subprocess

import numpy as np

_SRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_topp.c")
_MAXROWS = 512  # TP_MAXROWS in _topp.c
_fn = None
_tried = False
error: str | None = None


class ToppFailed(ValueError):
    """No time law: a controllable set is empty, or the start speed is outside it."""


def _load():
    global _fn, _tried, error
    if _tried:
        return _fn
    _tried = True
    if os.environ.get("PATHMOD_TOPP") == "toppra":
        error = "PATHMOD_TOPP=toppra"
        return None
    from .validity.cloop import _build
    try:
        lib = ctypes.CDLL(_build(_SRC, "pathmod_topp"))
    except (OSError, subprocess.SubprocessError) as e:
        error = f"the TOPP-RA passes could not be built (toppra's Python passes instead): {e}"
        return None
    fn = lib.pathmod_topp
    P, I, D = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    fn.argtypes = [I, I, I, P, P, P, P, P, P, D, D, P, P, P, P]
    fn.restype = I
    global _sample_fn
    _sample_fn = lib.pathmod_sample
    _sample_fn.argtypes = [I, P, P, P, I, P, P, I, P, P, I, I, D, D, P, P, P, P, P, P, P, P]
    _sample_fn.restype = None
    _fn = fn
    return fn


def available() -> bool:
    """The C passes and sampler are built and not :func:`disabled`."""
    return not _off and _load() is not None


_off = False


@contextlib.contextmanager
def disabled():
    """toppra's passes and numpy's sampling inside (for comparisons: benchmarks and tests)."""
    global _off
    prev, _off = _off, True
    try:
        yield
    finally:
        _off = prev


def solve(s, A, B, lo, hi, xmax, x0: float, xn: float, interpolate: bool = True):
    """(x, u, K) of the time-optimal law (module docstring); raises :class:`ToppFailed`."""
    fn = _load()
    if fn is None:
        raise RuntimeError(error or "the C passes are not available")
    s = np.ascontiguousarray(s, float)
    A, B = np.ascontiguousarray(A, float), np.ascontiguousarray(B, float)
    lo, hi = np.ascontiguousarray(lo, float), np.ascontiguousarray(hi, float)
    xmax = np.ascontiguousarray(xmax, float)
    n, m = A.shape
    if len(s) != n or B.shape != (n, m) or lo.shape != (m,) or hi.shape != (m,) or xmax.shape != (n,) or n < 2:
        raise ValueError("topp.solve: inconsistent shapes")
    if 4 * m + 2 > _MAXROWS:
        raise ValueError(f"topp.solve: {m} constraints per point, at most {(_MAXROWS - 2) // 4}")
    K, x, u = np.empty((n, 2)), np.empty(n), np.empty(n - 1)
    where = ctypes.c_int(-1)
    p = lambda a: a.ctypes.data  # noqa: E731
    rc = fn(n, m, int(bool(interpolate)), p(s), p(A), p(B), p(lo), p(hi), p(xmax), float(x0), float(xn),
            p(K), p(x), p(u), ctypes.byref(where))
    if rc == 1:
        raise ToppFailed(f"no time law: the controllable set is empty at grid point {where.value} of {n}")
    if rc == 2:
        raise ToppFailed(f"the start speed is not controllable (x0 {x0:g} outside [{K[0, 0]:g}, {K[0, 1]:g}])")
    if rc != 0:
        raise ValueError(f"topp.solve: return code {rc}")
    return x, u, K


def sample(Sx, Sc, spline, glo: float, ghi: float, se3: bool, vmax, amax, sig, sigd, sigdd):
    """x(sigma) = g(S(sigma)) and its time derivatives at each sample (``pathmod_sample`` in
    _topp.c): S a piecewise cubic over sigma (breakpoints ``Sx``, scipy PPoly coefficients
    ``Sc``), g the cubic spline ``spline`` over s clamped to [glo, ghi]; sigma, sigma-dot and
    sigma-ddot per sample. Returns s, q, qd, qdd, and per sample the largest fraction of the
    velocity and of the acceleration limits used."""
    if _load() is None:
        raise RuntimeError(error or "the C passes are not available")
    f = _sample_fn
    sig, sigd, sigdd = (np.ascontiguousarray(np.broadcast_to(np.asarray(a, float), np.shape(sig))) for a in (sig, sigd, sigdd))
    Sx, Sc = np.ascontiguousarray(Sx, float), np.ascontiguousarray(Sc, float)
    gx, gc = np.ascontiguousarray(spline.x, float), np.ascontiguousarray(spline.c, float)
    D = gc.shape[-1]
    if D > _MAXDIM or Sc.shape != (4, len(Sx) - 1) or gc.shape[:2] != (4, len(gx) - 1):
        raise ValueError("topp.sample: inconsistent shapes (or more than 64 coordinates)")
    vmax, amax = np.ascontiguousarray(vmax, float), np.ascontiguousarray(amax, float)
    n, Dt = len(sig), (6 if se3 else D)
    s, q, qd, qdd, vr, ar = np.empty(n), np.empty((n, D)), np.empty((n, Dt)), np.empty((n, Dt)), np.empty(n), np.empty(n)
    p = lambda a: a.ctypes.data  # noqa: E731
    f(n, p(sig), p(sigd), p(sigdd), len(Sx) - 1, p(Sx), p(Sc), len(gx) - 1, p(gx), p(gc), D, int(bool(se3)),
      float(glo), float(ghi), p(vmax), p(amax), p(s), p(q), p(qd), p(qdd), p(vr), p(ar))
    return s, q, qd, qdd, vr, ar


_sample_fn = None
_MAXDIM = 64  # TP_MAXDIM
