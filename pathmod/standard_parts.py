"""The standard parts: node evaluators, segmenters, segment evaluator, path evaluators, and what
strategies share about a segment (``anchors``).

The strict node evaluator (``collision-and-strict-edges``) checks every edge at the checker's
resolution and at the strict one (``validity.motion``), so a strategy that only replaces what it
marks invalid produces a path that passes the strict re-check too.
"""

from __future__ import annotations

import numpy as np

from .metrics import end_tolerance, evaluate, known_edges_valid
from .parts import Context, NodeReport, Segment, Verdict, register
from .path import Path
from .search_checks import edge_keys
from .validity.motion import STRICT_FACTOR, fine_resolution, path_motions_valid


# --- 1. node evaluation ------------------------------------------------------------------
def prior_answers(states: np.ndarray, ctx: Context):
    """(nodes, edges) valid at the checker's resolution from ``ctx.prior``, when it holds the
    answers for exactly these states (the input's metrics, ``repair``), else None: the same
    deterministic checker on the same bytes gives the same answers, so they are not checked
    twice."""
    p = ctx.prior
    if (not p or p.get("resolution") != ctx.checker.resolution or p["states"].shape != states.shape
            or not np.array_equal(p["states"], states)):
        return None
    return p["nodes"], p["edges"]


@register("node_evaluator", "collision")
def collision_nodes(states: np.ndarray, ctx: Context) -> NodeReport:
    """The paper's Random Walk criterion: a node is invalid if it collides (or is out of bounds)."""
    known = prior_answers(states, ctx)
    if known is not None:
        return NodeReport(known[0].copy())
    return NodeReport(ctx.checker.valid_batch(states) if len(states) else np.zeros(0, bool))


@register("node_evaluator", "collision-and-edges")
def collision_and_edges(states: np.ndarray, ctx: Context) -> NodeReport:
    """Nodes by collision, plus every edge at the checker's resolution (the paper's "collision
    status and connectivity")."""
    if len(states) == 0:
        return NodeReport(np.zeros(0, bool), np.zeros(0, bool))
    known = prior_answers(states, ctx)
    if known is not None:
        return NodeReport(known[0].copy(), known[1].copy())
    nodes = ctx.checker.valid_batch(states)
    edges = ctx.checker.edges_valid(states, nodes=nodes)
    return NodeReport(nodes, edges)


@register("node_evaluator", "collision-and-strict-edges")
def collision_and_strict_edges(states: np.ndarray, ctx: Context) -> NodeReport:
    """Nodes by collision; an edge is valid only if it is at the checker's resolution and at the
    strict one, so the repaired path also passes the strict re-check. With the input's answers
    at the checker's resolution (``prior_answers``) only the edges valid there are checked, on
    the strict grid alone: the same answers. Edges in ``ctx.verified`` are not checked again,
    edges in ``ctx.deferred`` not on the checker's grid.

    ``ctx.lazy`` (post-processing follows, ``modifier``): edges on the checker's grid alone; those
    valid there go into ``ctx.deferred``, and their strict grid is checked only if the
    post-processing keeps them (most are shortcut away), where one that fails is bridged."""
    if len(states) == 0:
        return NodeReport(np.zeros(0, bool), np.zeros(0, bool))
    proven, coarse_known = _known_edges(states, ctx)
    known = prior_answers(states, ctx)
    if known is not None:
        nodes, coarse = known[0].copy(), known[1]
    else:
        known_nodes = None if proven is None else np.append(proven, False) | np.insert(proven, 0, False)
        nodes = np.ones(len(states), bool)
        todo = np.arange(len(states)) if known_nodes is None else np.flatnonzero(~known_nodes)
        if len(todo):
            nodes[todo] = ctx.checker.valid_batch(states[todo])
        coarse = None
    skip = proven if coarse_known is None else proven | coarse_known
    if ctx.lazy:  # the strict grid is left to the check of what is kept
        if coarse is None:
            coarse = known_edges_valid(ctx.checker, states, nodes, skip)
        if ctx.deferred is not None:
            ctx.deferred.update(k for k, ok, p in zip(edge_keys(states), coarse, proven) if ok and not p)
        return NodeReport(nodes, coarse)
    if coarse is None and not skip.any():  # nothing known: both grids in one pass
        edges = path_motions_valid(ctx.checker, states, nodes)
        remember(ctx, states, edges)
        return NodeReport(nodes, edges)
    if coarse is None:  # edges known valid on the checker's grid need only the strict one
        coarse = known_edges_valid(ctx.checker, states, nodes, skip)
    # edges invalid at the checker's resolution are "known" here only to skip them
    edges = coarse & known_edges_valid(ctx.checker, states, nodes, ~coarse | proven, fine_resolution(ctx.checker))
    remember(ctx, states, edges)
    return NodeReport(nodes, edges)


