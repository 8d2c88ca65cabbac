"""The front door: repair a path in a scene, with metrics before and after.

``repair()`` is what the CLI, the repair service and the benchmarks call, so the same inputs and
seed give the same repaired path wherever it runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

import numpy as np

from .budget import HARD, OutOfTime, hard_stop
from .metrics import PathMetrics, end_tolerance, evaluate, join_query
from .modifier import ModifierSettings, ModifyResult, modify
from .path import Path
from .summary import RepairSummary

#: the chain ``pathmod repair`` runs without ``--method`` (docs/strategies.md explains the choice)
DEFAULT_METHODS: tuple[str, ...] = ("bridge",)
#: ``sweep`` last: it certifies the final edges' continuous motion (a no-op for checkers that do
#: not measure distance, the MuJoCo one)
DEFAULT_POSTPROCESS: tuple[str, ...] = ("shortcut", "partial-shortcut", "reduce-vertices", "resample", "sweep")
#: seconds ``pathmod repair`` allows without ``--time-budget`` (the library's default is no
#: limit): far above any built-in scene's repair, short enough that a mistaken job ends
DEFAULT_TIME_BUDGET: float = 60.0


@dataclass
class RepairReport:
    before: PathMetrics
    result: ModifyResult
    input: Path | None = None
    before_checks: int = 0  # what ``before`` cost (the input's metrics, outside the modifier)
    #: the checker the repair used (quality figures use it too) and the budget's hard end
    checker: object = field(default=None, repr=False)
    stop: float | None = None

    @property
    def path(self) -> Path:
        return self.result.path

    @property
    def after(self) -> PathMetrics:
        return self.result.verdict.metrics

    @property
    def accepted(self) -> bool:
        return self.result.accepted

    def quality(self, scene) -> dict:
        """Length, nodes, smoothness (OMPL's) and clearance, before and after (pathmod.quality),
        with the checker the repair used, and within its time budget (a clearance that does not
        fit is None, ``clearance_note`` says why)."""
        from .quality import Clearance, quality
        c = Clearance(scene, checker=self.checker, stop=self.stop)
        return {"before": quality(scene, self.input, c), "after": quality(scene, self.path, c)}

    def summary(self, scene=None) -> RepairSummary:
        """The typed summary (what the service sends and the CLI prints); with ``scene``, also
        the quality figures."""
        s = self.result.summary()
        return RepairSummary(s["accepted"], s["strategy"], self.before, self.after, s["strict_valid"], s["checks"],
                             s["seconds"], tuple(s["reasons"]), tuple(s["attempts"]), tuple(s["postprocess"]),
                             self.quality(scene) if scene is not None else None, self.checks_by_stage())

    def checks_by_stage(self) -> dict:
        """Where the repair's checks went: ``input metrics`` (``before``), then the modifier's
        stages (``ModifyResult.checks_by_stage``)."""
        return {"input metrics": self.before_checks, **self.result.checks_by_stage}


def make_settings(methods=None, params=None, seed: int = 0, time_budget: float | None = None,
                  postprocess=None, path_evaluator: str = "valid") -> ModifierSettings:
    """Settings for ``repair``. Without ``methods``: the default chain and, unless ``postprocess``
    says otherwise, the default post-processing. With explicit ``methods`` nothing is added that
    was not asked for (``--method random-walk`` reproduces the paper, not the paper plus
    shortcutting). Every part name and parameter is validated here (ValueError), including the
    parameters of a part that is not in the chain."""
    if postprocess is None:
        postprocess = DEFAULT_POSTPROCESS if not methods else ()
    return ModifierSettings(strategies=tuple(methods or DEFAULT_METHODS),
                            postprocess=tuple(postprocess),
                            params=MappingProxyType({k: MappingProxyType(dict(v)) if isinstance(v, Mapping) else v
                                                     for k, v in (params or {}).items()}),
                            seed=int(seed), time_budget=time_budget, path_evaluator=path_evaluator)


def settings_to_data(settings: ModifierSettings) -> dict:
    """Validated settings as plain data (lists, dicts, numbers: msgpack- and pickle-safe), to
    send to another process, which rebuilds them with ``settings_from_data(data)``."""
    from dataclasses import fields
    out = {f.name: getattr(settings, f.name) for f in fields(ModifierSettings)}
    out.update(strategies=list(settings.strategies), postprocess=list(settings.postprocess),
               params={k: dict(v) for k, v in settings.params.items()})
    return out


def settings_from_data(data: dict) -> ModifierSettings:
    """``ModifierSettings`` from ``settings_to_data``'s output, checked like any other (a few
    microseconds: a worker rebuilding what its service checked pays that, and nothing built
    from data can skip the checks)."""
    kw = dict(data, strategies=tuple(data["strategies"]), postprocess=tuple(data["postprocess"]),
              params=MappingProxyType({k: MappingProxyType(dict(v)) for k, v in data["params"].items()}))
    return ModifierSettings(**kw)


def _joined_prior(checker, prior: dict, joined, states) -> dict:
    """``prior`` (the answers for ``states``) extended to ``joined``, which is ``states`` with a
    query end added before and/or after: the added nodes and edges checked, the rest reused."""
    from .search_checks import pairs_valid
    head = int(not np.array_equal(joined[0], states[0]))
    tail = len(joined) - len(states) - head
    extra = [0] * head + ([len(joined) - 1] if tail else [])
    nodes = np.concatenate([np.zeros(head, bool), prior["nodes"], np.zeros(tail, bool)])
    nodes[extra] = checker.valid_batch(joined[extra])
    edges = np.concatenate([np.zeros(head, bool), prior["edges"], np.zeros(tail, bool)])
    new = [0] * head + ([len(joined) - 2] if tail else [])
    new = np.array(new, int)
    edges[new] = pairs_valid(checker, joined[new], joined[new + 1], (checker.resolution,))
    return {**prior, "states": joined, "nodes": nodes, "edges": edges}


#: the share of the budget kept for the verdict of the last path at least (the strategies and
#: stages stop before it), and at most (a checker slow enough to need more ends with the hard stop)
RESERVE = (0.05, 0.5)


def unmeasured(path: Path) -> PathMetrics:
    """The metrics of a path whose checks the time budget cut short: length and nodes only."""
    return PathMetrics(path.length(), len(path), None, None, None, None)


def repair(scene, path: Path, settings: ModifierSettings | None = None, checker=None,
           query: str = "scene", started: float | None = None) -> RepairReport:
    """Repair ``path`` in ``scene``.

    query: "scene" repairs toward the scene's start and goal when it has them (the path's own
    ends otherwise); "path" always keeps the path's own first and last nodes as the query (what a
    recorded operator path wants).

    The time budget (``settings.time_budget``) counts from ``started`` (``time.monotonic()``,
    default now; the CLI passes its own start) and bounds everything: the input's metrics, the
    strategies and stages (they stop early enough to leave the verdict of the last path its
    measured cost, ``RESERVE``), the verdicts and the quality figures (``summary``): any check
    after ``HARD`` x the budget ends the work with what it has (``budget.hard_stop``).
    """
    if query not in ("scene", "path"):
        raise ValueError("query must be 'scene' or 'path'")
    grown = scene.covering(path.states)
    if grown is not scene:  # the path leaves model-derived bounds: check in the grown space
        # the same checker class on the grown scene (any Checker, registered in CHECKERS or not)
        scene, checker = grown, type(checker)(grown, checker.resolution) if checker else None
        path = Path(path.states, scene.space, dict(path.metadata))
    checker = checker or scene.checker()
    start = scene.start if query == "scene" else None
    goal = scene.goal if query == "scene" else None
    if len(path) and start is None:
        start, goal = path.states[0], path.states[-1]
    settings = settings or make_settings()
    t0 = time.monotonic() if started is None else started
    budget = settings.time_budget
    stop = None if budget is None else t0 + HARD * budget
    c0, t1, prior = checker.stats.states, time.monotonic(), {}  # the deadlines' clock
    with hard_stop(checker, stop):
        try:
            before = evaluate(path, checker, start, goal, keep=prior)
        except OutOfTime:
            before, prior = unmeasured(path), {}
    before_checks = checker.stats.states - c0
    from .ends import end_problems
    problems = end_problems(scene, checker, start, goal)
    if problems:  # no repair moves a query end: refused at once, the reason says which and why
        from .modifier import ModifyResult
        from .parts import Verdict
        return RepairReport(before, ModifyResult(path, False, [], None, [], Verdict(False, problems, before, None),
                                                 0, 0, 0.0), path, before_checks, checker, stop)
    deadline = None
    if budget is not None:
        # the verdict of the last path costs about what the input's metrics cost, twice (the
        # checker's grid and the strict one, 4x finer): keep that much for it
        per_state = (time.monotonic() - t1) / max(1, before_checks)
        from .resolution import expected_checks
        from .validity.motion import STRICT_FACTOR
        verdict = per_state * (expected_checks(scene.space, path.states, checker.resolution)
                               + expected_checks(scene.space, path.states, checker.resolution / STRICT_FACTOR))
        deadline = t0 + budget - min(max(verdict, RESERVE[0] * budget), RESERVE[1] * budget)
    # ends within the tolerance of the query become exact, by a motion checked like any edge
    joined = join_query(path, start, goal, end_tolerance(scene.space, checker.resolution))
    with hard_stop(checker, stop):
        try:
            if prior and joined is not path and len(path):
                prior = _joined_prior(checker, prior, joined.states, path.states)
        except OutOfTime:
            prior = {}
    result = modify(joined, checker, settings, start, goal, scene=scene, prior=prior or None, deadline=deadline,
                    stop=stop)
    return RepairReport(before, result, path, before_checks, checker, stop)
