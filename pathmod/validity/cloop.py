"""The C loops behind MujocoChecker's batch path: ``_collide.c``, built at install (else on first use).

(About 520 lines: the build, the ctypes mirror of the C structs and one method per C entry point;
the pair plan is pairs.py, the layout check clayout.py.)

Why: ``mujoco.batch`` runs ``mj_fwdPosition`` (inertia, factorisation, constraint assembly, ...)
and copies each simulation's state in and out, so on 2 cores it stays well below what
``mj_kinematics`` + ``mj_collision`` cost in C (docs/validity.md has the numbers). ``_collide.c``
does only kinematics and collision, on ``nthread`` POSIX threads with one ``mjData`` each, in
one of two ways with the same answers:

- ``pairs`` (the default, ``pair_plan``): only the agent-world geom pairs ``mj_collision`` could
  test (``pairs.allowed_pairs``) and the agent's tested self pairs (``pairs.self_pairs``), behind AABB and bounding-sphere rejections, through MuJoCo's own
  narrowphase functions, stopping at the first contact: no broadphase over the whole scene;
- ``mj_collision`` itself (``pair_plan`` returns None for models it cannot plan exactly: flexes,
  sleeping, contact overrides, ...).

The library is compiled with the system C compiler (``cc``, or ``$CC``) against the headers and
``libmujoco`` of the ``mujoco`` wheel: by pip at install, beside this file, or, where the install
did not build it for this source and this MuJoCo, at first use into a cache directory
(``pathmod.cache.cache_dir()``: ``$PATHMOD_CACHE``, else ``$XDG_CACHE_HOME/pathmod``), keyed by the
source and that MuJoCo library (``cbuild.py``, which can start it early in the background).
``load()`` returns None, with the reason in ``load.error``, when that is not possible (no
compiler, no headers, ``PATHMOD_NO_CLOOP=1``): callers then fall back to ``mujoco.batch``.
"""

from __future__ import annotations

import ctypes
import math
import os
import subprocess
import time

import mujoco
import numpy as np

from .cbuild import COLLIDE_SRC, build

_SRC = COLLIDE_SRC
_lib = None
_tried = False
_layout_error = None


# the build (compiler, cache key, the early background start) is cbuild.py: it imports no MuJoCo
_build = build


def load():
    """The ctypes library (``pathmod_check_all``, ``pathmod_first_invalid``, ...), or None (reason in
    ``load.error``)."""
    global _lib, _tried, _layout_error
    if _layout_error is not None:
        raise _layout_error
    if _tried:
        return _lib
    _tried = True
    load.error = None
    if os.environ.get("PATHMOD_NO_CLOOP"):
        load.error = "disabled by PATHMOD_NO_CLOOP"
        return None
    try:
        lib = ctypes.CDLL(_build())
        P, N = ctypes.c_void_p, ctypes.c_int64
        lib.pathmod_check_all.argtypes = [P, P, N, P]      # ctx, rows, n, out
        lib.pathmod_first_invalid.argtypes = [P, P, N]     # ctx, rows, n
        lib.pathmod_check_edge.argtypes = [P, P, P, N]     # ctx, edge, fractions, n
        lib.pathmod_edge_states.argtypes = [P, P, P, N, P]  # ctx, edge, fractions, n, out
        lib.pathmod_check_edges.argtypes = [P, P, N]       # ctx, edges, total interior states
        lib.pathmod_contacts.argtypes = [P, P, N, P]       # ctx, rows, n, contacts_t
        lib.pathmod_collect.argtypes = [P, P, N, P, P, N, P]  # ctx, nodes, n, edges, out, cap, checked
        I, D = ctypes.c_int, ctypes.c_double
        # ctx, rows, n, agent flags, body, joint, weights, margin, max contacts, flag, H, g
        lib.pathmod_rigid_steps.argtypes = [P, P, N, P, I, I, P, D, I, P, P, P]
        lib.pathmod_extend.argtypes = [P, P]  # ctx, extend_t
        lib.pathmod_se3_nearest.argtypes = [P, N, P, ctypes.c_double, P]  # tree, n, target, weight, out
        lib.pathmod_body_edge.argtypes = [P, P, N, P, P]  # edge, fractions, n, constants, out
        lib.pathmod_body_rows.argtypes = [P, N, P, ctypes.c_int, P]  # rows, n, constants, bounds?, out
        for f in (lib.pathmod_check_all, lib.pathmod_first_invalid, lib.pathmod_check_edge, lib.pathmod_edge_states, lib.pathmod_check_edges,
                  lib.pathmod_contacts, lib.pathmod_collect, lib.pathmod_rigid_steps, lib.pathmod_extend,
                  lib.pathmod_se3_nearest, lib.pathmod_body_edge, lib.pathmod_body_rows):
            f.restype = N
        # outside the fallback below: a mismatch is a bug to fix, not a reason to run slower
        from .clayout import LayoutError
        try:
            check_layout_of(lib)
        except LayoutError as e:
            _layout_error = e
            raise
        _lib = lib
    except (OSError, subprocess.SubprocessError, AttributeError) as e:
        load.error = str(e)
        _lib = None
    return _lib


