"""The data passed between the five steps of the generic path modifier, and the registry.

The paper (Consuegra et al., sections 2.1-2.2) splits path modification into five steps; each
is a named, swappable part here:

1. node evaluation   ``NodeEvaluator(states, ctx) -> NodeReport``   which nodes (and edges) are valid
2. segmentation      ``Segmenter(report, ctx) -> list[Segment]``      Algorithm 2.1
3. segment evaluation ``SegmentEvaluator(segment, ctx) -> str``      what to do with it ("keep", "modify")
4. segment modification ``Strategy.modify(segment, ctx) -> SegmentOutcome``  Algorithm 2.2
5. path evaluation   ``PathEvaluator(path, ctx) -> Verdict``        Algorithm 2.3 (accept, or fall back)

A part is registered under a name with ``register(kind, name)``; settings pick parts by name.
This module imports no part: ``pathmod.builtins`` registers the built-in ones (imported by
``pathmod.modifier``, which is where parts are looked up at run time).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

KINDS = ("node_evaluator", "segmenter", "segment_evaluator", "strategy", "path_evaluator", "postprocess")
REGISTRY: dict[str, dict[str, Any]] = {k: {} for k in KINDS}


def register(kind: str, name: str, params: type | None = None):
    """Decorator: make a part available to settings under ``name``. ``params``: the dataclass of
    a function part's parameters (a ``Strategy`` names its own as ``Params``); settings validate
    what they are given against it when they are made, not when the part runs."""
    if kind not in REGISTRY:
        raise ValueError(f"unknown part kind {kind!r}")

    def deco(obj):
        if kind == "strategy":
            obj.name = name  # reports and parameter errors use it: one spelling, the registered one
        if params is not None:
            obj.Params = params
        REGISTRY[kind][name] = obj
        return obj
    return deco


def lookup(kind: str, name: str):
    """The part registered as ``name``; a ValueError naming the choices otherwise."""
    try:
        return REGISTRY[kind][name]
    except KeyError:
        raise ValueError(f"unknown {kind.replace('_', ' ')} {name!r} (choose from {', '.join(sorted(REGISTRY[kind]))})") from None


@dataclass
class NodeReport:
    """Step 1's answer: per-node validity and, optionally, per-edge validity (None: not evaluated)."""
    nodes: np.ndarray  # (N,) bool
    edges: np.ndarray | None = None  # (N-1,) bool


@dataclass
class Segment:
    """A run of the path. ``lo:hi`` are the nodes it owns (may be empty for a bad edge between two
    valid nodes); ``before``/``after`` are the indices of the valid nodes that bound an invalid
    segment (the paper's "last valid before" and "first valid after"), or None at the path's ends."""
    kind: str  # "valid" or "invalid"
    lo: int
    hi: int
    before: int | None = None
    after: int | None = None

    def __len__(self):
        return self.hi - self.lo


@dataclass
class SegmentOutcome:
    """Step 4's answer: the nodes that replace ``segment.lo:segment.hi`` (anchors excluded)."""
    states: np.ndarray
    fixed: bool  # the strategy believes the replacement plus its anchors is valid
    note: str = ""
    widened_to: tuple[int, int] | None = None  # if the strategy replaced more than the segment


@dataclass
class SegmentReport:
    index: int
    kind: str
    lo: int
    hi: int
    decision: str
    strategy: str | None = None
    nodes_in: int = 0
    nodes_out: int = 0
    fixed: bool | None = None
    checks: int = 0
    seconds: float = 0.0
    note: str = ""


@dataclass
class Verdict:
    accepted: bool
    reasons: list[str] = field(default_factory=list)
    metrics: Any = None  # PathMetrics
    strict_valid: bool | None = None  # re-checked at 4x finer resolution


@dataclass
class Context:
    """What every part may use: the checker (and its space), the query, a seeded RNG, a deadline."""
    checker: Any
    rng: np.random.Generator
    start: np.ndarray | None = None
    goal: np.ndarray | None = None
    deadline: float | None = None  # time.monotonic() value
    params: dict = field(default_factory=dict)  # the parameters of the part being run
    states: np.ndarray | None = None  # the path being modified
    report: NodeReport | None = None  # step 1's answer on ``states``
    scene: Any = None
    segments: list | None = None  # step 2's answer on ``states`` (a strategy need not segment again)
    # edges (``search_checks.edge_keys``) found valid on both grids earlier in this repair; a
    # part that checks an edge that way may add it, and the path evaluator does not check
    # those again (None: no memory, everything is checked)
    verified: set | None = None
    # edges found valid on the checker's grid whose strict check is deferred (``lazy``): the
    # input's edges, checked on the strict grid only if post-processing keeps them (the final
    # verdict), and bridged then if they fail there (``modifier._strict_fix``)
    deferred: set | None = None
    # the strict node evaluator and this part's path verdict leave the strict grid of the edges
    # they find valid on the checker's grid to that later check (``deferred``)
    lazy: bool = False
    # with ``coarse``: the edges a stage passed on the sparse grid alone (``search_checks.Sparse``),
    # which the caller's judgement of the last path checks on both grids, bridging one that
    # fails (``modifier._strict_fix``); None: a stage checks the checker's full grid itself
    sparse: set | None = None
    # the caller checks the result on both grids itself (and redoes the work with this False if
    # it fails), so a post-processing stage may probe on the checker's grid alone
    # (``search_checks.Coarse``)
    coarse: bool = False
    node_checks: int = 0  # the checks step 1 spent on ``states`` (the modifier's accounting)
    # the post-processing stages that run after this one on its result (what a coarse stage may
    # leave to a later one: ``resample`` leaves its splits to ``sweep``'s certificate)
    later: tuple = ()
    # the input's per-node and per-edge answers at the checker's resolution, found before the
    # modifier ran (``metrics.evaluate``'s ``keep``: states, nodes, edges, resolution), so that
    # step 1 on the same states need not check them again (``standard_parts.prior_answers``)
    prior: dict | None = None
    # the spans ``(lo, hi)`` of ``states`` that this strategy's earlier segments replaced (the
    # modifier's step 4): a widened segment must not start its bridge from a node in one
    replaced: list | None = None

    @property
    def space(self):
        return self.checker.space

    def time_left(self) -> float:
        return float("inf") if self.deadline is None else self.deadline - time.monotonic()

    def expired(self) -> bool:
        return self.time_left() <= 0

    def deadline_within(self, limit: float | None) -> float:
        """A ``time.monotonic()`` deadline ``limit`` seconds away, or the modifier's, if sooner
        (a part's own ``time_limit`` never outlives the whole call's budget). ``limit`` None or
        0: no limit of the part's own (the parts' default, ``OWN_TIME_LIMIT``), the modifier's
        deadline alone (infinite without one)."""
        if not limit:
            return float("inf") if self.deadline is None else self.deadline
        return time.monotonic() + min(limit, max(0.0, self.time_left()))


