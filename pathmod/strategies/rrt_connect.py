"""RRT-Connect's moves: two trees, "extend toward a target" and "connect (extend until blocked)".

Kuffner and LaValle, "RRT-Connect: An efficient approach to single-query path planning" (ICRA
2000). One change: an extension that hits an obstacle keeps its last valid part
(``motion_last_valid``), backed off a little, so trees creep along obstacle surfaces into narrow
passages. Edges are checked by a ``search_checks`` policy: ``Strict`` (the checker's
resolution and the strict one, ``validity.motion``) or ``Coarse`` (the checker's alone, for a
search whose solution is verified afterwards). The sampling and the use of the operator's hint are bridge's (bridge.py).
A coarse search in joint space on a checker with the C loop takes its steps in C
(``MujocoChecker.extender``): the same steps bit for bit, without the Python per extension. In
SE(3) the nearest node is found in C (``Tree.nearest``), numpy's node and distance bit for bit.
"""

from __future__ import annotations

import ctypes
import math
import time

import numpy as np

from ..validity.motion import fine_resolution
from ..search_checks import Coarse, SparseSearch, Strict

#: what ``extend`` did: blocked at once, moved part of the way, reached the target
TRAPPED, ADVANCED, REACHED = 0, 1, 2


_SE3_NEAREST = None  # the C nearest neighbour in SE(3) (``_se3_nearest``); False: not available


def _se3_nearest():
    """``_collide.c``'s ``pathmod_se3_nearest``, or None without the C loops (no compiler,
    ``PATHMOD_NO_CLOOP``): numpy's path then."""
    global _SE3_NEAREST
    if _SE3_NEAREST is None:
        from ..validity import cloop
        lib = cloop.load()
        _SE3_NEAREST = False if lib is None else lib.pathmod_se3_nearest
    return _SE3_NEAREST or None


class Tree:
    """Nodes in a growing array (vectorised nearest neighbour), each with its parent's index."""

    def __init__(self, root: np.ndarray):
        self.q = np.empty((64, len(root)))
        self.parent = np.empty(64, dtype=np.int64)
        self.q[0], self.parent[0], self.n = root, -1, 1
        self.addr = (self.q.ctypes.data, self.parent.ctypes.data)  # for the C extension (``RRTConnect``)
        # the C nearest neighbour's target and answer (``nearest``), one per tree
        self._target = np.empty(len(root))
        self._answer = (ctypes.c_double * 2)()
        self._io = (self._target.ctypes.data, ctypes.addressof(self._answer))

    def grow(self) -> None:
        """Twice the rows."""
        self.q = np.concatenate([self.q, np.empty_like(self.q)])
        self.parent = np.concatenate([self.parent, np.empty_like(self.parent)])
        self.addr = (self.q.ctypes.data, self.parent.ctypes.data)

    def add(self, q, parent: int) -> int:
        if self.n == len(self.q):
            self.grow()
        self.q[self.n], self.parent[self.n] = q, parent
        self.n += 1
        return self.n - 1

    def nearest(self, space, q) -> tuple[int, float]:
        if space.kind == "joints":  # Euclidean: the squares' argmin, one square root (the same values)
            diff = self.q[:self.n] - q
            d2 = np.add.reduce(diff * diff, axis=1)  # what np.linalg.norm sums
            i = int(np.argmin(d2))
            return i, math.sqrt(d2[i])
        c = _se3_nearest() if space.kind == "se3" else None
        if c is not None:
            # in C: the node numpy's argmin picks (or -1: not sure), its translation part and
            # |dot|; its distance from those as ``distance_many`` computes it, bit for bit (at
            # 130 nodes, 26 us a call in numpy against about 3 here)
            self._target[:] = q
            i = c(self.addr[0], self.n, self._io[0], space.rotation_weight, self._io[1])
            if i >= 0:
                s, dot = self._answer
                return i, float(s + space.rotation_weight * (2.0 * np.arccos(min(dot, 1.0))))
        d = space.distance_many(self.q[:self.n], q)
        i = int(np.argmin(d))
        return i, float(d[i])

    def branch(self, i: int) -> list[np.ndarray]:
        """Nodes from the root to ``i``."""
        out = []
        while i >= 0:
            out.append(self.q[i])
            i = int(self.parent[i])
        return out[::-1]