def remember(ctx: Context, states: np.ndarray, edges_ok: np.ndarray) -> None:
    """Note the edges of ``states`` that ``edges_ok`` says passed both grids in ``ctx.verified``."""
    if ctx.verified is not None and len(states) > 1:
        ctx.verified.update(k for k, ok in zip(edge_keys(states), edges_ok) if ok)


def _known_edges(states: np.ndarray, ctx: Context) -> tuple[np.ndarray, np.ndarray | None]:
    """Per edge of ``states``: whether it is in ``ctx.verified`` (both grids; all False without a
    memory), and whether it is in ``ctx.deferred`` (the checker's grid; None without one)."""
    n = max(0, len(states) - 1)
    if n == 0 or (not ctx.verified and not ctx.deferred):
        return np.zeros(n, bool), None
    keys = edge_keys(states)
    proven = np.array([k in ctx.verified for k in keys]) if ctx.verified else np.zeros(n, bool)
    return proven, (np.array([k in ctx.deferred for k in keys]) if ctx.deferred else None)


# --- 2. segmentation (Algorithm 2.1) -----------------------------------------------------
def _runs(flags: np.ndarray):
    """(value, lo, hi) for each maximal run of equal values."""
    flags = flags.tolist() if isinstance(flags, np.ndarray) else flags  # Python values compare faster
    n = len(flags)
    i = 0
    while i < n:
        j = i
        while j < n and flags[j] == flags[i]:
            j += 1
        yield bool(flags[i]), i, j
        i = j


@register("segmenter", "invalid-runs")
def invalid_runs(report: NodeReport, ctx: Context) -> list[Segment]:
    """Valid segments are runs of valid nodes; an invalid segment is a run of invalid nodes,
    bounded by the last valid node before it and the first valid node after it (paper 2.3)."""
    n = len(report.nodes)
    segs = []
    for ok, lo, hi in _runs(report.nodes):
        if ok:
            segs.append(Segment("valid", lo, hi))
        else:
            segs.append(Segment("invalid", lo, hi, lo - 1 if lo > 0 else None, hi if hi < n else None))
    return segs


@register("segmenter", "invalid-runs-and-edges")
def invalid_runs_and_edges(report: NodeReport, ctx: Context) -> list[Segment]:
    """As ``invalid-runs``, and a bad edge between two valid nodes becomes an empty invalid
    segment between them, so strategies can bridge it."""
    segs = []
    for s in invalid_runs(report, ctx):
        if s.kind == "invalid" or report.edges is None:
            segs.append(s)
            continue
        lo = s.lo
        for i in range(s.lo, s.hi - 1):
            if not report.edges[i]:
                segs.append(Segment("valid", lo, i + 1))
                segs.append(Segment("invalid", i + 1, i + 1, i, i + 1))
                lo = i + 1
        segs.append(Segment("valid", lo, s.hi))
    return segs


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


# --- 3. segment evaluation ---------------------------------------------------------------
@register("segment_evaluator", "modify-invalid")
def modify_invalid(segment: Segment, ctx: Context) -> str:
    """Keep valid segments as they are; modify invalid ones."""
    return "modify" if segment.kind == "invalid" else "keep"