load.error = None


def check_layout_of(lib) -> None:
    """``_collide.c``'s structs against their ctypes mirrors here (``clayout``)."""
    from .clayout import check, read_table
    check(read_table(lib, "pathmod_collide_layout"),
          {"plan_t": _Plan, "ctx_t": _Ctx, "edge_t": _Edge, "edges_t": _Edges, "contacts_t": _Contacts,
           "extend_t": _Extend}, "_collide.c")


class _Plan(ctypes.Structure):
    """``plan_t`` in ``_collide.c``."""
    _fields_ = [("npair", ctypes.c_int), ("g1", ctypes.c_void_p), ("g2", ctypes.c_void_p),
                ("margin", ctypes.c_void_p), ("boxbox", ctypes.c_void_p), ("aslot", ctypes.c_void_p),
                ("wslot", ctypes.c_void_p), ("self", ctypes.c_void_p), ("nagent", ctypes.c_int), ("agent", ctypes.c_void_p),
                ("nworld", ctypes.c_int), ("world", ctypes.c_void_p)]


#: model features whose effect on mj_collision the pair loop does not reproduce: such models
#: go through mj_collision itself
_UNPLANNED_ENABLE = ("mjENBL_OVERRIDE", "mjENBL_SLEEP", "mjENBL_IPC", "mjENBL_SPECULATIVE")


class PairPlan:
    """The pairs of ``model`` that ``_collide.c``'s pair loop tests, as C arrays: agent-world
    ``pairs`` (agent geom first), then the agent's ``self_pairs`` (both geoms move: their second
    geom's box is the agent's, recomputed per state)."""

    def __init__(self, pairs: list[tuple[int, int]], model: mujoco.MjModel, margins: dict, self_pairs=()):
        t = model.geom_type
        g1, g2 = [], []
        self_pairs = list(self_pairs)
        for a, w in pairs + self_pairs:  # mj_collideGeoms' order: lower geom type first
            g1.append(a if t[a] <= t[w] else w)
            g2.append(w if t[a] <= t[w] else a)
        self.pairs = pairs
        self.self_pairs = self_pairs
        agent = sorted({a for a, _ in pairs} | {g for p in self_pairs for g in p})
        world = sorted({w for _, w in pairs})
        box = int(mujoco.mjtGeom.mjGEOM_BOX)
        self._arrays = dict(
            g1=np.array(g1, np.int32), g2=np.array(g2, np.int32),
            margin=np.array([margins[p] for p in pairs] + [0.0] * len(self_pairs), np.float64),
            boxbox=np.array([t[a] == box and t[w] == box for a, w in pairs + self_pairs], np.uint8),
            aslot=np.array([agent.index(a) for a, _ in pairs + self_pairs], np.int32),
            wslot=np.array([world.index(w) for _, w in pairs] + [agent.index(b) for _, b in self_pairs], np.int32),
            self=np.array([0] * len(pairs) + [1] * len(self_pairs), np.uint8),
            agent=np.array(agent, np.int32), world=np.array(world, np.int32))
        A = self._arrays
        self.struct = _Plan(len(pairs) + len(self_pairs),
                            *(A[k].ctypes.data for k in ("g1", "g2", "margin", "boxbox", "aslot", "wslot", "self")),
                            len(agent), A["agent"].ctypes.data, len(world), A["world"].ctypes.data)


