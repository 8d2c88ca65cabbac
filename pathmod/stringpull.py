"""Incremental string-pulling: a valid chain of configurations in, a short path out, as it grows.

(About 470 lines: the probes, the polishes, the work bound and the settled edges share the
chain, its anchors and its settled edges, so they stay one class.)

``StringPuller.push(nodes)`` takes the next nodes of a chain whose every edge is valid (at the
checker's resolution and the strict one); the puller keeps only the nodes a taut string would
touch, without waiting for the chain to end:

- **probes**: every ``probe_spacing`` of arc length (and at least ``probe_growth`` of the
  stretch visible so far, since a probe's cost grows with it), the straight motion from the last
  committed node (the anchor) to the newest node is checked on the checker's grid (the strict
  grid once, on the edge a commit keeps: a commit whose edge fails it stops at the farthest node
  whose edge passes). When it fails, a bisection finds the farthest node still visible, which is
  committed and becomes the anchor: batch ``shortcut``'s greedy pass, one probe at a time. A
  failed probe commits only once the chain has stayed out of view for ``lookahead`` (a hidden
  node is jumped over, as the greedy pass's doubling search does);
- **polish**: every ``polish_every`` commits, the ``polish`` stages (batch ``shortcut`` and
  ``reduce-vertices``, registered post-processing stages run as they are) rework the last
  ``polish_window`` committed nodes, their first node and the anchor fixed;
- **prefix polish**: every ``prefix_spacing`` of chain arc length, the farthest visible node is
  committed and the ``prefix_polish`` stages (with ``relax``, and longer searches:
  ``PREFIX_PARAMS``) rework the whole committed path, the start and the anchor fixed;
- **the work bound**: a polish, a prefix polish and an edge settled ahead of time are optional:
  each runs only while the checks spent (this puller's and what was ``charge``d to it: a
  stream's stretch repairs) are within ``work_per_node`` per chain node so far (a count of nodes
  and checks, never of seconds). The polish stages probe on the checker's grid and check nothing
  they keep; the settling of the edges they make checks them (a failure runs the stages again,
  checking everything, with the same draws);
- **settle**: each edge between committed nodes goes through the ``postprocess`` stages
  (``resample``, on the edge as a two-node path) and the ``strict`` path evaluator once,
  remembered by its two nodes; so is the edge from the anchor to the last visible probe, ahead
  of time, since that is where the path ends if the chain stops now.

``finish(deadline)`` commits that last visible node and the chain's last node, polishes the
junction (the nodes committed since the last prefix polish and ``polish`` (3) more, those within
``finish_reach`` of the end; none when out of credit; the whole path when fewer than
``finish_whole`` prefix polishes were due, after weighing it against the
``chord`` the caller repairs from its start to its end), settles the edges left and returns the path with
a verdict combined from its edges' (a path is strict-valid exactly when every edge, as a two-node
path, is; the whole path is evaluated again only if an edge failed). The work left at the end is
about the junction's few edges, not the path. Every decision depends on the nodes alone, never on how
they were split into pushes; the stages' time limits are safety nets only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from . import builtins  # noqa: F401  (the post-processing stages and path evaluators it runs by name)
from .metrics import PathMetrics
from .parts import Context, Verdict, lookup
from .path import Path, arc_lengths
from .validity.motion import edge_valid, motion_valid, quick_then_full


POLISH_PARAMS = {"shortcut": {"max_steps": 30, "max_empty_steps": 10},
                 "partial-shortcut": {"max_steps": 30, "max_empty_steps": 10},
                 # each settled edge is checked by the strict evaluator right after (and kept
                 # unsplit if that fails): checking every part first would do the work twice
                 "resample": {"check_splits": False}}
# the prefix polish runs every ``prefix_spacing`` of chain over the whole committed path: longer
# searches, as batch post-processing's (run once over the whole path)
PREFIX_PARAMS = {"shortcut": {"max_steps": 100, "max_empty_steps": 20},
                 "partial-shortcut": {"max_steps": 100, "max_empty_steps": 30}}


@dataclass(frozen=True)
class PullSettings:
    """probe_spacing, lookahead, prefix_spacing: space distance units; the rest as in
    ``StreamingSettings``."""
    probe_spacing: float
    probe_growth: float = 0.1
    polish: tuple[str, ...] = ("shortcut", "partial-shortcut", "reduce-vertices")
    polish_every: int = 1
    polish_window: int = 16
    postprocess: tuple[str, ...] = ("resample",)
    seed: int = 0
    lookahead: float = 0.0
    prefix_polish: tuple[str, ...] = ("shortcut", "partial-shortcut", "reduce-vertices")
    prefix_spacing: float = 0.0
    finish_whole: int = 4
    chord_excess: float | None = 0.1  # StreamingSettings.finish_chord
    work_per_node: float = 0.0  # StreamingSettings.work_per_node (0: no bound)
    finish_reach: float = 0.0  # StreamingSettings.finish_reach, in space distance units (0: no bound)


class _Buf:
    """A growing array of rows (amortised appends)."""

    def __init__(self, width: int = 0, dtype=float):
        self.a = np.empty((1024, width) if width else 1024, dtype)
        self.n = 0

    def extend(self, rows) -> None:
        k = len(rows)
        if self.n + k > len(self.a):
            grown = np.empty((max(2 * len(self.a), self.n + k),) + self.a.shape[1:], self.a.dtype)
            grown[:self.n] = self.a[:self.n]
            self.a = grown
        self.a[self.n:self.n + k] = rows
        self.n += k

    @property
    def view(self) -> np.ndarray:
        return self.a[:self.n]


class StringPuller:
    """See the module docstring. ``params``: per stage name, that stage's parameters."""

    def __init__(self, checker, settings: PullSettings, params=None, scene=None):
        self.checker, self.s, self.scene = checker, settings, scene
        self.space = checker.space
        # the polish runs after every commit, on a few nodes: a short random search each time does
        # what batch's long one does once (the user's parameters for a stage replace these)
        self.params = {**POLISH_PARAMS, **(params or {})}
        self.prefix_params = {**PREFIX_PARAMS, **(params or {})}
        self._chain, self._arc = _Buf(self.space.dim), _Buf()
        self._committed: list[int] = []  # indices into the chain: the anchors
        self._good = 0  # farthest chain index known visible from the last anchor
        self._bad = None  # first chain index past _good found invisible from the anchor (None: none yet)
        self._next_probe = 0.0  # arc length at which the next probe is due
        self._nodes: list[np.ndarray] = []  # the committed nodes, polished (ends at the anchor)
        self._settled: dict[bytes, tuple] = {}  # edge (its two nodes) -> (inserted nodes, verdict)
        self._provisional = None  # (key, settled) of the edge from the anchor to the last visible probe
        self._fresh = self._polishes = 0
        self._prefix_arc = 0.0  # chain arc length at the last prefix polish (run or skipped)
        self._prefix_due = 0  # prefix polishes due so far, run or skipped for want of credit
        self._since_prefix = 0  # commits since the last prefix polish (the junction at the end)
        # the work bound (``work_per_node``): checks (states) spent by this puller's own calls and
        # charged to it (``charge``), counted at the decisions; _mark: the checker's count when
        # last counted
        self._spent, self._mark = 0, checker.stats.states
        self.stats = {"probes": 0, "commits": 0, "polishes": 0, "prefix_polishes": 0, "settled": 0,
                      "chords": 0, "skipped_polishes": 0, "skipped_prefix": 0, "skipped_provisional": 0, "strict_reruns": 0,
                      "checks": 0}

    def __len__(self) -> int:
        return self._chain.n

    # --- the work bound ----------------------------------------------------------------
    def charge(self, checks: int) -> None:
        """Count ``checks`` made for this chain elsewhere (a stretch's repair) against its credit."""
        self._spent += int(checks)

    def _count(self) -> None:
        now = self.checker.stats.states
        self._spent += now - self._mark
        self._mark = now

    def _credit(self, j: int) -> bool:
        """Whether optional work (a polish, a prefix polish, an edge settled ahead of time) may
        run at chain node ``j``: the checks spent so far are within ``work_per_node`` per node
        up to ``j``. A count of nodes, not of seconds, so decisions depend on the nodes alone;
        at 1 kHz a node is about a sample, so the bound is checks per second of recording: the
        string-pulling keeps up with the operator on a scene whose checks are slow and whose
        path is long in resolution steps (two 6-DOF arms), while a scene that spends less
        never meets it."""
        if not self.s.work_per_node:
            return True
        self._count()
        return self._spent <= self.s.work_per_node * (j + 1)

    # --- growth ------------------------------------------------------------------------
    def push(self, q: np.ndarray, probe: bool = True) -> None:
        """Append chain nodes (the edge from the previous node must be valid). ``probe=False``
        appends without probing (at the end, ``finish`` probes once for all of them)."""
        if not len(q):
            return
        self._mark = self.checker.stats.states  # checks between calls are not this puller's
        try:
            self._push(q, probe)
        finally:
            self._count()
            self.stats["checks"] = self._spent

    def _push(self, q: np.ndarray, probe: bool) -> None:
        if self._chain.n:
            d = self.space.distance_many(np.vstack([self._chain.view[-1][None], q[:-1]]), q)
            arc = self._arc.view[-1] + np.cumsum(d)
        else:
            arc = arc_lengths(q, self.space)
            self._committed, self._nodes = [0], [q[0].copy()]
            self._next_probe = self.s.probe_spacing
        self._chain.extend(q)
        self._arc.extend(arc)
        carc, c = self._arc.view, self._chain.view
        while probe:
            j = int(np.searchsorted(carc, self._next_probe, side="left"))
            if j >= self._chain.n:
                break
            self._probe(j)
            if self.s.prefix_spacing and carc[j] - self._prefix_arc >= self.s.prefix_spacing:
                self._prefix_due += 1
                if self._credit(j):
                    self._polish_prefix(j)
                else:  # skipped, not put off: the next one is due a prefix_spacing on
                    self._prefix_arc = float(carc[j])
                    self.stats["skipped_prefix"] += 1
            a = self._committed[-1]
            if self._good > a + 1 and self._good == j:  # settled ahead of time: at the end, finish()
                if self._credit(j):  # commits it (the edge is ready)
                    key = c[a].tobytes() + c[j].tobytes()
                    self._provisional = (key, self._settle_edge(c[a], c[j], None))
                else:
                    self.stats["skipped_provisional"] += 1
            # where a probe fails the bisection finds the farthest visible node all the same, so
            # probes may thin out as the visible stretch (and each probe's cost) grows
            span = carc[j] - carc[self._committed[-1]]
            self._next_probe = carc[j] + max(self.s.probe_spacing, self.s.probe_growth * span)

    def _probe(self, j: int, lookahead: float | None = None) -> None:
        """Probe chain node ``j`` from the anchor. A node found invisible does not commit at once:
        the chain may come back into view (a tremor's twist, a noisy rotation), as batch
        ``shortcut``'s doubling search jumps past such nodes. Only once the chain has stayed out
        of view for ``lookahead`` of arc length past the first invisible node is the farthest
        visible node (bisected between the last visible probe and the invisible one after it)
        committed; the newest node is then probed again from the new anchor. ``lookahead`` 0 (the
        end of the chain): commit until ``j`` is visible."""
        ch, c, carc = self.checker, self._chain.view, self._arc.view
        lookahead = self.s.lookahead if lookahead is None else lookahead
        while True:
            a = self._committed[-1]
            self.stats["probes"] += 1
            if j <= self._good or j == a + 1 or self._sees(c[a], c[j]):
                self._good, self._bad = max(self._good, j), None
                return
            if self._bad is None:
                self._bad = j
            if carc[j] - carc[self._bad] < lookahead:
                return
            self._commit(self._bisect(self._bad))

    def _sees(self, a, b) -> bool:
        """The motion between two chain nodes (both valid) on the checker's grid: a probe. The
        strict grid too cost 4x the states on every passing probe, and most pass (the visible
        stretch grows); the commit checks it once (on two arms, strict probes spent 8-19% more
        checks in all, and 2-7x the CPU at stop)."""
        return edge_valid(self.checker, a, b, check_ends=False)

    def _bisect(self, bad: int, strict: bool = False) -> int:
        """The farthest node before ``bad`` visible from the anchor (on the checker's grid), from
        the last visible probe; ``strict``: on both grids, from the node after the anchor."""
        ch, c = self.checker, self._chain.view
        a = self._committed[-1]
        good = a + 1 if strict else max(self._good, a + 1)
        while bad - good > 1:
            mid = (good + bad) // 2
            if (quick_then_full(ch, c[a], c[mid]) if strict else self._sees(c[a], c[mid])):
                good = mid
            else:
                bad = mid
        return good

    def _commit(self, i: int, polish: bool = True) -> None:
        """Commit chain node ``i``, or, when the edge from the anchor to it fails the strict grid
        (the probes only checked the checker's), the farthest node before it whose edge passes."""
        a = self._committed[-1]
        c = self._chain.view
        if i > a + 1:
            p = self._provisional
            ready = p is not None and p[0] == c[a].tobytes() + c[i].tobytes() and p[1][1].accepted
            if not ready and not motion_valid(self.checker, c[a], c[i]):
                i = self._bisect(i, strict=True)
        self._committed.append(i)
        self._good, self._bad = i, None
        self._nodes.append(self._chain.view[i].copy())
        self._since_prefix += 1
        self.stats["commits"] += 1
        self._fresh += 1
        if polish:
            if self._fresh >= self.s.polish_every:
                if self._credit(i):
                    self._polish()
                else:
                    self._fresh = 0
                    self.stats["skipped_polishes"] += 1
            self._settle()

    def _ctx(self, rng_key: list, start, goal, deadline, name: str, params=None) -> Context:
        return Context(self.checker, np.random.default_rng([self.s.seed, *rng_key]), start, goal, deadline,
                       dict((params or self.params).get(name, {})), scene=self.scene)

    def _polish(self, deadline: float | None = None, window: int | None = None, stages=None, params=None,
                key: int = 2000, rounds: int = 1) -> None:
        """The ``polish`` stages on the last ``window`` (``polish_window``) committed nodes; their
        first and last node stay where they are (the nodes before and the anchor do not move).
        ``rounds``: run the stages again while a round shortens the piece by 0.1% or more (a
        shortcut may only show once reduce-vertices has dropped the nodes beside it)."""
        self._fresh = 0
        w = np.array(self._nodes[-(window or self.s.polish_window):])
        if len(w) < 3:
            return
        # the stages probe on the checker's grid alone and check nothing they keep: each edge
        # they make is settled next (resampled, then both grids) all the same, so checking it
        # first too did that work twice. An edge that fails its settling: the stages run again
        # checking everything, with the same draws (``postprocess._lazily``, for the puller)
        p = self._stages(w, stages, params, key, rounds, deadline, coarse=True)
        fresh = self._verify(p.states, deadline)
        if fresh is None:
            self.stats["strict_reruns"] += 1
            p = self._stages(w, stages, params, key, rounds, deadline, coarse=False)
        else:
            self._settled.update(fresh)
        self._polishes += 1
        self.stats["polishes"] += 1
        self._nodes[-len(w):] = list(p.states)

    def _stages(self, w, stages, params, key, rounds, deadline, coarse: bool) -> Path:
        p = Path(w, self.space)
        for r in range(rounds):
            before = p.length()
            for k, name in enumerate(stages or self.s.polish):
                ctx = self._ctx([key + k, self._polishes, r], w[0], w[-1], deadline, name, params)
                ctx.coarse = coarse
                p = lookup("postprocess", name)(p, ctx)
            if len(p) < 3 or p.length() > before * (1 - 1e-3) or (deadline is not None and time.monotonic() > deadline):
                break
        return p

    def _verify(self, q: np.ndarray, deadline) -> dict | None:
        """The edges of ``q`` not settled yet, settled ({key: settled}); None once one fails."""
        out = {}
        for a, b in zip(q[:-1], q[1:]):
            key = a.tobytes() + b.tobytes()
            if key in self._settled or key in out:
                continue
            if self._provisional and self._provisional[0] == key:
                # the edge to the last visible probe, settled ahead of time on the probes' grid
                # alone: kept only if it passed its settling (a polish that joined the anchor to
                # that node over a failed one went on to the final path, which the verdict
                # rejected: a streamed Walls recording with bridge.sparse_search on)
                if self._provisional[1][1].accepted:
                    continue
                return None
            got = self._settle_edge(a, b, deadline)
            if not got[1].accepted:
                return None
            out[key] = got
        return out

    def _polish_prefix(self, j: int) -> None:
        """Commit the farthest visible node (so that the path up to the newest probe ``j`` can be
        polished), then the ``prefix_polish`` stages on every committed node (the first and the
        anchor fixed): the whole path so far, while the chain grows."""
        self._prefix_arc = float(self._arc.view[j])
        if self._good > self._committed[-1]:
            self._commit(self._good)
        self.stats["prefix_polishes"] += 1
        self._polish(None, len(self._nodes), self.s.prefix_polish, self.prefix_params, key=3000, rounds=3)
        self._since_prefix = 0
        self._settle()

    def _settle(self, deadline: float | None = None) -> None:
        """Post-process and check each edge between committed nodes that has not been yet
        (remembered by its two nodes, so an edge a polish left alone is not done twice)."""
        done = {}
        for a, b in zip(self._nodes[:-1], self._nodes[1:]):
            key = a.tobytes() + b.tobytes()
            got = self._settled.get(key)
            if got is None and self._provisional and self._provisional[0] == key:
                got = self._provisional[1]
            done[key] = got or self._settle_edge(a, b, deadline)
        self._settled = done

    def _settle_edge(self, a, b, deadline) -> tuple[np.ndarray, Verdict]:
        """The ``postprocess`` stages on the edge a -> b (as a two-node path), then the strict
        path evaluator on the result: (nodes inserted between a and b, verdict)."""
        piece = out = Path(np.array([a, b]), self.space)
        for k, name in enumerate(self.s.postprocess):
            out = lookup("postprocess", name)(out, self._ctx([1000 + k], a, b, deadline, name))
        strict = lookup("path_evaluator", "strict")
        ctx = self._ctx([0], a, b, None, "")
        v = strict(out, ctx)
        if not v.accepted and out is not piece:  # a stage broke it (it should not): as it was
            out, v = piece, strict(piece, ctx)
        self.stats["settled"] += 1
        return out.states[1:-1], v

    def stitched(self) -> np.ndarray:
        """The committed nodes so far (without the post-processing of their edges)."""
        return np.array(self._nodes)

    # --- end ---------------------------------------------------------------------------
    def finish(self, deadline: float | None = None, polish: int = 0, chord=None) -> tuple[Path, Verdict]:
        """Commit the last node, settle the edges left (stages stop at ``deadline``): the path
        and its strict verdict (combined from the edges'; the whole path is evaluated again only
        when an edge failed). ``polish``: first polish the last ``polish`` nodes (if 3 or more:
        the corner at the last anchor, which no polish so far could move). ``chord``: when the
        whole path is polished, ``chord(first, last)`` may return a valid path between the two
        (the straight motion repaired); it replaces the committed nodes when it is shorter."""
        if not self._chain.n:
            empty = Path(np.zeros((0, self.space.dim)), self.space)
            return empty, Verdict(False, ["empty path"], PathMetrics(0.0, 0, 0, 0, 0, False), False)
        self._mark = self.checker.stats.states
        try:
            return self._finish(deadline, polish, chord)
        finally:
            self._count()
            self.stats["checks"] = self._spent

    def _finish(self, deadline, polish, chord) -> tuple[Path, Verdict]:
        last = self._chain.n - 1
        if self._good > self._committed[-1] + 1 and last > self._good:
            self._commit(self._good, polish=False)  # its edge was settled ahead of time
        while last > self._committed[-1]:  # (a commit that fails the strict grid stops short)
            self._probe(last, lookahead=0.0)  # nothing comes after it: make it visible
            self._commit(last, polish=False)
        if polish >= 3 and not self._credit(last):
            self.stats["skipped_polishes"] += 1  # out of credit: the edges are settled as they are
        elif polish >= 3:
            # the junction: the nodes no prefix polish saw and the corner before them; the whole
            # path after a short recording (fewer than ``finish_whole`` prefix polishes: most of
            # it was never polished with its end known, and it is short: fewer than that many
            # prefix_spacing of chain), in rounds while they gain (reduce-vertices leaves a few
            # long edges whose corners the next round's shortcuts cut)
            if self._prefix_due < self.s.finish_whole:
                t0 = time.monotonic()
                self._try_chord(chord)
                if deadline is not None:  # the chord's repair has its own safety net
                    deadline += time.monotonic() - t0
                self._polish(deadline, len(self._nodes), rounds=6)
            else:
                self._polish(deadline, self._junction(min(self.s.polish_window, polish + self._since_prefix)))
        self._settle(deadline)
        parts = [self._nodes[0][None]]
        verdicts = []
        for a, b in zip(self._nodes[:-1], self._nodes[1:]):
            inner, v = self._settled[a.tobytes() + b.tobytes()]
            parts += [inner, b[None]]
            verdicts.append(v)
        path = Path(np.concatenate(parts), self.space)
        if all(v.accepted for v in verdicts):
            m = PathMetrics(path.length(), len(path), 0, 0, 1, True)
            return path, Verdict(True, [], m, all(v.strict_valid for v in verdicts))
        ctx = self._ctx([0], path.states[0], path.states[-1], None, "")
        return path, lookup("path_evaluator", "strict")(path, ctx)

    def _junction(self, window: int) -> int:
        """Of the last ``window`` committed nodes, how many lie within ``finish_reach`` of the
        path's end: the polish at stop works on them, so its cost is bounded by arc length, not
        by nodes (on two arms, three nodes spanned 5,000 resolution steps: 150 ms of checks)."""
        if not self.s.finish_reach:
            return window
        tail = np.array(self._nodes[-window:])
        back = arc_lengths(tail[::-1], self.space)  # from the end
        return int(np.searchsorted(back, self.s.finish_reach, side="right"))

    def _try_chord(self, chord) -> None:
        """The committed nodes replaced by ``chord(first, last)`` when that is shorter (asked only
        when they are more than ``chord_excess`` longer than the straight distance). The random
        shortcuts only ever cut between points of the path they are given, so a path whose
        recording passed an opening with the body turned keeps its turn (OMPL.app Easy: 1.5-1.7x
        batch's length whatever the draws); the straight motion from the start to the end,
        repaired, follows the chord instead (2-3% over the shortest on Easy, every seed)."""
        a, b = self._nodes[0], self._nodes[-1]
        length = arc_lengths(np.array(self._nodes), self.space)[-1]
        if (chord is None or self.s.chord_excess is None or len(self._nodes) < 3
                or length <= (1 + self.s.chord_excess) * self.space.distance(a, b)):
            return
        c = chord(a, b)
        if c is None or len(c) < 2:
            return
        c = np.array(c, float)
        if self.space.distance(c[0], a) > 1e-9 or self.space.distance(c[-1], b) > 1e-9:
            return
        c[0], c[-1] = a, b  # the anchors, bit for bit (their edges are looked up by their bytes)
        if arc_lengths(c, self.space)[-1] < length:
            self._nodes = list(c)
            self.stats["chords"] += 1

    def reset(self, nodes: np.ndarray) -> None:
        """Start again from a valid path (kept as it is: every node committed)."""
        self.__init__(self.checker, self.s, self.params, self.scene)
        self.push(nodes, probe=False)
        for i in range(1, len(nodes)):
            self._commit(i, polish=False)