# --- 5. path evaluation (Algorithm 2.3) --------------------------------------------------
def _verdict(path: Path, ctx: Context, need_edges: bool) -> Verdict:
    proven, deferred = _known_edges(path.states, ctx)
    # an edge proven valid proves its two nodes valid: neither is checked again
    coarse_known = proven if deferred is None else proven | deferred
    known_nodes = np.append(coarse_known, False) | np.insert(coarse_known, 0, False)
    answers = {}
    m = evaluate(path, ctx.checker, ctx.start, ctx.goal, known=coarse_known, keep=answers, known_nodes=known_nodes)
    reasons = []
    if m.nodes == 0:
        reasons.append("empty path")
    if m.colliding_nodes:
        reasons.append(f"{m.colliding_nodes} colliding node(s)")
    if need_edges and m.invalid_edges:
        reasons.append(f"{m.invalid_edges} invalid edge(s)")
    sp = path.space
    tol = end_tolerance(sp, ctx.checker.resolution)
    if m.nodes and ctx.start is not None and sp.distance(path.states[0], ctx.start) > tol:
        reasons.append("does not start at the start")
    if m.nodes and ctx.goal is not None and sp.distance(path.states[-1], ctx.goal) > tol:
        reasons.append("does not end at the goal")
    if m.nodes == 0:
        return Verdict(False, reasons, m, False)
    waiting = ctx.lazy and deferred is not None and bool((deferred & ~proven).any())
    strict = strict_edges(path, ctx.checker, known=(proven | deferred) if waiting else proven,
                          nodes=answers["nodes"])
    if ctx.verified is not None and not waiting:
        # checked on both grids now: a later verdict (or the strict bridge of what fails) skips them
        remember(ctx, path.states, strict & answers["edges"])
    # with edges whose strict check waits (``ctx.lazy``), strictness is not known yet
    ok = bool(answers["nodes"].all() and strict.all())
    return Verdict(not reasons, reasons, m, None if waiting and ok else ok)


def strict_edges(path: Path, checker, known: np.ndarray | None = None, nodes: np.ndarray | None = None) -> np.ndarray:
    """Per edge of ``path``: valid at the strict resolution (``known``: edges found valid on both
    grids before, not checked again; ``nodes``: the nodes' validity, when the caller has it)."""
    q = path.states
    nodes = checker.valid_batch(q) if nodes is None else np.asarray(nodes, bool)
    return known_edges_valid(checker, q, nodes, known, fine_resolution(checker))


def strict_valid(path: Path, checker, factor: float = STRICT_FACTOR, known: np.ndarray | None = None,
                 nodes: np.ndarray | None = None) -> bool:
    """OMPL's "correct solution strict": every node and edge valid at ``factor`` x finer
    resolution (``known``: edges found valid on both grids before, not checked again;
    ``nodes``: the nodes' validity, when the caller has it)."""
    if len(path) == 0:
        return False
    q = path.states
    nodes = checker.valid_batch(q) if nodes is None else np.asarray(nodes, bool)
    if known is not None and factor != STRICT_FACTOR:
        known = None  # what is known is the strict grid's answer, not this one's
    return bool(nodes.all() and known_edges_valid(checker, q, nodes, known, checker.resolution / factor).all())


@register("path_evaluator", "valid")
def valid_path(path: Path, ctx: Context) -> Verdict:
    """Accept only a path from start to goal with no colliding node and no invalid edge."""
    return _verdict(path, ctx, need_edges=True)


@register("path_evaluator", "collision-free")
def collision_free_path(path: Path, ctx: Context) -> Verdict:
    """The paper's weaker criterion: no colliding node (invalid edges allowed)."""
    return _verdict(path, ctx, need_edges=False)


@register("path_evaluator", "strict")
def strict_path(path: Path, ctx: Context) -> Verdict:
    """``valid`` and also valid at 4x finer resolution."""
    v = _verdict(path, ctx, need_edges=True)
    if v.accepted and v.strict_valid is False:  # (None: its strict check waits, ``ctx.lazy``)
        v.accepted = False
        v.reasons.append(STRICT_REASON)
    return v


#: the reason the ``strict`` path evaluator gives a path valid but for the strict re-check
STRICT_REASON = "fails the 4x finer re-check"