def pair_plan(model: mujoco.MjModel, agent_geoms, self_pairs=None) -> PairPlan | None:
    """The pair loop's plan for ``model`` (agent geoms given, every other geom is the static
    world; ``self_pairs``: the agent-agent pairs tested too, margins zero as in the checker's
    collision model), or None when only ``mj_collision`` itself gives the exact answer (see
    ``_UNPLANNED_ENABLE``, flexes)."""
    from .pairs import allowed_pairs
    bits = model.opt.enableflags
    if model.nflex or any(bits & int(getattr(mujoco.mjtEnableBit, f, 0)) for f in _UNPLANNED_ENABLE):
        return None
    agent = sorted(int(g) for g in agent_geoms)
    world = sorted(set(range(model.ngeom)) - set(agent))
    pairs = sorted(allowed_pairs(model, agent, world))
    margins = {}
    explicit = {}
    for p in range(model.npair):
        key = (int(model.pair_geom1[p]), int(model.pair_geom2[p]))
        for k in (key, key[::-1]):
            explicit[k] = max(explicit.get(k, 0.0), float(model.pair_margin[p]))
    for a, w in pairs:  # a pair tested both ways (bits and <pair>) gets the larger margin
        margins[(a, w)] = max(float(max(model.geom_margin[a], model.geom_margin[w])), explicit.get((a, w), 0.0))
    return PairPlan(pairs, model, margins, self_pairs or ())


class _Ctx(ctypes.Structure):
    """``ctx_t`` in ``_collide.c``."""
    _fields_ = [("m", ctypes.c_void_p), ("ds", ctypes.c_void_p), ("nthread", ctypes.c_int),
                ("dim", ctypes.c_int), ("adr", ctypes.c_void_p), ("nbound", ctypes.c_int),
                ("lo", ctypes.c_void_p), ("hi", ctypes.c_void_p), ("plan", ctypes.c_void_p),
                ("min_per_thread", ctypes.c_int64), ("fallbacks", ctypes.c_int64)]


class _Edge(ctypes.Structure):
    """``edge_t`` in ``_collide.c``."""
    _fields_ = [("kind", ctypes.c_int), ("a", ctypes.c_void_p), ("b", ctypes.c_void_p), ("lin", ctypes.c_int),
                ("theta", ctypes.c_double), ("s", ctypes.c_double)]


class _Edges(ctypes.Structure):
    """``edges_t`` in ``_collide.c``."""
    _fields_ = [("m", ctypes.c_int64), ("kind", ctypes.c_int), ("a", ctypes.c_void_p), ("b", ctypes.c_void_p),
                ("lin", ctypes.c_void_p), ("theta", ctypes.c_void_p), ("s", ctypes.c_void_p), ("nres", ctypes.c_int),
                ("counts", ctypes.c_void_p), ("out", ctypes.c_void_p), ("next", ctypes.c_int64)]


class _Contacts(ctypes.Structure):
    """``contacts_t`` in ``_collide.c``."""
    _fields_ = [("cap", ctypes.c_int64), ("body", ctypes.c_int), ("jnt", ctypes.c_int), ("agent", ctypes.c_void_p),
                ("ncon", ctypes.c_void_p), ("depth", ctypes.c_void_p), ("normal", ctypes.c_void_p),
                ("pos", ctypes.c_void_p), ("geom", ctypes.c_void_p), ("xmat", ctypes.c_void_p),
                ("xanchor", ctypes.c_void_p)]


class _Extend(ctypes.Structure):
    """``extend_t`` in ``_collide.c``."""
    _fields_ = [("q", ctypes.c_void_p), ("parent", ctypes.c_void_p), ("n", ctypes.c_int64), ("cap", ctypes.c_int64),
                ("target", ctypes.c_void_p), ("range", ctypes.c_double), ("res", ctypes.c_double),
                ("min_step", ctypes.c_double), ("deadline", ctypes.c_double), ("connect", ctypes.c_int),
                ("status", ctypes.c_int), ("index", ctypes.c_int64), ("states", ctypes.c_int64),
                ("edges", ctypes.c_int64)]


