"""The paper's table columns for any path in a scene.

Length, nodes, colliding nodes, invalid edges, connected components (maximal runs of
collision-free nodes joined by valid edges; colliding nodes belong to none), and whether the path connects the
query's start to its goal (ends on them, within ``end_tolerance``, and every node and edge valid).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .path import Path
from .search_checks import pairs_valid


@dataclass(frozen=True)
class PathMetrics:
    """The paper's columns; the last four are None when not measured (a repair's time budget
    ran out during the input's checks: ``repair.unmeasured``)."""
    length: float
    nodes: int
    colliding_nodes: int | None
    invalid_edges: int | None
    components: int | None
    connects: bool | None

    def as_dict(self) -> dict:
        return asdict(self)


def end_tolerance(space, resolution: float) -> float:
    """How near the query's start (goal) a path's first (last) node must be to count as on it:
    one resolution step, the distance below which the checker cannot tell two states apart (a
    motion that short has no interior state to check), and never below 1e-12 of the extent.
    ``join_query`` makes such ends exact with a checked motion."""
    return max(float(resolution), 1e-12 * space.extent)


def known_edges_valid(checker, q: np.ndarray, nodes_ok: np.ndarray, known, resolution=None) -> np.ndarray:
    """Per edge of ``q``: valid at ``resolution`` (default the checker's), checking only the
    edges ``known`` does not mark as found valid before (``evaluate``)."""
    if known is None:
        return checker.edges_valid(q, resolution, nodes=nodes_ok)
    ok = nodes_ok[:-1] & nodes_ok[1:]
    todo = np.flatnonzero(ok & ~np.asarray(known, bool))
    if len(todo):
        ok[todo] = pairs_valid(checker, q[todo], q[todo + 1], (resolution or checker.resolution,), ends_valid=True)
    return ok


def join_query(path: Path, start, goal, tol: float) -> Path:
    """``path`` with the query's exact start (goal) added before (after) an end that lies within
    ``tol`` of it but not on it; the new edge is an ordinary edge, checked as any other."""
    q, sp = path.states, path.space
    if len(q) == 0:
        return path
    head = [np.asarray(start, float)[None]] if start is not None and 0 < sp.distance(q[0], start) <= tol else []
    tail = [np.asarray(goal, float)[None]] if goal is not None and 0 < sp.distance(q[-1], goal) <= tol else []
    if not head and not tail:
        return path
    return Path(np.concatenate(head + [q] + tail), sp, dict(path.metadata))


def evaluate(path: Path, checker, start=None, goal=None, resolution: float | None = None,
             tol: float | None = None, known: np.ndarray | None = None, keep: dict | None = None,
             known_nodes: np.ndarray | None = None) -> PathMetrics:
    """The paper's columns for ``path``; ``tol`` for its ends (default ``end_tolerance``).
    ``known``: per edge, True where that very motion (same nodes, bit for bit) was found valid
    at this resolution earlier in the same repair; those edges are not checked again. ``keep``:
    a dict that receives the per-node and per-edge answers (``nodes``, ``edges``) and the
    ``resolution`` they are for, for a caller that checks the same path again (``repair``).
    ``known_nodes``: per node, True where it was found valid earlier (not checked again)."""
    q = path.states
    n = len(q)
    if n == 0:
        return PathMetrics(0.0, 0, 0, 0, 0, False)
    if known_nodes is None or not np.any(known_nodes):
        nodes_ok = checker.valid_batch(q)
    else:
        nodes_ok = np.ones(n, bool)
        todo = np.flatnonzero(~np.asarray(known_nodes, bool))
        if len(todo):
            nodes_ok[todo] = checker.valid_batch(q[todo])
    edges_ok = known_edges_valid(checker, q, nodes_ok, known, resolution)
    if keep is not None:
        keep.update(states=q, nodes=nodes_ok.copy(), edges=edges_ok.copy(), resolution=resolution or checker.resolution)
    # runs of collision-free nodes joined by valid edges; colliding nodes belong to none.
    # A run starts at every valid node whose incoming edge is invalid (an edge touching a
    # colliding node is invalid, so this covers runs after colliding nodes too).
    breaks = np.count_nonzero(nodes_ok[1:] & ~edges_ok)
    components = int(nodes_ok[0]) + int(breaks)
    ends_ok = True
    sp = path.space
    tol = end_tolerance(sp, checker.resolution) if tol is None else tol
    for end, query in ((q[0], start), (q[-1], goal)):
        if query is not None:
            d = sp.distance(end, query)
            # an end near the query is joined to it by a motion shorter than one step: its two
            # ends are all there is to check
            ends_ok &= d <= tol and (d == 0 or bool(checker.is_valid(np.asarray(query, float))))
    connects = bool(ends_ok and nodes_ok.all() and edges_ok.all())
    return PathMetrics(path.length(), n, int(np.count_nonzero(~nodes_ok)), int(np.count_nonzero(~edges_ok)),
                       components, connects)
