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
from ..space import quat_normalize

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


def quick_then_full(checker, a, b) -> bool:
    """``motion_valid``, after a cheaper test at the checker's resolution alone: for searches that
    probe many edges that turn out valid (greedy shortcutting), the strict states are only
    checked on the probes that pass."""
    return bool(checker.edge_valid(a, b, check_ends=False) and motion_valid(checker, a, b))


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


def interpolate_pairs(space, A: np.ndarray, B: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Row-wise ``space.interpolate(A[i], B[i], t[i])``, vectorised (same formulas)."""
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


def edge_states(checker, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All interior states both resolutions check on the edges of ``nodes``, in one array, and
    the index of the edge each belongs to."""
    sp = checker.space
    d = sp.distance_many(nodes[:-1], nodes[1:])
    idx, ts = [], []
    for res in (checker.resolution, fine_resolution(checker)):
        n = np.maximum(1, np.ceil(d / res - 1e-9)).astype(np.int64)
        cnt = n - 1
        if cnt.sum() == 0:
            continue
        e = np.repeat(np.arange(len(d)), cnt)
        start = np.cumsum(cnt) - cnt
        k = np.arange(cnt.sum()) - np.repeat(start, cnt) + 1
        idx.append(e)
        ts.append(k / n[e])
    if not idx:
        return np.zeros((0, sp.dim)), np.zeros(0, np.int64)
    e, t = np.concatenate(idx), np.concatenate(ts)
    return interpolate_pairs(sp, nodes[:-1][e], nodes[1:][e], t), e


def chain_valid(checker, nodes: np.ndarray) -> bool:
    """Every node and every edge of a chain valid at both resolutions: nodes first (one batch),
    then all edges' states in one batch."""
    nodes = np.asarray(nodes, float)
    if not checker.valid_batch(nodes).all():
        return False
    checker.stats.edges += len(nodes) - 1
    qs, _ = edge_states(checker, nodes)
    return len(qs) == 0 or bool(checker.valid_batch(qs).all())


def path_motions_valid(checker, states: np.ndarray, nodes: np.ndarray | None = None) -> np.ndarray:
    """Per edge of ``states``: valid at both resolutions (nodes included), batched; ``nodes``:
    the checker's ``valid_batch(states)`` when the caller has it already."""
    states = np.asarray(states, float)
    if len(states) < 2:
        return np.zeros(0, bool)
    nodes = checker.valid_batch(states) if nodes is None else np.asarray(nodes, bool)
    out = nodes[:-1] & nodes[1:]
    checker.stats.edges += len(out)
    qs, e = edge_states(checker, states)
    if len(qs):
        keep = out[e]
        ok = checker.valid_batch(qs[keep])
        out[np.unique(e[keep][~ok])] = False
    return out


@register("node_evaluator", "collision-and-strict-edges")
def collision_and_strict_edges(states: np.ndarray, ctx: Context) -> NodeReport:
    """Nodes by collision; an edge is valid only if it is at the checker's resolution and at the
    strict one, so the repaired path also passes the strict re-check."""
    if len(states) == 0:
        return NodeReport(np.zeros(0, bool), np.zeros(0, bool))
    nodes = ctx.checker.valid_batch(states)
    return NodeReport(nodes, path_motions_valid(ctx.checker, states, nodes))


def anchors(segment: Segment, ctx: Context) -> tuple[np.ndarray | None, np.ndarray | None, list[np.ndarray], list[np.ndarray]]:
    """The valid configurations a replacement must join, and nodes it must start/end with.

    Normally the bounding valid nodes (``before``/``after``). At the path's ends (first or last
    node invalid) the query's start/goal take their place and are emitted as part of the
    replacement (``head``/``tail``), so a repaired path still begins at the start and ends at the
    goal. An anchor is None when there is nothing valid to join (e.g. the start itself collides).
    """
    qa, head = _anchor(ctx, segment.before, ctx.start)
    qb, tail = _anchor(ctx, segment.after, ctx.goal)
    return qa, qb, head, tail


def _anchor(ctx: Context, index: int | None, query):
    """(anchor, nodes to emit) for one side: the valid node at ``index``, else the query's end
    when it is valid (emitted with the replacement), else nothing."""
    if index is not None:
        return ctx.states[index], []
    if query is not None and ctx.checker.is_valid(query):
        return query, [np.asarray(query, float)]
    return None, []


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
