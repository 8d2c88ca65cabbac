"""Agent-world signed distance with MuJoCo: the smallest ``mj_geomDistance`` over the agent-world
geom pairs ``mj_collision`` tests (``pairs.allowed_pairs``). ``MujocoChecker.distance`` (in C,
``_distance.c``, on the checker's collision model) and ``quality.Clearance`` (in Python, on the
scene's model) both measure through ``AgentWorldDistance``.

What ``mj_geomDistance`` gives, by pair (MuJoCo 4.0.1, ``mjCOLLISIONFUNC``; docs/validity.md,
"MuJoCo distance"), and what a certificate may rest on:

- GJK pairs (the general convex collider and box-box: every pair with an ellipsoid, cylinder,
  box or mesh, except sphere-box and sphere-cylinder): nativeccd's GJK, accurate to
  ``opt.ccd_tolerance``, which is subtracted (``slack``) so the value stays a lower bound (GJK's
  iterates approach the distance from above). With ``nativeccd`` disabled MuJoCo falls back to
  its legacy path, whose distances it calls inaccurate: doubtful.
- Primitive pairs with a plane or a sphere, capsule-capsule: the analytic colliders run with
  ``distmax`` as margin: exact.
- Capsule-box: doubtful (MuJoCo 4.0.1's capsule-box collider misses a capsule piercing a thin box,
  with a positive distance; the checker's collision model splits capsules into a cylinder and two
  spheres for that reason, so only capsules named in an explicit ``<pair>`` meet it).
- Height fields and SDFs: doubtful (approximate colliders; never measured here).
- Pairs with no collider at all (plane-plane, plane-height field, ...): ``mj_collision`` never
  makes a contact for them either, so they are left out (no contact, nothing to measure).
- Meshes are measured as their convex hulls, as ``mj_collision`` collides them. The hull contains
  every vertex, so the hull distance is a lower bound of the distance to the mesh itself: the
  MuJoCo checker's answer exactly, and conservative for the triangles FCL sees. The one way out is
  ``maxhullvert``, which makes MuJoCo's hull a subset of the vertices' hull: still what the
  checker collides, no longer a bound for the triangles.

Self pairs (``self_pairs``: both geoms on the agent) count at half their distance: two agent
points move apart at most twice the lever per unit of space distance (each moves at most the
lever), so half the self distance frees as much of an edge, at the one lever, as the agent-world
distance does. The value is then a clearance per unit of lever, what the sweep certificate needs.

Every value is capped at ``distmax`` (``mj_geomDistance`` returns ``distmax`` when nothing is
closer): a capped value is only a lower bound, which is all a certificate uses.
"""

from __future__ import annotations

import ctypes
import os
import subprocess

import mujoco
import numpy as np

from .pairs import allowed_pairs

G = mujoco.mjtGeom
_GJK_FREE = {(int(G.mjGEOM_SPHERE), int(G.mjGEOM_BOX)), (int(G.mjGEOM_SPHERE), int(G.mjGEOM_CYLINDER))}
_CONVEX = {int(G.mjGEOM_ELLIPSOID), int(G.mjGEOM_CYLINDER), int(G.mjGEOM_BOX), int(G.mjGEOM_MESH)}
_NO_COLLIDER = {int(G.mjGEOM_PLANE), int(G.mjGEOM_HFIELD)}  # two of these: no collision function


def doubt(m: mujoco.MjModel, g1: int, g2: int) -> str | None:
    """Why ``mj_geomDistance(g1, g2)`` is no lower bound to rely on (module docstring), or None."""
    t1, t2 = sorted((int(m.geom_type[g1]), int(m.geom_type[g2])))
    name = f"{G(t1).name[7:].lower()}-{G(t2).name[7:].lower()}"
    if t1 in (int(G.mjGEOM_HFIELD), int(G.mjGEOM_SDF)) or t2 in (int(G.mjGEOM_HFIELD), int(G.mjGEOM_SDF)):
        return f"{name}: MuJoCo's distance for height fields and SDFs is approximate"
    if (t1, t2) == (int(G.mjGEOM_CAPSULE), int(G.mjGEOM_BOX)):
        return f"{name}: MuJoCo's capsule-box collider misses a capsule piercing a box"
    gjk = t2 in _CONVEX and (t1, t2) not in _GJK_FREE and t1 != int(G.mjGEOM_PLANE)
    if gjk and m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD):
        return f"{name}: nativeccd is disabled, and MuJoCo's legacy distances are inaccurate"
    return None