class Strategy:
    """Base for segment modifiers. Subclasses set a ``Params`` dataclass and ``modify``; they may
    also name the node evaluator and segmenter they expect. ``register("strategy", NAME)`` sets
    ``name`` (set it yourself for a strategy used without registering it)."""
    name = "strategy"
    node_evaluator = "collision"
    segmenter = "invalid-runs"
    segment_evaluator = "modify-invalid"
    Params: type = None  # a dataclass of documented parameters with defaults

    def __init__(self, params: dict | None = None):
        self.params = make_params(self.Params, params or {}, self.name) if self.Params else None

    def modify(self, segment: Segment, ctx: Context) -> SegmentOutcome:  # pragma: no cover
        raise NotImplementedError


#: the parts' own ``time_limit`` (seconds): by default none (0), so that what a part does depends
#: on the seed alone, never on the machine's speed; the one wall-clock stop is the whole call's
#: budget, and a result it cut says so (``Verdict.reasons``, a stage record's ``cut``)
OWN_TIME_LIMIT = 0.0


def param(default, lo, hi):
    """A part parameter: its default and its inclusive range ``lo..hi``. The range and the type
    (int or float, finite) are checked when settings are made, so no request can ask for
    unbounded work (``max_steps: 2**63``); docs/strategies.md lists every range."""
    return field(default=default, metadata={"range": (lo, hi)})


def check_ranges(p, who: str) -> None:
    """Raise a ValueError naming ``who`` when a field of the params dataclass ``p`` declared with
    ``param`` is of the wrong type or out of its range."""
    import dataclasses
    for f in dataclasses.fields(p):
        if "range" not in f.metadata:
            continue
        lo, hi = f.metadata["range"]
        v = getattr(p, f.name)
        kind = f.type if isinstance(f.type, str) else f.type.__name__
        if kind == "int":
            ok, what = isinstance(v, int) and not isinstance(v, bool), "an integer"
        else:
            ok, what = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v), "a number"
        if not ok or not lo <= v <= hi:
            raise ValueError(f"{who}: {f.name} must be {what} in {_num(lo)}..{_num(hi)}, got {v!r}"[:300])


def _num(x) -> str:
    return f"{x:,}" if isinstance(x, int) else f"{x:g}"


def make_params(cls, given, who: str):
    """``cls(**given)``, with a clear ValueError naming ``who`` for an unknown or bad parameter."""
    import dataclasses
    if not isinstance(given, Mapping):
        raise ValueError(f"{who}: parameters must be a mapping of name to value, got {type(given).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(given) - names
    if unknown:
        raise ValueError(f"{who}: unknown parameter(s) {', '.join(sorted(map(str, unknown)))} "
                         f"(known: {', '.join(sorted(names))})")
    try:
        p = cls(**given)
    except TypeError as e:
        raise ValueError(f"{who}: {e}") from None
    check_ranges(p, who)
    return p


def check_params(params: Mapping) -> None:
    """Validate parameters given per part name (``{"bridge": {...}, "shortcut": {...}}``): every
    name must be a registered part, and its values must fit that part's ``Params``. Raises a
    ValueError saying what is wrong; called once, when settings are made."""
    for name, given in params.items():
        parts = [REGISTRY[k][name] for k in KINDS if name in REGISTRY[k]]
        if not parts:
            known = sorted({n for k in KINDS for n, p in REGISTRY[k].items() if getattr(p, "Params", None)})
            raise ValueError(f"parameters given for {name!r}, which is no part "
                             f"(parts with parameters: {', '.join(known)})")
        for part in parts:
            cls = getattr(part, "Params", None)
            if cls is None:
                if given:
                    raise ValueError(f"{name}: takes no parameters, got {', '.join(sorted(map(str, given)))}")
                continue
            make_params(cls, given, name)


NodeEvaluator = Callable[[np.ndarray, Context], NodeReport]
Segmenter = Callable[[NodeReport, Context], list]
SegmentEvaluator = Callable[[Segment, Context], str]
PathEvaluator = Callable[[Any, Context], Verdict]