class RRTConnect:
    """``extend`` and ``connect`` for one checker, with the longest extension ``step`` (space
    distance units), a ``deadline`` (``time.monotonic()``) that stops ``connect``, and the
    ``motions`` policy (``search_checks.Strict`` by default)."""

    def __init__(self, checker, step: float, deadline: float, motions=None):
        self.checker, self.space = checker, checker.space
        self.motions = motions or Strict(checker)
        self.range, self.deadline = step, deadline
        self.min_step = 2 * fine_resolution(checker)  # an extension shorter than this is not progress
        # a coarse search in joint space on a checker with the C loop: extend and connect in C,
        # the same steps bit for bit (``validity.cloop.Extender``; Strict's two grids stay here)
        self._c = None
        if type(self.motions) in (Coarse, SparseSearch) and hasattr(checker, "extender"):
            res = checker.resolution if self.motions.res is None else self.motions.res
            self._c = checker.extender(res, step, self.min_step)

    def extend(self, tree: Tree, target) -> tuple[int, int]:
        """One step of ``tree`` toward ``target``: (status, index of the node it ended at)."""
        if self._c is not None:
            return self._in_c(tree, target, False)
        return self._extend(tree, target)

    def _in_c(self, tree: Tree, target, connect: bool) -> tuple[int, int]:
        """``extend`` (or ``connect``) through the C extender: growing the tree when it is full,
        counting its checks, and taking in Python a step it leaves to Python."""
        while True:
            status, i, tree.n, states, edges = self._c.run(tree, target, connect, self.deadline)
            if edges:
                stats = self.checker.stats
                stats.edges += edges
                stats.states += states  # last: under a hard stop this raises once it has passed
            if status == self._c.FULL:
                tree.grow()
                continue
            if status == self._c.PYTHON:
                status, i = self._extend(tree, target)
                if connect and status == ADVANCED and time.monotonic() <= self.deadline:
                    continue
            return status, i

    def _extend(self, tree: Tree, target) -> tuple[int, int]:
        near, d = tree.nearest(self.space, target)
        if d < 1e-12:
            return REACHED, near
        q = target if d <= self.range else self.space.interpolate(tree.q[near], target, self.range / d)
        ok, frac = self.motions.last_valid(tree.q[near], q)
        if ok:
            return (REACHED if q is target else ADVANCED), tree.add(q, near)
        if frac * min(d, self.range) < self.min_step:
            return TRAPPED, near
        # keep the valid part, backed off a little from the obstacle; the shorter edge has its
        # own discretisation, so it is checked again (``Strict``; a coarse search does not)
        q2 = self.space.normalize(self.space.interpolate(tree.q[near], q, frac * 0.9))
        if not self.motions.backed_off(tree.q[near], q2):
            return TRAPPED, near
        return ADVANCED, tree.add(q2, near)

    def connect(self, tree: Tree, target) -> tuple[int, int]:
        """Extend ``tree`` toward ``target`` until it is reached or blocked (or time is up)."""
        if self._c is not None:
            return self._in_c(tree, target, True)
        while True:
            status, i = self.extend(tree, target)
            if status != ADVANCED or time.monotonic() > self.deadline:
                return status, i


def join(ta: Tree, tb: Tree, tree: Tree, i: int, j: int) -> list:
    """The nodes from ``ta``'s root to ``tb``'s root through the meeting nodes (``i`` in ``tree``,
    ``j`` in the other), without the two roots."""
    ia, ib = (i, j) if tree is ta else (j, i)
    nodes = ta.branch(ia) + tb.branch(ib)[::-1]
    return dedupe(nodes[1:-1])


def dedupe(nodes: list) -> list:
    """``nodes`` without consecutive repeats (a meeting node is in both trees)."""
    out = []
    for q in nodes:
        if not out or np.max(np.abs(out[-1] - q)) > 1e-12:
            out.append(q)
    return out