class AgentWorldDistance:
    """The pairs to measure for ``agent_geoms`` of ``model`` (every other geom is the static world)
    and the measure itself. ``doubtful``: (agent geom, world geom, why) for pairs whose distance is
    measured but no bound (``doubt``); a certificate needs it empty. ``slack`` (default: GJK's
    tolerance, ``opt.ccd_tolerance``) is taken off every measured distance: 0 for a report."""

    def __init__(self, model: mujoco.MjModel, agent_geoms, distmax: float, slack: float | None = None,
                 self_pairs=None):
        m = self.model = model
        agent = sorted(int(g) for g in agent_geoms)
        aset = set(agent)
        pairs = sorted(allowed_pairs(m, agent, [g for g in range(m.ngeom) if g not in aset]))
        t = m.geom_type
        keep = lambda a, w: not (int(t[a]) in _NO_COLLIDER and int(t[w]) in _NO_COLLIDER)
        self.pairs = [(a, w) for a, w in pairs if keep(a, w)]
        #: per pair, the factor its distance counts with (1; a self pair's 0.5: module docstring)
        self.scales = [1.0] * len(self.pairs)
        for a, b in self_pairs or ():
            if keep(a, b):
                self.pairs.append((a, b))
                self.scales.append(0.5)
        self.doubtful = [(a, w, why) for a, w in self.pairs if (why := doubt(m, a, w))]
        self.distmax = float(distmax)
        self.slack = float(m.opt.ccd_tolerance if slack is None else slack)

    @property
    def doubt(self) -> str | None:
        """The first doubtful pair, in words (None: every pair's distance is a lower bound)."""
        if not self.doubtful:
            return None
        a, w, why = self.doubtful[0]
        more = f" (and {len(self.doubtful) - 1} more pairs)" if len(self.doubtful) > 1 else ""
        return f"geoms {a} and {w}, {why}{more}"

    def at(self, d: mujoco.MjData, cap: float = np.inf) -> float:
        """The distance at ``d``'s kinematics, capped at ``distmax`` and ``cap`` (Python; the C loop
        computes the same, with rejections)."""
        best = min(self.distmax, cap)
        for (a, w), s in zip(self.pairs, self.scales):
            x = mujoco.mj_geomDistance(self.model, d, a, w, best / s, None) * s
            if x < best:
                best = x - self.slack
        return best


class _Plan(ctypes.Structure):
    """``dplan_t`` in ``_distance.c``."""
    _fields_ = [("npair", ctypes.c_int), ("agent", ctypes.c_void_p), ("world", ctypes.c_void_p),
                ("scale", ctypes.c_void_p), ("dim", ctypes.c_int), ("adr", ctypes.c_void_p),
                ("distmax", ctypes.c_double), ("slack", ctypes.c_double)]


_SRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_distance.c")
_fn = None


def _load():
    global _fn
    if _fn is None:
        from .cloop import _build
        from .clayout import check, read_table
        lib = ctypes.CDLL(_build(_SRC, "pathmod_distance"))
        check(read_table(lib, "pathmod_distance_layout"), {"dplan_t": _Plan}, "_distance.c")
        fn = lib.pathmod_distances
        fn.restype = ctypes.c_int64
        fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p]
        _fn = fn
    return _fn


class CDistances:
    """``AgentWorldDistance`` of many configurations in one C call (``_distance.c``): one MjData
    of its own; not thread safe. Raises OSError when the C code cannot be built."""

    def __init__(self, dist: AgentWorldDistance, adr):
        try:
            self._fn = _load()
        except (OSError, subprocess.SubprocessError) as e:
            raise OSError(f"the distance loop could not be built: {e}") from None
        self.m = dist.model
        self.d = mujoco.MjData(self.m)
        self._a = {"agent": np.array([a for a, _ in dist.pairs], np.int32),
                   "world": np.array([w for _, w in dist.pairs], np.int32),
                   "scale": np.array(dist.scales, np.float64),
                   "adr": np.ascontiguousarray(adr, dtype=np.int32)}
        self.dim = len(self._a["adr"])
        self._plan = _Plan(len(dist.pairs), self._a["agent"].ctypes.data, self._a["world"].ctypes.data,
                           self._a["scale"].ctypes.data, self.dim,
                           self._a["adr"].ctypes.data, dist.distmax, dist.slack)
        self.measured = 0  # pairs measured so far (the rest were rejected by their bounds)

    def __call__(self, qs: np.ndarray, cap=None) -> np.ndarray:
        qs = np.ascontiguousarray(qs, dtype=np.float64).reshape(-1, self.dim)
        out = np.empty(len(qs))
        if cap is not None:
            cap = np.ascontiguousarray(np.broadcast_to(np.asarray(cap, np.float64), (len(qs),)))
        self.measured += int(self._fn(self.m._address, self.d._address, ctypes.addressof(self._plan),
                                      qs.ctypes.data, len(qs), None if cap is None else cap.ctypes.data,
                                      out.ctypes.data))
        return out
