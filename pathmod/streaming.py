"""Streaming repair: repair a path while it is being recorded, so little is left at stop.

(About 450 lines: the three stages share the repairer's state, the settled prefix and its
anchors, so they stay one class; string-pulling is its own module, stringpull.py.)

``StreamingRepairer(scene).extend(states)`` takes configurations as they arrive; ``finish()``
returns the repaired path. Three stages run on every batch, each deciding from the nodes alone
(never from how the stream was cut into batches, so the same recording and seed give the same
path however it was fed):

1. **evaluate**: every new node, and the edge into it, at the checker's resolution and the
   strict 4x finer one (``path_motions_valid``).
2. **stretches**: a node that collides, or whose incoming edge is invalid, opens a *stretch*. It
   is finished once the path has been valid again for ``slack``; it is then repaired by the
   generic modifier (``pathmod.modifier.modify``: the strategies and parameters of
   ``pathmod.repair``) on just that sub-path, from the last node already passed on (with the
   ``context`` of valid nodes held back before the stretch: room for the bridge to widen) to the
   stretch's last slack node, both kept as anchors. The sub-path is thinned to ``hint_spacing``
   first (at 1 kHz a recording has hundreds of nodes per checker resolution, and the bridge
   follows its hint node by node). A stretch whose repair fails stays open and is retried with
   twice the slack. Valid nodes are passed on once they are ``context`` behind the newest node.
3. **string-pulling** (``pathmod.stringpull``): the valid chain stage 2 passes on is kept taut
   as it grows; the newest corners are polished by the batch post-processing stages at every
   commit, and the whole path so far every ``prefix_spacing`` of chain (the *prefix polish*: the
   worker's idle time while recording, spent on what batch post-processing does once at the
   end); each edge is checked once by the strict path evaluator.

``finish(goal=None)`` repairs the tail (the open stretch, if any), commits the last node,
polishes the *junction* (the nodes no prefix polish saw and the corner before them; the whole
path after a short recording, one with fewer than ``finish_whole`` prefix polishes, once the
straight motion from its start to its end, repaired like a stretch, has replaced it if shorter:
``finish_chord``) and settles the last edges: a few edges' work on a long recording. A recording that ends
inside an obstacle ends at its last valid node; one that starts inside an obstacle begins at its
first valid node (both are reported, and the result is then not ``accepted``).

Thread safety: ``extend`` and ``finish`` take one lock, so ``finish`` called from another thread
while a stretch is being repaired waits for that repair, then completes the path. The checker
must not be used by other threads meanwhile (checkers are not thread safe); one checker may
serve several repairers in turn (the recorder's live worker shares one per scene): each counts
only the checks its own ``extend`` and ``finish`` made.

Bounds: nodes outside the scene's bounds count as invalid (batch ``repair`` grows the bounds to
cover a path that leaves them; a stream cannot know its extent in advance).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

import numpy as np

from .modifier import modify
from .parts import lookup
from .path import Path, PathError, arc_lengths, validate_states
from .repair import make_settings
from .stringpull import PullSettings, StringPuller, _Buf
from .validity.motion import path_motions_valid


@dataclass(frozen=True)
class StreamingSettings:
    """How the stream is cut and repaired. Lengths are in units of the checker's resolution.

    seed: every stretch repair and post-processing stage derives its RNG from it.
    methods, params: the stretch repairs' strategy chain and every part's parameters (None:
        ``repair``'s default chain).
    probe_spacing: arc length between two string-pulling probes (smaller: shorter, more checks).
    probe_growth: probes are also at least this fraction of the visible stretch apart.
    lookahead: a node found invisible from the anchor commits the farthest visible one only once
        the chain has stayed out of view this long past it (batch shortcut's doubling search
        likewise jumps past a node a tremor or a turn of the body hides; 0: at once).
    prefix_polish, prefix_spacing: the stages run over the whole committed path every
        ``prefix_spacing`` of chain arc length (0: never), with longer searches than the
        per-commit ``polish`` (``pathmod.stringpull.PREFIX_PARAMS``); ``relax`` unwinds the turns
        of the body the anchors keep from a noisy recording.
    context: valid path held back behind the newest node, given to a stretch repair as room to widen.
    slack: valid path needed after a colliding run before its stretch counts as finished.
    hint_spacing: node spacing a stretch is thinned to before it is repaired.
    stretch_time_limit: seconds for one stretch repair (a safety net: the strategies' sample
        budgets normally end a failing repair first).
    stretch_postprocess: stages run on each repaired stretch (with its context and slack) before
        it is passed on: a detour the repair took (a needless roll, say) is straightened while
        the whole stretch is still at hand.
    polish: post-processing stages run on the last ``polish_window`` committed nodes every
        ``polish_every`` commits while recording, and on the junction at ``finish``.
    postprocess: stages run on each piece of the path as it leaves the polish window. ``polish``
        then ``postprocess`` are batch repair's ``DEFAULT_POSTPROCESS``.
    finish_window: ``finish`` polishes the nodes committed since the last prefix polish and this
        many more (3: the corner at the last anchor, which no polish while recording could
        move; 0: no polish at finish).
    finish_whole: after fewer prefix polishes than this (a recording shorter than that many
        ``prefix_spacing`` of chain), ``finish`` polishes the whole path instead: little of it
        was polished with its end known, and it is short, so the work stays bounded.
    finish_chord: when ``finish`` polishes the whole path and it is more than this fraction
        longer than the straight distance from its start to its end, that straight motion is
        first repaired like a stretch (``_chord``) and replaces the path when shorter (None:
        never). Random shortcuts only cut between points of the path they are given, so a path
        that passed an opening with the body turned (the recording's turn) keeps it; the chord's
        repair passes it the short way (OMPL.app Easy: seeds at 1.2-1.7x batch come to 0.7-1.0x).
        A path already about straight (walls' original: 1.7% over) is not worth the repair.
        The chord's repair need not follow the recording: where an obstacle could be passed on
        either side, it may take the other side than the operator did (None keeps the recorded
        route, as batch repair does).
    work_per_node: checks (states) the stream may spend per node of the valid chain (about a
        sample: at 1 kHz, per ms of recording) before optional work is skipped: the polishes, the
        prefix polishes, the edges settled ahead of time and the polish at finish (``pathmod.
        stringpull``; the probes, the stretch repairs and the edges kept are done whatever it
        costs, and counted). 60: two Jacos (12-D, 3-5 us a check) keep up with 0.2-0.35 of a
        core; walls, hook_rigid and arm_shelf spend 3-9 and never meet it (0: no bound).
    finish_reach: the polish at finish works on the junction's nodes within this arc length of
        the end (resolutions; 0: all of them): on two arms three nodes spanned 5,000 resolutions.
    finish_budget: seconds for ``finish``'s polishing and post-processing: a safety net (the
        work is bounded by ``finish_window`` and the last edges; results do not depend on the
        machine's speed unless it runs out). The tail repair and the strict check are not cut; the
        chord's repair has its own ``finish_budget``.
    """
    seed: int = 0
    methods: tuple[str, ...] | None = None
    params: Mapping[str, Mapping] = field(default_factory=lambda: MappingProxyType({}))
    probe_spacing: float = 1.0
    probe_growth: float = 0.1
    lookahead: float = 120.0
    prefix_polish: tuple[str, ...] = ("shortcut", "partial-shortcut", "relax", "reduce-vertices")
    prefix_spacing: float = 100.0
    context: float = 40.0
    slack: float = 20.0
    hint_spacing: float = 1.0
    stretch_time_limit: float = 20.0
    stretch_postprocess: tuple[str, ...] = ("shortcut",)
    polish: tuple[str, ...] = ("shortcut", "partial-shortcut", "reduce-vertices")
    polish_every: int = 1
    polish_window: int = 16
    finish_window: int = 3
    finish_whole: int = 4
    postprocess: tuple[str, ...] = ("resample",)
    finish_budget: float = 0.5
    finish_chord: float | None = 0.1
    work_per_node: float = 60.0
    finish_reach: float = 600.0

    def __post_init__(self):
        if not (self.probe_spacing > 0 and self.probe_growth >= 0 and self.context >= 0 and self.slack > 0
                and self.hint_spacing > 0):
            raise ValueError("streaming needs probe_spacing, slack, hint_spacing > 0 and probe_growth, context >= 0")
        if not self.work_per_node >= 0:
            raise ValueError("streaming needs work_per_node >= 0")
        if not (self.stretch_time_limit > 0 and self.finish_budget >= 0):
            raise ValueError("streaming needs stretch_time_limit > 0 and finish_budget >= 0")
        if self.polish_every < 1 or self.polish_window < 3:
            raise ValueError("streaming needs polish_every >= 1 and polish_window >= 3")
        if not (self.lookahead >= 0 and self.prefix_spacing >= 0 and self.finish_whole >= 0
                and (self.finish_chord is None or self.finish_chord >= 0)):
            raise ValueError("streaming needs lookahead, prefix_spacing, finish_whole, finish_chord >= 0")
        for name in (*self.polish, *self.prefix_polish, *self.postprocess, *self.stretch_postprocess):
            lookup("postprocess", name)
        make_settings(self.methods, self.params)  # unknown strategies and bad parameters fail here


@dataclass
class StreamResult:
    path: Path
    accepted: bool  # strict-valid from the recording's start to its goal, nothing cut off
    strict_valid: bool
    reasons: list[str]
    stretches: list[dict]  # one per stretch repair attempt (raw node span, outcome, seconds)
    nodes_in: int
    stream_seconds: float  # time spent in extend() while recording
    finish_seconds: float  # time finish() took
    metrics: object = None  # PathMetrics of the result
    before: object = None  # PathMetrics of the recording (edges checked at both resolutions, as it streamed)
    checks: int = 0  # validity checks spent (states)
    pulling: dict | None = None  # the string-pulling's counts (StringPuller.stats: work skipped for the bound included)

    def repair_summary(self):
        """As a ``pathmod.summary.RepairSummary`` (what a repair reply carries)."""
        from .metrics import PathMetrics
        from .summary import RepairSummary
        empty = PathMetrics(0.0, 0, 0, 0, 0, False)
        attempt = {"strategy": "streaming", "accepted": self.accepted, "reasons": list(self.reasons),
                   "checks": self.checks, "seconds": self.stream_seconds + self.finish_seconds,
                   "segments": list(self.stretches)}
        return RepairSummary(self.accepted, "streaming" if self.accepted else None, self.before or empty,
                             self.metrics if len(self.path) else None, self.strict_valid, self.checks,
                             self.stream_seconds + self.finish_seconds, tuple(self.reasons), (attempt,))

    def summary(self) -> dict:
        return {"accepted": self.accepted, "strict_valid": self.strict_valid, "reasons": self.reasons,
                "nodes_in": self.nodes_in, "nodes_out": len(self.path), "length": self.path.length(),
                "stream_seconds": self.stream_seconds, "finish_seconds": self.finish_seconds,
                "stretches": self.stretches, "checks": self.checks, "string_pulling": self.pulling}


class StreamingRepairer:
    """See the module docstring. ``checker``: the scene's default checker when None."""

    def __init__(self, scene, settings: StreamingSettings | None = None, checker=None):
        self.scene, self.s = scene, settings or StreamingSettings()
        self.checker = checker or scene.checker()
        self.space = self.checker.space
        res = self.checker.resolution
        self._context, self._slack, self._hint = self.s.context * res, self.s.slack * res, self.s.hint_spacing * res
        dim = self.space.dim
        self._lock = threading.Lock()
        self.repairing = threading.Event()  # set while a stretch is being repaired (for observers)
        # stage 1: the raw stream; per node: valid, "bad" (collides or invalid edge into it), arc length
        self._raw, self._ok, self._bad, self._arc = _Buf(dim), _Buf(0, bool), _Buf(0, bool), _Buf(0)
        self._edge = _Buf(0, bool)  # the edge into each node valid (both resolutions; True for the first)
        self._origin = None  # first valid raw node: the path starts there
        # stage 2: the next raw node to pass on; the open stretch [first bad, last bad + 1, slack]
        self._next = 0
        self._open: list | None = None
        self.stretches: list[dict] = []
        # stage 3
        self._puller = StringPuller(self.checker, PullSettings(
            self.s.probe_spacing * res, self.s.probe_growth, self.s.polish, self.s.polish_every,
            self.s.polish_window, self.s.postprocess, self.s.seed, self.s.lookahead * res, self.s.prefix_polish,
            self.s.prefix_spacing * res, self.s.finish_whole, self.s.finish_chord, self.s.work_per_node,
            self.s.finish_reach * res),
            self.s.params, scene)
        self._final = False  # finish() has started: nodes passed on are not probed one by one
        self._stream_seconds = 0.0
        self._finished: StreamResult | None = None
        self._checks = self._fin0 = 0  # checks of this stream's own calls (the checker may be shared)

    # --- input -------------------------------------------------------------------------
    def extend(self, states) -> None:
        """Take the next configurations (k x dim, or one of dim). Raises ValueError on bad input
        (wrong shape, NaN, not numbers), leaving the stream as it was, and after ``finish``."""
        try:
            q = np.asarray(states)
            q = validate_states(q[None] if q.ndim == 1 and q.size == self.space.dim else q, self.space.dim)
        except (PathError, ValueError, TypeError) as e:
            raise ValueError(f"streaming repair: {e}") from None
        with self._lock:
            if self._finished is not None:
                raise ValueError("streaming repair: extend() after finish()")
            if len(q) == 0:
                return
            t0, c0 = time.perf_counter(), self.checker.stats.states
            try:
                self._evaluate(q)
                self._pass_on()
            finally:
                self._checks += self.checker.stats.states - c0
            self._stream_seconds += time.perf_counter() - t0

    def __len__(self) -> int:
        return self._raw.n

    # --- stage 1 -----------------------------------------------------------------------
    def _evaluate(self, q: np.ndarray) -> None:
        ch, n0 = self.checker, self._raw.n
        nodes = ch.valid_batch(q)
        if n0:
            prev = self._raw.view[-1]
            edges = path_motions_valid(ch, np.vstack([prev[None], q]), np.concatenate([self._ok.view[-1:], nodes]))
            arc = self._arc.view[-1] + np.cumsum(self.space.distance_many(np.vstack([prev[None], q[:-1]]), q))
        else:
            edges = np.concatenate([[True], path_motions_valid(ch, q, nodes)])
            arc = arc_lengths(q, self.space)
        bad = ~nodes | ~edges
        if self._origin is None:
            first = np.flatnonzero(nodes)
            if len(first):  # the path starts at the first valid node (the edge into it is moot)
                self._origin = self._next = n0 + int(first[0])
                bad[first[0]] = False
        self._raw.extend(q)
        self._ok.extend(nodes)
        self._bad.extend(bad)
        self._edge.extend(edges)
        self._arc.extend(arc)

    # --- stage 2 -----------------------------------------------------------------------
    def _pass_on(self, end: int | None = None) -> None:
        """Pass valid nodes on and repair finished stretches, up to raw node ``end`` (exclusive;
        all nodes when None). After ``finish`` started, an open stretch is the tail."""
        if self._origin is None:
            return
        n = self._raw.n if end is None else end
        if self._open is not None and self._open[0] >= n:
            self._open = None  # the stretch was only the colliding end, which was cut off
        bad, arc, final = self._bad.view, self._arc.view, self._final
        while self._next < n:
            if self._open is None:
                if not len(self._puller):  # the origin is passed on at once: the first anchor
                    self._emit(self._raw.view[self._next:self._next + 1])
                    self._next += 1
                    continue
                rest = np.flatnonzero(bad[self._next:n])
                if len(rest):
                    b = self._next + int(rest[0])
                    # the stretch's context is what lies within ``context`` before it, however
                    # much of it was passed on already (which depends on how the stream was cut)
                    hold = int(np.searchsorted(arc[:b], arc[b] - self._context, side="right"))
                    if hold > self._next:
                        self._emit(self._raw.view[self._next:hold])
                        self._next = hold
                    self._open = [b, b + 1, self._slack]
                    continue
                hold = n if final else int(np.searchsorted(arc[:n], arc[n - 1] - self._context, side="right"))
                if hold > self._next:
                    self._emit(self._raw.view[self._next:hold])
                    self._next = hold
                return
            lo, hi, need = self._open
            while True:  # bad nodes before the slack is complete belong to the stretch
                stop = int(np.searchsorted(arc[:n], arc[hi - 1] + need, side="left"))
                rest = np.flatnonzero(bad[hi:min(stop + 1, n)])
                if not len(rest):
                    break
                hi += int(rest[-1]) + 1
            self._open[1] = hi
            if stop >= n and not final:
                return  # not finished yet
            f = min(stop, n - 1)  # at the end, the stretch runs to the last node (a valid one)
            if self._repair(self._next - 1, f, lo, hi):
                self._open, self._next = None, f + 1
            elif final:
                return
            else:
                self._open[2] = 2 * need

    def _emit(self, q: np.ndarray) -> None:
        self._puller.push(q, probe=not self._final)

    def _thin(self, s: int, f: int) -> np.ndarray:
        """Raw nodes ``s..f``: the first at every ``hint_spacing`` of arc length, and the last.
        Edges the thinning makes invalid are found and repaired like any other."""
        arc = self._arc.view[s:f + 1]
        keep = np.searchsorted(arc, np.arange(arc[0], arc[-1], self._hint))
        return self._raw.view[s:f + 1][np.unique(np.concatenate([keep, [len(arc) - 1]]))]

    def _modify(self, states: np.ndarray, seed: int, time_budget: float | None = None):
        settings = make_settings(self.s.methods, self.s.params, seed=seed, postprocess=self.s.stretch_postprocess,
                                 time_budget=time_budget or self.s.stretch_time_limit, path_evaluator="strict")
        sub = Path(states, self.space)
        self.repairing.set()
        try:
            return modify(sub, self.checker, settings, states[0], states[-1], scene=self.scene)
        finally:
            self.repairing.clear()

    def _repair(self, s: int, f: int, lo: int, hi: int) -> bool:
        """Repair raw nodes ``s..f`` (both kept: ``s`` was passed on, ``f`` is valid)."""
        t0 = time.perf_counter()
        states = self._thin(s, f)
        c0 = self.checker.stats.states
        # the stretch's own seed: by where it starts, not by how many came before it
        r = self._modify(states, int(np.random.SeedSequence([self.s.seed, lo]).generate_state(1)[0]))
        self._puller.charge(self.checker.stats.states - c0)  # the stream's work, against its bound
        self.stretches.append({"lo": lo, "hi": hi, "from": s, "to": f, "nodes_in": len(states), "nodes_out": len(r.path),
                               "accepted": r.accepted, "tail": self._final, "seconds": time.perf_counter() - t0})
        if r.accepted:
            self._emit(r.path.states[1:])
        return r.accepted

    # --- stop --------------------------------------------------------------------------
    def finish(self, goal=None) -> StreamResult:
        """Repair the tail, stitch, polish within ``finish_budget``: the repaired path. ``goal``:
        a configuration the path must end at (appended when it differs from the last node). A
        second call returns the same result."""
        with self._lock:
            if self._finished is not None:
                return self._finished
            t0 = time.perf_counter()
        if goal is not None:
            goal = np.asarray(goal, float).reshape(-1)
            if self._raw.n == 0 or self.space.distance(self._raw.view[-1], goal) > 1e-9:
                self.extend(goal)
        with self._lock:
            if self._finished is None:
                self._fin0 = self.checker.stats.states
                self._finished = self._finish()
                self._finished.finish_seconds = time.perf_counter() - t0
            return self._finished

    def _finish(self) -> StreamResult:
        reasons, n = [], self._raw.n
        if n == 0 or self._origin is None:
            reasons.append("empty path" if n == 0 else "no valid node in the recording")
            return self._result(Path(np.zeros((0, self.space.dim)), self.space), reasons, None)
        if self._origin > 0:
            reasons.append(f"the recording starts inside an obstacle: the path starts at its first valid node ({self._origin})")
        end = n
        if not self._ok.view[-1]:
            last = int(np.flatnonzero(self._ok.view)[-1])
            reasons.append(f"the recording ends inside an obstacle: the path ends at its last valid node ({last})")
            end = last + 1
        self._final = True
        self._pass_on(end)
        if self._next < end and not self._repair_whole_tail(end):
            reasons.append("the tail could not be repaired")
            self._emit(self._raw.view[self._next:end])  # kept, so that the result shows where it fails
        path, verdict = self._puller.finish(time.monotonic() + self.s.finish_budget, self.s.finish_window,
                                            None if self.s.finish_chord is None else self._chord)
        return self._result(path, reasons, verdict)

    def _chord(self, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
        """The straight motion a -> b (nodes every ``hint_spacing``) repaired like a stretch: a
        path along the chord, for ``StringPuller.finish`` to weigh against the string (None: the
        repair failed). Its own seed; ``finish_budget`` as a safety net."""
        n = max(1, int(np.ceil(self.space.distance(a, b) / self._hint)))
        hint = self.space.interpolate(a, b, np.arange(n + 1) / n)
        hint[0], hint[-1] = a, b
        r = self._modify(hint, int(np.random.SeedSequence([self.s.seed, 1, 0]).generate_state(1)[0]),
                         self.s.finish_budget)
        return r.path.states if r.accepted else None

    def _repair_whole_tail(self, end: int) -> bool:
        """The tail's repair failed: once more, with the whole path so far as room to widen."""
        t0 = time.perf_counter()
        states = np.vstack([self._puller.stitched(), self._thin(self._next - 1, end - 1)[1:]])
        r = self._modify(states, self.s.seed)
        self.stretches.append({"lo": self._next, "hi": end, "from": 0, "to": end - 1, "nodes_in": len(states),
                               "nodes_out": len(r.path), "accepted": r.accepted, "tail": True, "whole": True,
                               "seconds": time.perf_counter() - t0})
        if r.accepted:
            self._puller.reset(r.path.states)
            self._next = end
        return r.accepted

    def recording_metrics(self):
        """The recording's ``PathMetrics`` from what stage 1 found (its edges checked at both
        resolutions, so an edge only the strict re-check rejects counts as invalid)."""
        from .metrics import PathMetrics
        n = self._raw.n
        if n == 0:
            return PathMetrics(0.0, 0, 0, 0, 0, False)
        ok, edge = self._ok.view, self._edge.view[1:]
        return PathMetrics(float(self._arc.view[-1]), n, int(np.count_nonzero(~ok)), int(np.count_nonzero(~edge)),
                           int(ok[0]) + int(np.count_nonzero(ok[1:] & ~edge)), bool(ok.all() and edge.all()))

    def _result(self, path: Path, reasons: list, verdict) -> StreamResult:
        ok = verdict is not None and verdict.accepted
        return StreamResult(path, ok and not reasons, bool(verdict and verdict.strict_valid),
                            reasons + (verdict.reasons if verdict else []), self.stretches, self._raw.n,
                            self._stream_seconds, 0.0, verdict.metrics if verdict else None,
                            self.recording_metrics(), self._checks + self.checker.stats.states - self._fin0,
                            dict(self._puller.stats))


def stream_repair(scene, states, settings: StreamingSettings | None = None, batch: int = 50, checker=None,
                  goal=None) -> StreamResult:
    """Feed a whole recording through a ``StreamingRepairer`` in batches of ``batch`` nodes (as a
    recorder does while samples arrive) and finish it: for tests and benchmarks."""
    rep = StreamingRepairer(scene, settings, checker)
    states = np.asarray(states, float)
    for i in range(0, len(states), batch):
        rep.extend(states[i:i + batch])
    return rep.finish(goal)
