"""The paper's table columns for any path in a scene.

Length, nodes, colliding nodes, invalid edges, connected components (maximal runs of
collision-free nodes joined by valid edges; colliding nodes belong to none), and whether the path connects the
query's start to its goal (ends on them, within ``tol``, and every node and edge valid).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .path import Path


@dataclass(frozen=True)
class PathMetrics:
    length: float
    nodes: int
    colliding_nodes: int
    invalid_edges: int
    components: int
    connects: bool

    def as_dict(self) -> dict:
        return asdict(self)


def evaluate(path: Path, checker, start=None, goal=None, resolution: float | None = None,
             tol: float = 1e-6) -> PathMetrics:
    q = path.states
    n = len(q)
    if n == 0:
        return PathMetrics(0.0, 0, 0, 0, 0, False)
    nodes_ok = checker.valid_batch(q)
    edges_ok = checker.edges_valid(q, resolution, nodes=nodes_ok)
    # runs of collision-free nodes joined by valid edges; colliding nodes belong to none.
    # A run starts at every valid node whose incoming edge is invalid (an edge touching a
    # colliding node is invalid, so this covers runs after colliding nodes too).
    breaks = np.count_nonzero(nodes_ok[1:] & ~edges_ok)
    components = int(nodes_ok[0]) + int(breaks)
    ends_ok = True
    sp = path.space
    if start is not None:
        ends_ok &= sp.distance(q[0], start) <= tol
    if goal is not None:
        ends_ok &= sp.distance(q[-1], goal) <= tol
    connects = bool(ends_ok and nodes_ok.all() and edges_ok.all())
    return PathMetrics(path.length(), n, int(np.count_nonzero(~nodes_ok)), int(np.count_nonzero(~edges_ok)),
                       components, connects)
