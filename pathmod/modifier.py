"""The generic path modifier (paper sections 2.1-2.2, Algorithms 2.1-2.3).

(About 420 lines: the five steps, the fallback chain and the post-processing passes share one
result, its time budget's cuts and its accounting of checks.)

``modify(path, checker, settings)`` runs, for each strategy in ``settings.strategies`` in turn:
node evaluation, segmentation, segment evaluation, segment modification, path evaluation; it
returns as soon as a path is accepted, otherwise it falls back to the next strategy, applied to
the previous attempt's path (``fallback_input="previous"``) or to the input again ("original").
Accepted paths then go through the post-processing stages in ``settings.postprocess``, each of
which must never turn a valid path invalid. (About 460 lines: the strategies' loop, the
post-processing driver and the strict bridge after it share one repair's memories of checked
edges, ``verified`` and ``deferred``, and its accounting; split apart they would pass them all.)

Layers (imports run one way): space -> validity -> parts -> {standard parts, strategies,
post-processing} -> this module -> repair. Importing this module registers the built-in parts
(``pathmod.builtins``); the names of ``pathmod.parts`` a part author needs are re-exported here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

import numpy as np

from . import builtins  # noqa: F401  (registers the built-in parts, once)
from .parts import (Context, NodeReport, Segment, SegmentOutcome, SegmentReport, Strategy, Verdict, check_params,
                    lookup, register)
from .budget import OutOfTime, hard_stop
from .path import Path
from .search_checks import edge_keys
from .standard_parts import STRICT_REASON


@dataclass(frozen=True)
class ModifierSettings:
    """Which part runs at each step, by registered name, and their parameters.

    strategies: segment modifiers, tried in order until one's path is accepted (Algorithm 2.3).
    node_evaluator, segmenter, segment_evaluator: None means "what the strategy asks for".
    path_evaluator: "valid" (start to goal, no colliding node, no invalid edge), "strict"
        (also at 4x finer resolution) or "collision-free" (the paper's weaker test).
    postprocess: stages applied to an accepted path (e.g. "shortcut"); each keeps it valid.
    params: per part name, a mapping of that part's parameters (see each part's Params).
    seed: every random choice derives from it; the same seed gives the same path.
    time_budget: seconds for the whole call (None: unlimited); strategies see the deadline.
    fallback_input: "previous" (next strategy repairs the last attempt) or "original".
    """
    strategies: tuple[str, ...] = ("random-walk",)
    node_evaluator: str | None = None
    segmenter: str | None = None
    segment_evaluator: str | None = None
    path_evaluator: str = "valid"
    postprocess: tuple[str, ...] = ()
    params: Mapping[str, Mapping] = field(default_factory=lambda: MappingProxyType({}))
    seed: int = 0
    time_budget: float | None = None
    fallback_input: str = "previous"

    def __post_init__(self):
        if not self.strategies:
            raise ValueError("at least one strategy is needed")
        if self.fallback_input not in ("previous", "original"):
            raise ValueError("fallback_input must be 'previous' or 'original'")
        # every name and every parameter once, here, so a typo fails before any work is done
        for name in self.strategies:
            lookup("strategy", name)
        for name in self.postprocess:
            lookup("postprocess", name)
        lookup("path_evaluator", self.path_evaluator)
        for kind in ("node_evaluator", "segmenter", "segment_evaluator"):
            if getattr(self, kind) is not None:
                lookup(kind, getattr(self, kind))
        check_params(self.params)


@dataclass
class Attempt:
    strategy: str
    segments: list[SegmentReport]
    verdict: Verdict
    checks: int
    seconds: float
    nodes_in: int
    nodes_out: int
    # where ``checks`` went: step 1 (node evaluation), step 4 (the segments' modifications,
    # per segment in ``segments``) and step 5 (the path verdict)
    node_checks: int = 0
    verdict_checks: int = 0


@dataclass
class ModifyResult:
    path: Path
    accepted: bool
    attempts: list[Attempt]
    strategy: str | None  # the strategy whose path was accepted
    postprocess: list[dict]
    verdict: Verdict  # of the returned path
    checks: int
    edges: int
    seconds: float
    # the checks of ``checks`` per stage, in the order they ran (``stage_checks``)
    checks_by_stage: dict = field(default_factory=dict)

    def summary(self) -> dict:
        m = self.verdict.metrics
        return {"accepted": self.accepted, "strategy": self.strategy, "checks": self.checks,
                "checks_by_stage": dict(self.checks_by_stage), "seconds": self.seconds, "metrics": m.as_dict() if m else None,
                "strict_valid": self.verdict.strict_valid, "reasons": self.verdict.reasons,
                "attempts": [{"strategy": a.strategy, "accepted": a.verdict.accepted, "reasons": a.verdict.reasons,
                              "checks": a.checks, "node_checks": a.node_checks, "verdict_checks": a.verdict_checks,
                              "seconds": a.seconds,
                              "segments": [s.__dict__ for s in a.segments if s.decision != "keep"]}
                             for a in self.attempts],
                "postprocess": self.postprocess}


def _params(settings: ModifierSettings, name: str) -> dict:
    return dict(settings.params.get(name, {}))


def _superseded(r: tuple, lo: int, hi: int) -> bool:
    """Whether replacement ``r = (r_lo, r_hi, nodes, ...)`` falls within a widened one over
    ``lo:hi``: it starts inside, overlaps it, or is an empty insertion at its end."""
    r_lo, r_hi = r[0], r[1]
    return lo <= r_lo < hi or (r_lo < hi and lo < r_hi) or r_lo == r_hi == hi


def _restored(r: tuple, lo: int) -> list:
    """The replacements that ``r`` (a widened one, now superseded itself) had superseded and
    that end before ``lo - 1``, the anchor of the replacement superseding ``r`` (recursively):
    their segments lie outside the new replacement, and without them the input's invalid
    nodes there would come back (spirelli seed 8: a wider bridge over 27:125 dropped the one
    over 21:73, which had dropped the fix of 21:23, and nodes 21-22 collided again)."""
    out = []
    for q in r[3]:
        if q[1] <= lo - 1:
            out.append(q)
        else:
            out.extend(_restored(q, lo))
    return out


def apply_strategy(states: np.ndarray, strategy, settings: ModifierSettings, ctx: Context):
    """Steps 1-4 for one strategy: returns the new states and the per-segment reports."""
    node_eval = lookup("node_evaluator", settings.node_evaluator or strategy.node_evaluator)
    segmenter = lookup("segmenter", settings.segmenter or strategy.segmenter)
    seg_eval = lookup("segment_evaluator", settings.segment_evaluator or strategy.segment_evaluator)
    ctx.states = states
    n0 = ctx.checker.stats.states
    ctx.report = node_eval(states, ctx)  # step 1
    ctx.node_checks = ctx.checker.stats.states - n0
    segments = ctx.segments = segmenter(ctx.report, ctx)  # step 2 (Algorithm 2.1)
    # (lo, hi, nodes replacing states[lo:hi], the replacements it superseded)
    repl: list[tuple[int, int, np.ndarray, list]] = []
    reports = []
    covered = -1  # a strategy may widen a segment over its neighbours: they are then merged
    for i, seg in enumerate(segments):  # Algorithm 2.2
        if seg.lo < covered:  # inside a segment an earlier strategy call widened over
            reports.append(SegmentReport(i, seg.kind, seg.lo, seg.hi, "merged", nodes_in=len(seg)))
            continue
        decision = seg_eval(seg, ctx)  # step 3
        if decision == "keep" or ctx.expired():
            why = "keep" if decision == "keep" else "out of time"
            reports.append(SegmentReport(i, seg.kind, seg.lo, seg.hi, why, nodes_in=len(seg), nodes_out=len(seg)))
            continue
        before = ctx.checker.stats.snapshot()
        t0 = time.perf_counter()
        ctx.replaced = [(r[0], r[1]) for r in repl]
        try:
            out = strategy.modify(seg, ctx)  # step 4
        except OutOfTime as cut:  # the repair's hard stop: the segments fixed so far are kept
            reports.append(SegmentReport(i, seg.kind, seg.lo, seg.hi, "modify", strategy.name, len(seg), len(seg),
                                         False, ctx.checker.stats.since(before).states, time.perf_counter() - t0,
                                         "cut by the time budget's hard stop"))
            reports += [SegmentReport(j, s.kind, s.lo, s.hi, "out of time", nodes_in=len(s), nodes_out=len(s))
                        for j, s in enumerate(segments) if j > i and s.lo >= covered]
            raise Partial(_splice(states, repl), reports) from cut
        lo, hi = out.widened_to or (seg.lo, seg.hi)
        dropped = []
        if out.widened_to:  # the wider replacement supersedes earlier ones inside it
            dropped = [r for r in repl if _superseded(r, lo, hi)]
            repl = [r for r in repl if not _superseded(r, lo, hi)]
            # a dropped one that reached left of ``lo``: what it had superseded there comes back
            repl.extend(q for r in dropped if r[0] < lo for q in _restored(r, lo))
            covered = hi
        repl.append((lo, hi, np.asarray(out.states, float).reshape(-1, states.shape[1]), dropped))
        reports.append(SegmentReport(i, seg.kind, seg.lo, seg.hi, "modify", strategy.name, hi - lo, len(out.states),
                                     out.fixed, ctx.checker.stats.since(before).states,
                                     time.perf_counter() - t0, out.note))
    return _splice(states, repl), reports


class Partial(OutOfTime):
    """``OutOfTime`` during step 4, with what the strategy had done: ``states`` (the segments
    modified before the cut, in place) and ``reports`` (the cut one and those after it included)."""

    def __init__(self, states: np.ndarray, reports: list):
        super().__init__()
        self.states, self.reports = states, reports


def _splice(states: np.ndarray, repl: list) -> np.ndarray:
    """``states`` with each replacement ``(lo, hi, nodes)`` in place of ``states[lo:hi]``."""
    parts, cur = [], 0
    for lo, hi, nodes, _ in sorted(repl, key=lambda r: (r[0], r[1])):
        parts.append(states[cur:lo])
        parts.append(nodes)
        cur = hi
    parts.append(states[cur:])
    return np.concatenate(parts)


#: the reason a repair whose budget ran out before a path was accepted gives
TIME_BUDGET_REASON = "time budget ({:g} s) ran out"
#: a post-processing record's ``cut``: the budget's deadline passed while the stage ran (it may
#: have stopped early), or before it (not run). The only wall-clock stop of a repair is its
#: budget (the parts have no time limit of their own by default, ``parts.OWN_TIME_LIMIT``), and a
#: result it cut depends on the machine's speed, so it says so
CUT_SHORT = "cut short by the time budget"
CUT_SKIPPED = "not run: the time budget ran out"


def _ran_out(settings: ModifierSettings) -> str:
    """``TIME_BUDGET_REASON`` for these settings (a caller's own deadline or stop, no budget: no figure)."""
    b = settings.time_budget
    return "time ran out" if b is None else TIME_BUDGET_REASON.format(b)


def stuck_where(attempts, states: np.ndarray, se3: bool = False, most: int = 3) -> str:
    """Where the last attempt is stuck, for the reason a repair out of time gives: how many of
    its invalid segments it fixed (its path, with those, is what the repair returns), and the
    first ``most`` it did not: their nodes in that attempt's input ``states``, the configuration
    the segment starts at (SE(3): its position) and the strategy's note, cut short; then those it
    had no time to try."""
    if not attempts:
        return ""
    a = attempts[-1]
    tried = [r for r in a.segments if r.decision == "modify"]
    stuck = [r for r in tried if not r.fixed]
    untried = [r for r in a.segments if r.decision == "out of time" and r.kind == "invalid"]
    out = (f": the best partial path is returned ({len(tried) - len(stuck)} of {len(tried) + len(untried)} "
           "invalid segment(s) fixed)")
    for r in stuck[:most]:
        q = states[min(r.lo, len(states) - 1)] if len(states) else None
        near = "" if q is None else " near (" + ", ".join(f"{v:.4g}" for v in q[:3 if se3 else 7]) + ")"
        out += f"; stuck at nodes {r.lo}:{r.hi}{near}" + (f": {r.note[:160]}" if r.note else "")
    if len(stuck) > most:
        out += f"; {len(stuck) - most} more stuck"
    if untried:
        out += "; no time to try nodes " + ", ".join(f"{r.lo}:{r.hi}" for r in untried[:most]) + \
               (f" and {len(untried) - most} more" if len(untried) > most else "")
    return out


def _stage(name: str, k: int, path: Path, settings: ModifierSettings, checker, start, goal, deadline, scene,
           coarse: bool = False, verified: set | None = None, deferred: set | None = None,
           sparse: set | None = None):
    """Post-processing stage ``name`` (the ``k``-th run) on ``path``: (candidate, its record, ctx)."""
    ctx = Context(checker, np.random.default_rng([settings.seed, 1000 + k]), start, goal, deadline,
                  _params(settings, name), scene=scene, coarse=coarse, verified=verified, deferred=deferred,
                  sparse=sparse,
                  later=tuple(settings.postprocess[k + 1:]) if coarse else ())
    p0, t1 = checker.stats.states, time.perf_counter()
    candidate = lookup("postprocess", name)(path, ctx)
    return candidate, {"stage": name, "kept": True, "length_before": path.length(), "length_after": candidate.length(),
                       "nodes_after": len(candidate), "checks": checker.stats.states - p0,
                       "seconds": time.perf_counter() - t1}, ctx


def _strict_fix(path: Path, name: str, settings: ModifierSettings, checker, start, goal, scene, evaluator,
                verified: set | None, deferred: set | None, records: list):
    """``path`` (no colliding node) with its edges that fail either grid bridged by strategy
    ``name``, and its verdict; or None when that did not give an accepted, strict-valid path.
    The edges of the input whose strict check was deferred (``Context.deferred``) and that the
    post-processing kept are checked on the strict grid by the final verdict; one that fails
    there (or a stage's edge that fails a grid: ``search_checks.Sparse``) is bridged here, on
    both grids, as the node evaluation would have had it bridged before the post-processing.
    The strict node evaluation skips the edges ``verified`` holds (the final verdict's), so
    only the failing ones are checked again.
    No deadline of its own (a bridge between two connected nodes is short); the hard stop
    (``budget.hard_stop``) still ends it. Adds a record ``strict bridge`` to ``records``."""
    strategy = lookup("strategy", name)(_params(settings, name))
    ctx = Context(checker, np.random.default_rng([settings.seed, 2000]), start, goal, None, _params(settings, name),
                  scene=scene, verified=verified, deferred=deferred)
    c0, t0 = checker.stats.states, time.perf_counter()
    new, reports = apply_strategy(path.states, strategy, settings, ctx)
    fixed = Path(new, path.space, dict(path.metadata))
    v = evaluator(fixed, ctx)
    good = v.accepted and v.strict_valid is True
    records.append({"stage": "strict bridge", "kept": good, "length_before": path.length(),
                    "length_after": fixed.length(), "nodes_after": len(fixed), "checks": checker.stats.states - c0,
                    "seconds": time.perf_counter() - t0,
                    "bridged": sum(1 for r in reports if r.decision == "modify")})
    return (fixed, v) if good else None


def _postprocess(path: Path, verdict: Verdict, settings: ModifierSettings, checker, start, goal, deadline, scene,
                 evaluator, verified: set | None = None, records: list | None = None, deferred: set | None = None,
                 used: str | None = None):
    """The accepted ``path`` through ``settings.postprocess``: (path, its verdict, one record per
    stage, the checks of work redone: ``stage_checks``'s ``redo``).

    The stages run one after the other probing motions on the checker's grid alone
    (``Context.coarse``), and the path evaluator judges the last path, in full, once: one check
    of the result on both grids instead of one per stage and per probe. Should it reject that
    path (or find it not strict-valid where the strategy's path was), the work is done again
    the strict way: the strategy's path is judged in full (its
    verdict may have relied on ``Context.verified``), then each stage, checking both grids, is
    judged as it runs; one whose path is rejected is discarded (``kept`` False) while the next
    runs on the path before it. ``verified``: the edges proven valid on both grids earlier in
    this repair (``Context.verified``), to which the coarse pass's stages add theirs (``sweep``:
    the motions it proved free everywhere); the judgement of the last path skips them.
    ``records`` is filled as the stages run (a caller cut short by ``OutOfTime`` keeps what ran).
    ``deferred``: the edges whose strict check was deferred (``Context.deferred``): the judgement
    of the last path checks those it kept on the strict grid, and one that fails there is
    bridged by strategy ``used`` (``_strict_fix``) before any work is redone."""
    expired = lambda: deadline is not None and time.monotonic() > deadline  # noqa: E731
    records = [] if records is None else records

    def skipped(k: int, at: Path) -> None:  # the stages the budget left no time for, said so
        records.extend({"stage": n, "kept": False, "length_before": at.length(), "length_after": at.length(),
                        "nodes_after": len(at), "checks": 0, "seconds": 0.0, "cut": CUT_SKIPPED}
                       for n in settings.postprocess[k:])

    def ran(rec: dict) -> dict:  # the budget's deadline passed while it ran: it may have stopped early
        if expired():
            rec["cut"] = CUT_SHORT
        return rec
    current, ctx = path, None
    # the edges ``partial-shortcut`` passed on the sparse grid alone, where what fails is bridged
    sparse = set() if used is not None and deferred is not None else None
    for k, name in enumerate(settings.postprocess):
        if expired():
            skipped(k, current)  # the budget is spent: the accepted path as it is
            break
        current, rec, ctx = _stage(name, k, current, settings, checker, start, goal, deadline, scene, coarse=True,
                                   verified=verified, deferred=deferred, sparse=sparse)
        records.append(ran(rec))
    full = lambda p: evaluator(p, Context(checker, np.random.default_rng(0), start, goal, deadline, scene=scene))  # noqa: E731

    def strict(p: Path, v: Verdict, expected: bool) -> tuple[Path, Verdict]:
        """``p``'s failing edges bridged (``_strict_fix``) where a strict-valid path was expected
        and ``v`` rejects nothing else: (path, verdict), as given when that is not the case."""
        # an invalid edge between valid nodes (``Sparse``) is bridged the same way; the
        # ``strict`` evaluator rejects a path that fails only the strict grid: the same failure
        if used is None or deferred is None or not expected or (v.accepted and v.strict_valid):
            return p, v
        m = v.metrics
        if not (m is not None and m.nodes and not m.colliding_nodes
                and all(r == STRICT_REASON or r.endswith("invalid edge(s)") for r in v.reasons)):
            return p, v
        if m.invalid_edges and not all(k in verified or k in sparse for k in edge_keys(p.states)):
            return p, v  # an invalid edge no ``Sparse`` chain made: a broken stage, discarded below
        return _strict_fix(p, used, settings, checker, start, goal, scene, evaluator, verified, deferred,
                           records) or (p, v)
    if ctx is None:  # no stage ran: the strategy's path, judged in full (see above)
        return (*strict(path, full(path), verdict.strict_valid is not False), records, {})
    current, v = strict(current, evaluator(current, ctx), verdict.strict_valid is not False)
    # the coarse probes must not cost what the stages guarantee: a strict-valid path stays so
    # (a strategy's verdict that left the strict grid to this judgement has strict_valid None)
    if v.accepted and (v.strict_valid or verdict.strict_valid is False):
        return current, v, records, {}
    redo = {"coarse pass (redone strictly)": sum(r["checks"] for r in records)}
    records.clear()
    current = path
    c0 = checker.stats.states
    verdict = full(path)
    redo["strategy's path, judged in full"] = checker.stats.states - c0
    # its deferred edges had not been strict-checked: those that fail are bridged first, as the
    # node evaluation used to have them bridged before the post-processing
    current, verdict = strict(path, verdict, True)
    for k, name in enumerate(settings.postprocess):
        if not verdict.accepted:
            break  # (the strategy's path, judged in full this time, is not accepted either)
        if expired():
            skipped(k, current)
            break
        candidate, rec, ctx = _stage(name, k, current, settings, checker, start, goal, deadline, scene)
        v = evaluator(candidate, ctx)
        rec["kept"] = v.accepted  # a stage that broke the path is discarded, never returned
        records.append(ran(rec))
        if v.accepted:
            current, verdict = candidate, v
    return current, verdict, records, redo


def modify(path: Path, checker, settings: ModifierSettings | None = None, start=None, goal=None,
           scene=None, prior: dict | None = None, deadline: float | None = None,
           stop: float | None = None) -> ModifyResult:
    """Run the generic modifier. ``start``/``goal`` default to the path's first and last nodes.
    ``prior``: the input's answers at the checker's resolution (``Context.prior``).

    ``deadline`` (``time.monotonic()``): when the strategies and stages stop (default: now plus
    ``settings.time_budget``). ``stop``: the hard end (``budget.hard_stop``): a check after it
    ends the call with what it has: the last judged path (a stage cut short is dropped; a
    strategy's path cut before its verdict is returned not accepted, saying so)."""
    with hard_stop(checker, stop):
        return _modify(path, checker, settings or ModifierSettings(), start, goal, scene, prior, deadline)


def _modify(path, checker, settings, start, goal, scene, prior, deadline) -> ModifyResult:
    t0 = time.perf_counter()
    if deadline is None and settings.time_budget is not None:
        deadline = time.monotonic() + settings.time_budget
    s0, e0 = checker.stats.states, checker.stats.edges
    space = path.space
    if len(path):
        start = path.states[0] if start is None else start
        goal = path.states[-1] if goal is None else goal
    evaluator = lookup("path_evaluator", settings.path_evaluator)
    attempts: list[Attempt] = []
    # edges proven valid on both grids during the repair (the strategies' checks, the sweep
    # stage's certificates), so that no path verdict checks them again; kept only when
    # post-processing follows (without it, the returned path is checked edge by edge)
    verified = set() if settings.postprocess else None
    # the input's edges valid on the checker's grid, whose strict grid is checked only where the
    # post-processing keeps them (``_postprocess``); without post-processing, checked at once
    deferred = set() if settings.postprocess else None
    current = path
    result_path, verdict, used = path, None, None
    for k, name in enumerate(settings.strategies):
        strategy = lookup("strategy", name)(_params(settings, name))
        ctx = Context(checker, np.random.default_rng([settings.seed, k]), start, goal, deadline,
                      _params(settings, name), scene=scene, verified=verified, prior=prior, deferred=deferred,
                      lazy=deferred is not None)
        a0, t1 = checker.stats.states, time.perf_counter()
        src = current if settings.fallback_input == "previous" else path
        new_path, reports, v0 = src, [], None
        try:
            if len(src):
                new, reports = apply_strategy(src.states, strategy, settings, ctx)
                new_path = Path(new, space, dict(path.metadata))
            v0 = checker.stats.states
            verdict = evaluator(new_path, ctx)  # step 5 (Algorithm 2.3)
        except OutOfTime as cut:  # the hard end (budget.hard_stop): this attempt's path, not judged
            when = "judging" if v0 is not None else "repairing"
            why = _ran_out(settings) + f" while {when} {name}'s path"
            if isinstance(cut, Partial):  # cut inside step 4: the segments it fixed are kept
                new_path, reports = Path(cut.states, space, dict(path.metadata)), cut.reports
                fixed = sum(1 for r in reports if r.decision == "modify" and r.fixed)
                todo = sum(1 for r in reports if r.kind == "invalid" and r.decision != "keep")
                why += (f": the partial path is returned, not judged ({fixed} of {todo} invalid segment(s) "
                        "fixed; no check can run past the hard stop)")
            verdict = Verdict(False, [why])
            attempts.append(Attempt(name, reports, verdict, checker.stats.states - a0, time.perf_counter() - t1,
                                    len(src), len(new_path), ctx.node_checks,
                                    0 if v0 is None else checker.stats.states - v0))
            result_path = new_path
            break
        attempts.append(Attempt(name, reports, verdict, checker.stats.states - a0, time.perf_counter() - t1,
                                len(src), len(new_path), ctx.node_checks, checker.stats.states - v0))
        current = result_path = new_path
        if verdict.accepted:
            used = name
            break
        if ctx.expired():
            break
    expired = deadline is not None and time.monotonic() > deadline
    if used is None and expired and verdict is not None and not any(r.startswith(("time budget", "time ran out")) for r in verdict.reasons):
        verdict.reasons.append(_ran_out(settings) + stuck_where(attempts, src.states, space.kind == "se3"))
    post, redo = [], {}
    if used is not None and settings.postprocess:
        try:
            result_path, verdict, post, redo = _postprocess(result_path, verdict, settings, checker, start, goal,
                                                            deadline, scene, evaluator, verified, post, deferred,
                                                            used)
        except OutOfTime:  # the hard end: the strategy's path and its verdict, the stages' work dropped
            for rec in post:
                rec["kept"] = False
            post.append({"stage": "(the rest)", "kept": False, "length_before": result_path.length(),
                         "length_after": result_path.length(), "nodes_after": len(result_path), "checks": 0,
                         "seconds": 0.0, "note": "time budget ran out: the strategy's judged path is returned"})
    total = checker.stats.states - s0
    return ModifyResult(result_path, used is not None and verdict.accepted, attempts, used, post, verdict,
                        total, checker.stats.edges - e0, time.perf_counter() - t0,
                        stage_checks(attempts, post, total, redo))


def stage_checks(attempts, post, total: int, redo: dict | None = None) -> dict:
    """Where a repair's ``total`` checks went, per stage in the order they ran: each strategy's
    node evaluation, segments (their modifications) and verdict (``NAME: nodes``, ``NAME:
    segments``, ``NAME: verdict``; a strategy tried twice gets ``#2``), each post-processing
    stage (its records' checks, a stage run twice summed), and ``final verdict``: what is left,
    the evaluator's judgement of the post-processed path (both grids), plus the judgement of the
    strategy's path when post-processing ran again strictly. ``redo``: the checks of a
    post-processing pass that was redone strictly (``_postprocess``), under their own names."""
    out: dict[str, int] = {}
    for k, a in enumerate(attempts):
        tag = a.strategy if k == 0 or all(b.strategy != a.strategy for b in attempts[:k]) else f"{a.strategy}#{k + 1}"
        seg = a.checks - a.node_checks - a.verdict_checks
        out[f"{tag}: nodes"], out[f"{tag}: segments"], out[f"{tag}: verdict"] = a.node_checks, seg, a.verdict_checks
    out.update({k: int(v) for k, v in (redo or {}).items()})
    for r in post:
        out[r["stage"]] = out.get(r["stage"], 0) + int(r["checks"])
    out["final verdict"] = total - sum(out.values()) if post else 0
    if not post:
        del out["final verdict"]
    return out


__all__ = ["Attempt", "ModifierSettings", "ModifyResult", "apply_strategy", "modify", "Context", "NodeReport",
           "Segment", "SegmentOutcome", "SegmentReport", "Strategy", "Verdict", "lookup", "register"]
