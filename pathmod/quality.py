"""Path quality measures beyond the paper's columns: smoothness and clearance.

- ``smoothness(path)``: OMPL's ``PathGeometric::smoothness`` (Bhattacharyya's definition): for
  each three consecutive nodes a, b, c with edge lengths ab, bc and chord ac, the turning angle
  ``pi - acos((ab^2 + bc^2 - ac^2) / (2 ab bc))`` gives a curvature ``k = 2 angle / (ab + bc)``;
  the smoothness is the sum of ``k^2`` (0 for a straight path, lower is smoother).
- ``clearance(scene, path)``: the smallest distance between the agent and the world over the
  path's nodes (OMPL's ``PathGeometric::clearance`` takes the minimum over states too), from
  MuJoCo's ``mj_geomDistance`` over the agent-world geom pairs the checkers test
  (``validity.distance.AgentWorldDistance``, on the scene's own model), capped at ``distmax``;
  also the mean over nodes. Negative means penetration.
"""

from __future__ import annotations

import math
import time

import mujoco
import numpy as np

from .path import Path


def smoothness(path: Path) -> float:
    q = path.states
    if len(q) < 3:
        return 0.0
    sp = path.space
    ab = sp.distance_many(q[:-2], q[1:-1])
    bc = sp.distance_many(q[1:-1], q[2:])
    ac = sp.distance_many(q[:-2], q[2:])
    s = 0.0
    for a, b, c in zip(ab, bc, ac):
        if a > 1e-12 and b > 1e-12:
            v = (a * a + b * b - c * c) / (2.0 * a * b)
            if -1.0 < v < 1.0:
                angle = math.pi - math.acos(v)
                k = 2.0 * angle / (a + b)
                s += k * k
    return float(s)


class Clearance:
    """Distances between the agent and the world for one scene (holds an MjData: one per thread).

    The checker in use measures them when it can (``supports_distance``: MuJoCo's, the same
    pairs on its collision model, in C; FCL's on the triangles, 0 in contact, never negative):
    the figures then mean what its verdict means, and cost what its checks cost (issue 18: the
    figures always took FCL, 30 s on an arm checked in 0.15 s). Without ``checker``, the scene's
    default checker if it measures distance; the loop here is for the others. ``stop``
    (``time.monotonic()``): past it, ``of`` measures no more (the repair's time budget)."""

    #: states measured per call between two looks at ``stop``
    CHUNK = 64

    def __init__(self, scene, distmax: float | None = None, checker=None, stop: float | None = None):
        from .validity import checker_class
        from .validity.distance import AgentWorldDistance
        self.exact, self.stop = None, stop
        if checker is not None and getattr(checker, "supports_distance", False):
            self.exact = checker
        elif checker is None and checker_class(scene.default_checker).supports_distance:
            self.exact = scene.checker()
        m = scene.model
        self.m, self.d, self.scene = m, mujoco.MjData(m), scene
        lo, hi = scene.world_aabb()
        self.distmax = float(distmax if distmax is not None else np.linalg.norm(hi - lo))
        self.measure = AgentWorldDistance(m, scene.agent_geoms, self.distmax, slack=0.0)

    def at(self, q) -> float:
        if self.exact is not None:
            return self.exact.distance(np.asarray(q, float))
        self.d.qpos[:] = self.scene.full_qpos(np.asarray(q, float))
        mujoco.mj_kinematics(self.m, self.d)
        return self.measure.at(self.d)

    def of(self, path: Path) -> dict:
        """Min and mean over the nodes; None for both (and ``note``) when ``stop`` passes first."""
        if len(path) == 0:
            return {"min": None, "mean": None}
        out = []
        for s in range(0, len(path), self.CHUNK):
            if self.stop is not None and time.monotonic() > self.stop:
                return {"min": None, "mean": None, "note": "not measured: the time budget ran out"}
            qs = path.states[s:s + self.CHUNK]
            out.append(self.exact.distances(qs) if self.exact is not None else [self.at(q) for q in qs])
        c = np.concatenate(out)
        return {"min": float(c.min()), "mean": float(c.mean())}


def quality(scene, path: Path, clearance: Clearance | None = None) -> dict:
    """Length, nodes, smoothness and clearance (min and mean over nodes) of ``path``."""
    out = {"length": path.length(), "nodes": len(path), "smoothness": smoothness(path)}
    try:
        c = (clearance or Clearance(scene)).of(path)
    except Exception:  # a scene without MuJoCo geometry (e.g. mesh-only): no clearance
        c = {"min": None, "mean": None}
    out["clearance_min"], out["clearance_mean"] = c["min"], c["mean"]
    if "note" in c:
        out["clearance_note"] = c["note"]
    return out