class Extender:
    """RRT-Connect's ``extend`` and ``connect`` in C (``pathmod_extend``) for one joint-space
    ``CLoop``, one motion grid ``res``, one longest extension ``step`` and one shortest
    progress ``min_step``: what ``rrt_connect.RRTConnect`` does with a ``search_checks.Coarse``
    policy, bit for bit, without the Python per extension (about 15 us of each 20 on arm_shelf).
    ``run`` works on a ``rrt_connect.Tree``'s arrays (their addresses ``tree.addr``); the caller
    counts the checks."""

    #: ``run``'s answers besides the three statuses: the tree is full, or the step is the Python's
    FULL, PYTHON = 3, 4

    def __init__(self, loop: "CLoop", res: float, step: float, min_step: float):
        self._fn, self._ctx_p = loop._extend_fn, loop._ctx_p
        self._target = np.zeros(loop.dim)
        self._x = _Extend(None, None, 0, 0, self._target.ctypes.data, float(step), float(res), float(min_step),
                          math.inf, 0, 0, 0, 0, 0)
        self._x_p = ctypes.addressof(self._x)

    def run(self, tree, target, connect: bool, deadline: float):
        """From ``tree`` (``q``: rows, ``n`` of them in use; ``parent``: int64; ``addr``: their
        addresses) toward ``target``: one extension, or with ``connect`` extensions while they
        advance and ``time.monotonic()`` is at most ``deadline``. Returns (status, index, n,
        states, edges): ``FULL`` when every row is in use (grow the arrays, call again), ``PYTHON``
        for a step the Python must take (nothing changed in that step)."""
        x = self._x
        x.q, x.parent = tree.addr
        self._target[:] = target
        if math.isfinite(deadline):  # into the C side's clock: a service worker's time.monotonic
            # leaves out the seconds it was held stopped (services/workers.py), CLOCK_MONOTONIC does not
            deadline += time.clock_gettime(time.CLOCK_MONOTONIC) - time.monotonic()
        x.n, x.cap, x.connect, x.deadline, x.states, x.edges = tree.n, len(tree.q), connect, deadline, 0, 0
        r = self._fn(self._ctx_p, self._x_p)
        if r == -1:
            raise MemoryError("the C loop could not allocate its scratch buffers")
        if r < 0:
            raise ValueError(f"no C extension for this space (error {r})")
        return x.status, x.index, x.n, x.states, x.edges


