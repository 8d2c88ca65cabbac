"""What the repair strategies and post-processing stages share: motion checks that keep paths
valid under the strict re-check, the query anchors of a segment, and a strict node evaluator.

Why two resolutions: the path evaluator checks an edge at the checker's resolution ``r`` and the
strict re-check at ``r / 4``. The two discretisations put their states at different fractions of
the edge (``k / ceil(d / r)`` and ``j / ceil(4 d / r)``), so neither implies the other. Every edge
a strategy or stage creates is therefore checked at both (``motion_valid``): a path built only
from such edges passes ``valid`` and ``strict`` by construction, for a deterministic checker.
"""

from __future__ import annotations

import numpy as np

from ..modifier.parts import Context, NodeReport, Segment, register

#: the strict re-check's refinement (OMPL's "correct solution strict" uses 4)
STRICT_FACTOR = 4.0


def fine_resolution(checker) -> float:
    return checker.resolution / STRICT_FACTOR


def _grid(checker, a, b) -> np.ndarray:
    """Fractions of a -> b (0 excluded, 1 included) that the checker's resolution and the strict
    one would check: the union of both discretisations."""
    n, m = checker.segments(a, b), checker.segments(a, b, fine_resolution(checker))
    return np.union1d(np.arange(1, n + 1) / n, np.arange(1, m + 1) / m)


def motion_valid(checker, a, b) -> bool:
    """Edge a -> b (``b`` included, ``a`` assumed valid) valid at the checker's resolution and at
    the strict one. Coarse to fine (every 64th state, 16th, 4th, all) in one ``valid_batch`` per
    level, so a blocked edge is usually rejected after a few states and a free one costs at
    most four calls."""
    ts = _grid(checker, a, b)
    checker.stats.edges += 1
    idx = np.arange(len(ts))
    done = np.zeros(len(ts), bool)
    for stride in (64, 16, 4, 1):
        level = idx[(idx % stride == 0) & ~done] if stride > 1 else idx[~done]
        if len(level) == 0:
            continue
        if not checker.valid_batch(checker.space.interpolate(a, b, ts[level])).all():
            return False
        done[level] = True
    return True


def motion_last_valid(checker, a, b) -> tuple[bool, float]:
    """As ``motion_valid``, walking from ``a`` (chunks of 16, 64, ...): (whole edge valid, the
    last valid fraction). OMPL's ``checkMotion(s1, s2, lastValid)``."""
    ts = _grid(checker, a, b)
    checker.stats.edges += 1
    s, size = 0, 16
    while s < len(ts):
        part = ts[s:s + size]
        ok = checker.valid_batch(checker.space.interpolate(a, b, part))
        if not ok.all():
            k = s + int(np.argmin(ok))
            return False, float(ts[k - 1]) if k > 0 else 0.0
        s += size
        size *= 4
    return True, 1.0


def chain_valid(checker, nodes: np.ndarray) -> bool:
    """Every node and every edge of a short chain valid at both resolutions: nodes first (one
    batch), then all edges' states in one batch."""
    nodes = np.asarray(nodes, float)
    if not checker.valid_batch(nodes).all():
        return False
    parts = [checker.space.interpolate(a, b, _grid(checker, a, b)[:-1]) for a, b in zip(nodes[:-1], nodes[1:])]
    parts = [x for x in parts if len(x)]
    checker.stats.edges += len(nodes) - 1
    return not parts or bool(checker.valid_batch(np.vstack(parts)).all())


def path_motions_valid(checker, states: np.ndarray) -> np.ndarray:
    """Per edge of ``states``: valid at both resolutions (nodes included), batched."""
    if len(states) < 2:
        return np.zeros(0, bool)
    return checker.edges_valid(states) & checker.edges_valid(states, fine_resolution(checker))


@register("node_evaluator", "collision-and-strict-edges")
def collision_and_strict_edges(states: np.ndarray, ctx: Context) -> NodeReport:
    """Nodes by collision; an edge is valid only if it is at the checker's resolution and at the
    strict one, so the repaired path also passes the strict re-check."""
    if len(states) == 0:
        return NodeReport(np.zeros(0, bool), np.zeros(0, bool))
    return NodeReport(ctx.checker.valid_batch(states), path_motions_valid(ctx.checker, states))


def anchors(segment: Segment, ctx: Context) -> tuple[np.ndarray | None, np.ndarray | None, list[np.ndarray], list[np.ndarray]]:
    """The valid configurations a replacement must join, and nodes it must start/end with.

    Normally the bounding valid nodes (``before``/``after``). At the path's ends (first or last
    node invalid) the query's start/goal take their place and are emitted as part of the
    replacement (``head``/``tail``), so a repaired path still begins at the start and ends at the
    goal. An anchor is None when there is nothing valid to join (e.g. the start itself collides).
    """
    states, checker = ctx.states, ctx.checker
    head, tail = [], []
    if segment.before is not None:
        qa = states[segment.before]
    else:
        qa = ctx.start if ctx.start is not None else None
        if qa is not None and checker.is_valid(qa):
            head = [np.asarray(qa, float)]
        else:
            qa = None
    if segment.after is not None:
        qb = states[segment.after]
    else:
        qb = ctx.goal if ctx.goal is not None else None
        if qb is not None and checker.is_valid(qb):
            tail = [np.asarray(qb, float)]
        else:
            qb = None
    return qa, qb, head, tail


def progress(space, polyline: np.ndarray, qs: np.ndarray) -> np.ndarray:
    """Fraction of the way along ``polyline`` (by length) of the node nearest each of ``qs``:
    the ordering key that removes back-and-forth motion."""
    qs = np.atleast_2d(qs)
    if len(polyline) < 2:
        return np.zeros(len(qs))
    cum = np.concatenate([[0.0], np.cumsum(space.distance_many(polyline[:-1], polyline[1:]))])
    total = cum[-1] if cum[-1] > 0 else 1.0
    out = np.empty(len(qs))
    for i, q in enumerate(qs):
        out[i] = cum[int(np.argmin(space.distance_many(polyline, q)))] / total
    return out