class CLoop:
    """Validity of many configurations of one model in C, on ``nthread`` threads: in bounds
    (the first ``len(low)`` coordinates within ``low``..``high``) and collision-free, through
    ``plan`` (a ``PairPlan``) when given, else ``mj_collision``. ``kind`` is the space's
    (``"se3"`` or ``"joints"``): how ``edge_first_invalid`` interpolates.

    Holds one ``MjData`` per thread; like every checker, not for use from several Python threads.
    """

    #: below this many configurations per thread, starting a thread costs more than it saves:
    #: besides its start, a call waits for its slowest thread, and on a busy machine (every
    #: benchmark here) that one may wait for a core. At 256 the arms' 1,000-state path checks
    #: ran on two threads; at 2048 (interleaved repairs, seeds 0-9 x 4, load 5-6), wall medians
    #: pusher_table 31.2 -> 27.5 ms, arm_shelf 17.1 -> 14.9, jaco_shelf 50.0 -> 40.9, CPU 2-8% less
    min_per_thread = 2048
    #: batches up to this size are copied into a buffer of the loop's own (cheaper than asking
    #: numpy for the address of every small array)
    small = 64
    #: the same for an edge's fractions
    small_t = 256

    def __init__(self, model: mujoco.MjModel, adr, nthread: int, plan: PairPlan | None = None,
                 low=(), high=(), kind: str = "joints"):
        lib = load()
        if lib is None:
            raise OSError(f"C loop unavailable: {load.error}")
        self._all_fn, self._first_fn = lib.pathmod_check_all, lib.pathmod_first_invalid
        self._edge_fn, self._states_fn = lib.pathmod_check_edge, lib.pathmod_edge_states
        self._edges_fn = lib.pathmod_check_edges
        self._contacts_fn = lib.pathmod_contacts
        self._collect_fn = lib.pathmod_collect
        self._rigid_fn = lib.pathmod_rigid_steps
        self._extend_fn = lib.pathmod_extend
        self.model = model
        self.nthread = max(1, int(nthread))
        self._datas = [mujoco.MjData(model) for _ in range(self.nthread)]
        self._ptrs = (ctypes.c_void_p * self.nthread)(*[d._address for d in self._datas])
        self._adr = np.ascontiguousarray(adr, dtype=np.int32)
        self.dim = len(self._adr)
        self._lo = np.ascontiguousarray(low, dtype=np.float64)
        self._hi = np.ascontiguousarray(high, dtype=np.float64)
        if self._lo.shape != self._hi.shape or len(self._lo) > self.dim:
            raise ValueError("bounds must be two equal-length sequences of at most dim values")
        self.plan = plan
        #: "pairs" or "mj_collision": which collision test answers
        self.mode = "pairs" if plan is not None else "mj_collision"
        self._ctx = _Ctx(model._address, ctypes.addressof(self._ptrs), self.nthread, self.dim,
                         self._adr.ctypes.data, len(self._lo), self._lo.ctypes.data, self._hi.ctypes.data,
                         ctypes.addressof(plan.struct) if plan is not None else None, self.min_per_thread, 0)
        self._ctx_p = ctypes.addressof(self._ctx)
        self._qbuf = np.zeros((self.small, self.dim))
        self._qbuf_p = self._qbuf.ctypes.data
        self._obuf = np.zeros(self.small, dtype=np.uint8)
        self._obuf_p = self._obuf.ctypes.data
        self._tbuf = np.zeros(self.small_t)
        self._tbuf_p = self._tbuf.ctypes.data
        self.kind = kind
        if kind not in ("se3", "joints"):
            raise ValueError(f"no C interpolation for a {kind!r} space")
        self._ab = np.zeros((2, self.dim))
        self._qa, self._qb = self._ab[0, 3:], self._ab[1, 3:]
        self._edge = _Edge(int(kind == "se3"), self._ab[0].ctypes.data, self._ab[1].ctypes.data, 0, 0.0, 0.0)
        self._edge_p = ctypes.addressof(self._edge)

    @property
    def fallbacks(self) -> int:
        """States the pair loop handed to ``mj_collision`` (box-box contacts near a box's face)."""
        return int(self._ctx.fallbacks)

    def _rows(self, qs: np.ndarray) -> tuple[int, int, object]:
        """(address, count, keep-alive) of ``qs`` as C-contiguous float64 rows of ``dim``."""
        n = len(qs)
        if qs.ndim != 2 or qs.shape[1] != self.dim:
            raise ValueError(f"expected configurations of dimension {self.dim}, got shape {qs.shape}")
        if n <= self.small:
            self._qbuf[:n] = qs
            return self._qbuf_p, n, None
        qs = np.ascontiguousarray(qs, dtype=np.float64)
        return qs.ctypes.data, n, qs

    def valid(self, qs: np.ndarray) -> np.ndarray:
        """Per configuration: in bounds and collision-free (a new bool array)."""
        p, n, keep = self._rows(qs)
        if n <= self.small:
            if self._all_fn(self._ctx_p, p, n, self._obuf_p) < 0:
                raise MemoryError("the C loop could not allocate its scratch buffers")
            return self._obuf[:n].astype(bool)
        out = np.empty(n, dtype=np.uint8)
        if self._all_fn(self._ctx_p, p, n, out.ctypes.data) < 0:
            raise MemoryError("the C loop could not allocate its scratch buffers")
        return out.view(bool)

    def one(self, q: np.ndarray) -> bool:
        """One configuration (a float64 vector of ``dim``): in bounds and collision-free."""
        self._qbuf[0] = q
        return self._first_fn(self._ctx_p, self._qbuf_p, 1) == 1

    def first_invalid(self, qs: np.ndarray) -> int:
        """Index of the first configuration that is out of bounds or collides, else ``len(qs)``;
        checks in order and stops there (threads take interleaved blocks)."""
        p, n, keep = self._rows(qs)
        k = int(self._first_fn(self._ctx_p, p, n)) if n else 0
        if k < 0:
            raise MemoryError("the C loop could not allocate its scratch buffers")
        return k

    def edge_first_invalid(self, a: np.ndarray, b: np.ndarray, ts: np.ndarray) -> int:
        """``first_invalid`` of the states of a -> b (float64 vectors of ``dim``) at fractions
        ``ts``, interpolated in C as the space does it in numpy (``space.interpolate``, bit for
        bit: docs/validity.md), without materialising them."""
        n = len(ts)
        if not n:
            return 0
        if n <= self.small_t:
            self._tbuf[:n] = ts
            tp = self._tbuf_p
        else:
            ts = np.ascontiguousarray(ts, dtype=np.float64)
            tp = ts.ctypes.data
        self._set_edge(a, b)
        k = self._edge_fn(self._ctx_p, self._edge_p, tp, n)
        if k == -2:
            raise ValueError("zero quaternion")
        return k

    def edges_valid(self, a: np.ndarray, b: np.ndarray, counts: np.ndarray | None,
                    params=None) -> tuple[np.ndarray, int]:
        """Per edge a[i] -> b[i] (rows of ``dim``): every interior state ``k / n`` (k = 1 .. n - 1)
        valid, for each part count ``n`` in row i of ``counts`` (edges x resolutions), the states
        interpolated in C exactly as ``space.interpolate_pairs`` does; and the states checked
        (each edge's up to its first invalid one). ``params``: ``se3_params(a, b, ...)``, which
        also gives the counts (``counts`` None then)."""
        m = len(a)
        out = np.ones(m, dtype=np.uint8)
        if not m:
            return out.view(bool), 0
        a, b, lin, theta, sine, *got = params if params is not None else self._pair_params(a, b)
        counts = np.ascontiguousarray(got[0] if params is not None else counts, dtype=np.int64).reshape(m, -1)
        addr = [None if x is None else x.ctypes.data for x in (lin, theta, sine)]
        E = _Edges(m, int(self.kind == "se3"), a.ctypes.data, b.ctypes.data, *addr, counts.shape[1],
                   counts.ctypes.data, out.ctypes.data, 0)
        checked = int(self._edges_fn(self._ctx_p, ctypes.addressof(E), int((counts - 1).clip(0).sum())))
        if checked == -2:
            raise ValueError("zero quaternion")
        return out.view(bool), checked

    def contacts(self, qs: np.ndarray, agent: np.ndarray, body: int = -1, joint: int = -1, room: int = 16) -> tuple:
        """``mj_kinematics`` + ``mj_collision`` at each of ``qs`` (rows of ``dim``), in C, and the
        contacts as ``MujocoChecker.contacts`` reports them, packed state after state in MuJoCo's
        order: (ncon per state, depth, separating normal, pos, agent geom; ``agent``: a flag per
        geom, nonzero for the agent's), then the pose of ``body`` (xmat, 9 per state) and the
        anchor of ``joint`` (3) when asked for (>= 0). These are mj_collision's contacts, all of
        them (the pair loop stops at the first); ``room``: contacts per state the first buffer
        holds. New arrays."""
        qs = np.ascontiguousarray(qs, dtype=np.float64)
        if qs.ndim != 2 or qs.shape[1] != self.dim:
            raise ValueError(f"expected configurations of dimension {self.dim}, got shape {qs.shape}")
        agent = np.ascontiguousarray(agent, dtype=np.uint8)
        if agent.shape != (self.model.ngeom,):
            raise ValueError(f"expected a flag per geom ({self.model.ngeom}), got shape {agent.shape}")
        n, cap = len(qs), max(1, room * len(qs))
        ncon, xmat, xanchor = np.zeros(n, np.int32), np.empty((n, 9)), np.empty((n, 3))
        while True:
            depth, normal, pos, geom = np.empty(cap), np.empty((cap, 3)), np.empty((cap, 3)), np.empty(cap, np.int32)
            C = _Contacts(cap, body, joint, *(x.ctypes.data for x in (agent, ncon, depth, normal, pos, geom, xmat, xanchor)))
            total = int(self._contacts_fn(self._ctx_p, qs.ctypes.data, n, ctypes.addressof(C)))
            if total <= cap:
                return ncon, depth[:total], normal[:total], pos[:total], geom[:total], xmat, xanchor
            cap = total  # more than room for: once more with room for all

    def rigid_steps(self, qs: np.ndarray, agent: np.ndarray, body: int, joint: int, w: np.ndarray, margin: float,
                    max_contacts: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A rigid agent's retraction step up to the solve (``Retractor._free_steps``), in C: per
        state of ``qs``, (flag: 0 no contact, 1 solved below, 2 more than ``max_contacts``
        contacts; H, 6 x 6; g, 6) of the damped least squares ``H x = g``, equal bit for bit to
        the numpy path's (``agent``: a flag per geom; ``body``, ``joint``: the free body and its
        joint; ``w``: the dof weights)."""
        qs = np.ascontiguousarray(qs, dtype=np.float64)
        if qs.ndim != 2 or qs.shape[1] != self.dim:
            raise ValueError(f"expected configurations of dimension {self.dim}, got shape {qs.shape}")
        agent = np.ascontiguousarray(agent, dtype=np.uint8)
        w = np.ascontiguousarray(w, dtype=np.float64)
        if agent.shape != (self.model.ngeom,) or w.shape != (6,):
            raise ValueError("expected a flag per geom and 6 weights")
        n = len(qs)
        flag, H, g = np.zeros(n, np.uint8), np.zeros((n, 6, 6)), np.zeros((n, 6))
        self._rigid_fn(self._ctx_p, qs.ctypes.data, n, agent.ctypes.data, int(body), int(joint), w.ctypes.data,
                       float(margin), int(max_contacts), flag.ctypes.data, H.ctypes.data, g.ctypes.data)
        return flag, H, g

    def invalid_states(self, nodes: np.ndarray | None, a: np.ndarray, b: np.ndarray,
                       counts: np.ndarray | None, params=None) -> tuple[np.ndarray, int]:
        """The invalid ones among ``nodes`` (rows of ``dim``, or None), then among the interior
        states of the edges a[i] -> b[i] for each part count (row i of ``counts``, edges x
        resolutions), resolution by resolution, edge by edge: the states of ``motion.edge_states``
        in its order, interpolated as ``space.interpolate_pairs`` does; and how many states were
        checked (all). ``params``: as for ``edges_valid``."""
        nodes = None if nodes is None else np.ascontiguousarray(nodes, dtype=np.float64).reshape(-1, self.dim)
        n = 0 if nodes is None else len(nodes)
        m = len(a)
        keep = []
        E = None
        if m:
            a, b, lin, theta, sine, *got = params if params is not None else self._pair_params(a, b)
            counts = np.ascontiguousarray(got[0] if params is not None else counts, dtype=np.int64).reshape(m, -1)
            keep = [a, b, lin, theta, sine, counts]
            addr = [None if x is None else x.ctypes.data for x in (lin, theta, sine)]
            E = _Edges(m, int(self.kind == "se3"), a.ctypes.data, b.ctypes.data, *addr, counts.shape[1],
                       counts.ctypes.data, None, 0)
        cap = max(16, n)
        checked = ctypes.c_int64(0)
        while True:
            out = np.empty((cap, self.dim))
            k = int(self._collect_fn(self._ctx_p, None if nodes is None else nodes.ctypes.data, n,
                                     None if E is None else ctypes.addressof(E), out.ctypes.data, cap,
                                     ctypes.byref(checked)))
            if k == -2:
                raise ValueError("zero quaternion")
            if k == -1:
                raise MemoryError("C loop scratch")
            if k <= cap:
                del keep
                return out[:k], int(checked.value)
            cap = k  # more than room for: once more with room for all

    def _pair_params(self, a, b):
        """(a, b with b's quaternions on a's hemisphere, lin, theta, sin theta) per edge: the very
        operations of ``space.interpolate_pairs`` (per state there, the same values per edge)."""
        a = np.ascontiguousarray(a, dtype=np.float64)
        b = np.array(b, dtype=np.float64, order="C")  # a copy: its quaternions may be flipped
        if self.kind != "se3":
            return a, b, None, None, None
        qa, qb = a[:, 3:], b[:, 3:]
        dot = np.sum(qa * qb, axis=1)
        qb[dot < 0] *= -1
        dot = np.abs(dot)
        lin = dot > 0.9995
        theta = np.arccos(np.clip(dot, -1, 1))
        return a, b, lin.astype(np.uint8), theta, np.where(lin, 1.0, np.sin(theta))

    def se3_params(self, a, b, resolutions, weight: float):
        """``_pair_params(a, b)`` and the part counts of ``motion.part_counts`` at each of
        ``resolutions`` (edges x resolutions) for SE(3) rows, from one quaternion dot product per
        edge: ``space.distance_many``'s angle is ``2 * theta`` of the same ``arccos`` (both clip
        ``|dot|`` to 1), so the distances, hence the counts, are the same bit for bit (half the
        numpy calls of the two apart: ``Retractor.correct`` asks this for every chain it moves)."""
        a = np.ascontiguousarray(a, dtype=np.float64)
        b = np.array(b, dtype=np.float64, order="C")  # a copy: its quaternions may be flipped
        qb = b[:, 3:]
        dot = np.add.reduce(a[:, 3:] * qb, axis=1)
        d = a[:, :3] - b[:, :3]
        qb[dot < 0] *= -1
        dot = np.abs(dot)
        lin = dot > 0.9995
        theta = np.arccos(np.minimum(dot, 1.0))  # np.clip(dot, -1, 1): dot >= 0 (or NaN)
        dist = np.sqrt(np.add.reduce(d * d, axis=1)) + weight * (2.0 * theta)
        counts = np.empty((len(a), len(resolutions)), dtype=np.int64)
        for j, r in enumerate(resolutions):  # motion.part_counts
            counts[:, j] = np.maximum(1.0, np.ceil(dist / r - 1e-9))
        return a, b, lin.astype(np.uint8), theta, np.where(lin, 1.0, np.sin(theta)), counts

    def edges_states(self, a: np.ndarray, b: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """The states ``edges_valid`` checks, edge by edge, each resolution's in turn (for tests:
        they equal ``motion.edge_states``'s, which go through ``space.interpolate_pairs``)."""
        a, b, lin, theta, sine = self._pair_params(a, b)
        counts = np.asarray(counts, dtype=np.int64).reshape(len(a), -1)
        parts = []
        for i in range(len(a)):
            self._ab[0], self._ab[1] = a[i], b[i]
            if lin is not None:
                self._edge.lin, self._edge.theta, self._edge.s = int(lin[i]), float(theta[i]), float(sine[i])
            for n in counts[i]:
                ts = np.arange(1, n) / n
                out = np.empty((len(ts), self.dim))
                if self._states_fn(self._ctx_p, self._edge_p, ts.ctypes.data, len(ts), out.ctypes.data) == -2:
                    raise ValueError("zero quaternion")
                parts.append(out)
        return np.concatenate(parts) if parts else np.zeros((0, self.dim))

    def edge_states(self, a: np.ndarray, b: np.ndarray, ts: np.ndarray) -> np.ndarray:
        """The states ``edge_first_invalid`` checks (for tests: they equal ``space.interpolate``)."""
        ts = np.ascontiguousarray(ts, dtype=np.float64).reshape(-1)
        self._set_edge(a, b)
        out = np.empty((len(ts), self.dim))
        if self._states_fn(self._ctx_p, self._edge_p, ts.ctypes.data, len(ts), out.ctypes.data) == -2:
            raise ValueError("zero quaternion")
        return out

    def _set_edge(self, a: np.ndarray, b: np.ndarray) -> None:
        self._ab[0] = a
        self._ab[1] = b
        if self.kind == "se3":  # the very operations of space.slerp, on the same values
            dot = float(np.dot(self._qa, self._qb))
            if dot < 0.0:
                self._qb *= -1.0
                dot = -dot
            e = self._edge
            e.lin = lin = dot > 0.9995
            if not lin:
                theta = np.arccos(dot)
                e.theta, e.s = float(theta), math.sin(theta)  # libm's sin is numpy's (docs/validity.md)
