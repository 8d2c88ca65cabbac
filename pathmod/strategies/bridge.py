"""Hint-guided bridge: RRT-Connect between the valid nodes that bound an invalid segment.

(About 550 lines: the planner, its strict check and the attempts that take turns share the
bridge's parameters and deadline; rrt_connect.py holds the trees.)

Kuffner and LaValle's RRT-Connect (ICRA 2000) grows one tree from each anchor and alternates
"extend toward a sample" with "connect the other tree to the new node". Two changes make it a
*repair* method rather than a planner:

- the operator's nodes are the hint: most samples are drawn in a tube around the polyline
  anchor -> invalid nodes -> anchor (at a log-uniform radius, so the tube's width needs no
  tuning per scene), a few uniformly in bounds; before sampling, each tree first tries to
  follow the hint itself (toward the hint nodes in order), which is all it takes when the
  operator was only a little off;
- on jointed robots (joint space) the samples are uniform and no shifted hints are tried by
  default (``joint_uniform_fraction``, ``joint_shift_fraction``): there the operator's path is
  a weak guide (an arm's way around a shelf board leaves any tube around it), and RRT-Connect
  between the anchors was 2-7x cheaper on the three real arms; but uniform in the box of the
  operator's joints first, growing to the bounds (``joint_box_margin``), so that the way around
  an obstacle near the operator's, the short one, is found first;
- an extension that hits an obstacle keeps its last valid part, so the trees creep along
  obstacle surfaces into narrow passages (RRT-Connect's moves are in ``rrt_connect.py``; this
  module is the hint logic around them).

The search checks motions at the checker's resolution alone (``search_checks.Coarse``: early
exit, about a fifth of the states of both grids); the bridge it finds is then verified at the
checker's resolution and at the strict one (``validity.motion``); an edge of it that fails
there is bridged again checking both grids throughout (``search_checks.Strict``), and if that
fails, the whole search runs again that way, so a bridge is valid and strict-valid by
construction either way. Each bridge is bounded by ``max_samples`` (``time_limit`` if set), and
by the modifier's deadline, checks included (a hard stop inside the bridge: a bridge found in
time whose strict check it cuts is returned unverified, ``fixed=False``, for the path's verdict
to judge). If a
bridge fails, the segment is widened over its neighbouring invalid segments (or, at the path's
ends, over more of the valid run) and bridged again, up to ``widen`` times; the segment note
says so. The attempts (the segment, then each widening, on one side alone before both:
``one_sided``) take turns in rounds and grow one tree per anchor they share. A segment that
still cannot be bridged is returned unchanged with ``fixed=False``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..budget import OutOfTime, expired, hard_stop, stop_of
from ..parts import Context, Segment, SegmentOutcome, Strategy, OWN_TIME_LIMIT, param, register
from ..path import arc_lengths, locate
from ..postprocess import greedy_shortcut
from ..space import quat_conj, quat_mul, quat_normalize
from ..standard_parts import anchors, remember
from .retraction import RetractionParams, Retractor
from .rrt_connect import REACHED, TRAPPED, RRTConnect, Tree, dedupe, join
from ..validity.motion import edges_valid, fine_resolution, path_motions_valid
from ..search_checks import Coarse, SparseSearch, Strict, edge_keys
from ..metrics import known_edges_valid


@dataclass(frozen=True)
class BridgeParams:
    max_samples: int = param(2000, 1, 1_000_000)  # samples per bridge attempt (each widening gets a fresh budget)
    # seconds per bridge attempt, 0: none (the default): the sample budget ends a failing attempt,
    # so the result depends on the seed alone; the modifier's budget is the one wall-clock stop
    # (a 20 s limit here made alpha-1.5's repairs differ between a quiet and a loaded machine)
    time_limit: float = param(OWN_TIME_LIMIT, 0, 3600)
    uniform_fraction: float = param(0.1, 0, 1)  # free body (SE(3)): share of samples drawn anywhere in bounds
    shift_fraction: float = param(0.3, 0, 1)  # free body: share of iterations that try the hint shifted as a whole
    # the same two on jointed robots (joint space): by default plain RRT-Connect between the
    # anchors (after following the hint), because there the hint guides less: an arm's way
    # around a shelf board leaves the tube around the operator's joint path, and a rigidly
    # shifted joint path is rarely a fix (docs/strategies.md has the numbers)
    joint_uniform_fraction: float = param(1.0, 0, 1)
    joint_shift_fraction: float = param(0.0, 0, 1)
    # a free body whose checker's contacts are estimates (``Checker.contacts_estimated``: FCL
    # between triangle meshes, the OMPL.app problems): no shifted hints by default. Their
    # contact corrections took 80% of the bridge's time on alpha-1.5 and spirelli (FCL's
    # per-triangle steps for one chain ranged 0.03-41 units), and without corrections a shifted
    # hint was rarely valid; seeds 0-9 with 0 against 0.3: alpha-1.5 7.7k-53k checks per repair
    # against 9.7k-1.27M, spirelli 6 of 10 accepted against 5, Easy and cubicles 7% fewer
    mesh_shift_fraction: float = param(0.0, 0, 1)
    # ... and those uniform samples are drawn in the box spanned by the anchors and the hint,
    # widened by this fraction of each joint's range, its margin doubling every
    # ``joint_box_doubling`` samples until it is the whole bounds (1: the bounds at once): the
    # ways around an obstacle that stay near the operator's are found first, and they are the
    # short ones (arm_shelf: above the board ~2.7 rad, the way under it ~5.5)
    joint_box_margin: float = param(0.15, 0, 1)
    joint_box_doubling: int = param(256, 1, 1_000_000)
    # ... and the first samples in a tighter box still: its margin this fraction of each joint's
    # range, doubling every ``joint_box_first_doubling`` samples until it meets the one above
    # (samples are drawn 32 at a time: with these defaults the first 32 are in the tight box,
    # the rest as before; ``joint_box_margin`` 1 is still the bounds at once). Where a way
    # around stays close to the operator's, the first bridge is then no detour: ur5_cell's URDF
    # joints span 4 pi, so 0.15 of them let the first sample (which joins the trees) lie up to
    # 1.9 rad off the operator's path, and pulling that detour in cost the post-processing
    # 5.5k checks. Seeds 0-19, medians: ur5_cell 12,333 -> 7,737 checks, pusher_table 10,284 ->
    # 8,573, arm_shelf 16,540 -> 15,112, jaco_shelf and two_jacos within 1% (docs/benchmarks.md)
    joint_box_first: float = param(0.03, 0, 1)
    joint_box_first_doubling: int = param(8, 1, 1_000_000)
    # searches per bridge at most, the shortest kept: an arm's ways around an obstacle can differ
    # in length by a factor of two, and shortcutting never moves a path from one to the other;
    # with the box above, a second search on the three real arms never ran (every first one was
    # good enough) and judging the first one cost 3-13% of the checks, so one by default
    tries: int = param(1, 1, 16)  # free body
    joint_tries: int = param(1, 1, 16)  # jointed robots
    # no further search once the bridge, shortcut together with the valid runs beside it, is at
    # most this many times as long as the operator's path over the same stretch (arm_shelf: the
    # short way around the board is about 2x, the long one 3-4x; a first search that is good
    # enough, the common case on jaco_shelf and pusher_table, is the only one)
    good_enough: float = param(2.5, 1, 1000)
    retract: int = param(3, 0, 100)  # contact-guided corrections of a shifted hint (0: none)
    range_fraction: float = param(0.1, 1e-6, 1)  # longest extension, as a fraction of the space's extent
    widen: int = param(3, 0, 100)  # how many times a failing segment may be widened
    # samples a bridge attempt may spend before the wider ones get their turn: the attempts
    # (the segment and each widening) run in rounds, each resuming its search where it stopped
    # with this budget doubled, up to ``max_samples`` each (so none is spent twice: a narrow
    # passage that only a wider segment gets around no longer costs ``max_samples`` per
    # narrower attempt first); ``max_samples`` or more: one attempt after the other
    first_samples: int = param(500, 1, 1_000_000)
    # when every attempt of a segment has spent its ``max_samples`` and none found a bridge,
    # they all go on with twice as many, up to this many times (0: never): only a segment that
    # would fail otherwise spends more (spirelli seed 5's attempts each needed more than 2,000
    # samples; with 8,000 it is bridged), and the time budget still ends the search
    escalate: int = param(2, 0, 10)
    # the widenings on one side of the segment alone before both: the attempts are the segment,
    # then per widening ``w`` the segment widened by ``w`` on its left only, on its right only,
    # and on both sides (False: both sides only, the old order), and attempts with an anchor in
    # common grow one tree there (``_Planner.trees``). A hard segment usually has one anchor in
    # a pocket (spirelli seeds 2, 6, 8: every pair with that anchor failed 3,000-6,000 samples,
    # the pairs without it were bridged in 80-1,300), and widening both sides also moved the
    # good anchor away. Spirelli seeds 0-19, medians: 35,320 -> 23,237 checks a repair
    # (docs/strategies.md)
    one_sided: bool = True
    # after the first round, the open attempts take their turns by the share of their samples
    # their trees reached in one extension, the lowest first (False: in the order above). In
    # a maze of narrow corridors a tree that reaches most of its samples explores a roomy
    # region and has not found the passage: on spirelli, attempts with an anchor in a pocket
    # reached 4-30% of their first 500 samples, and every attempt that won 0.6-1.9% (seeds
    # 0-13). Where the checker's contacts are estimates (``mesh_order_by_reach``: the OMPL.app
    # problems) by default, not elsewhere: in an open scene a tree reaches most samples
    # anyway (gap_wall's winning widening went last every round and lost its draws)
    order_by_reach: bool = False
    mesh_order_by_reach: bool = True
    # when every attempt has spent its ``max_samples``, the segment is first widened further,
    # one more time (the three attempts of that widening, from the first round's budget) up to
    # this many times, before the samples escalate (``mesh_more_widen`` where the checker's
    # contacts are estimates; 0 elsewhere: not measured there). Spirelli seed 27's first hard
    # segment has anchors in pockets at every widening up to 3 (its operator drifted 5-7 units
    # away for 60 nodes); its 10 attempts spent 8,000 samples each and the repair failed (715k
    # checks, the 60 s budget); one widening more, and it is bridged in 12 samples (28k checks)
    more_widen: int = param(0, 0, 100)
    mesh_more_widen: int = param(2, 0, 100)
    # ``first_samples`` where the checker's contacts are estimates (``Checker.contacts_estimated``:
    # FCL between triangle meshes): there a hard segment has up to 10 attempts, and with the
    # order above a smaller first round gets the winner its turn sooner. Spirelli seeds 0-39,
    # median checks a repair 31,890 (500) -> 23,721 (125)
    mesh_first_samples: int = param(125, 1, 1_000_000)
    simplify: bool = True  # shortcut the bridge itself before returning it
    # where post-processing follows (``Context.lazy``), a bridge valid on the checker's grid
    # leaves its strict grid to the check of what the post-processing keeps (``Context.deferred``,
    # as the input's edges do; one that fails there is bridged strictly, ``modifier._strict_fix``):
    # most of a bridge is shortcut away, and its strict check was 4x its checker's grid
    # (ur5_cell: 2.8-6.0k of a bridge's 4.5-8.3k checks, on a detour the shortcuts pull in).
    # Both by default: on the free body the strict grid of every bridge edge was 20-24k of
    # spirelli's 58-70k checks a repair on its easy seeds (docs/strategies.md)
    defer_strict: bool = True  # free body
    joint_defer_strict: bool = True  # jointed robots
    # with that deferral, the search itself probes on the sparse grid (``search_checks.
    # SparseSearch``: every 4x the checker's resolution); its bridge, shortcut on the checker's
    # grid, is checked there (``_deferred``), and an edge that fails is bridged again on both
    # grids (``_strict``). A tree's extensions, most of which end up in no bridge, were 70% of
    # arm_shelf's search checks. Seeds 0-9, medians: arm_shelf 13,706 -> 6,743 checks a repair,
    # jaco_shelf 22,283 -> 15,912, two_jacos 26,460 -> 17,267, pusher_table 6,437 -> 6,131,
    # ur5_cell 5,537 -> 5,293, the same median lengths (docs/strategies.md)
    # free body (SE(3)) too: seeds 0-39, off -> on, median (total) checks a repair: narrow
    # +1.6% (-6.3%), walls -1.8% (-1.0%), hook_rigid -18% (-32%), maze -26% (-29%); the worst
    # seed's hook_rigid 91k -> 18k, maze 40k -> 21k; every repair strict-valid, lengths alike
    # (docs/benchmarks.md; seeds 0-4 alone had shown narrow +8%)
    sparse_search: bool = True
    joint_sparse_search: bool = True  # jointed robots
    # ... but where the checker's contacts are estimates (``Checker.contacts_estimated``: FCL
    # between triangle meshes, the OMPL.app problems) the free body's search probes on a grid
    # this many times sparser than the checker's (1: the checker's own). There a state check is
    # 10-25 us of FCL and most probed motions are thrown away: 8x cut spirelli's checks a repair
    # about in half (seeds 1-4, 6: 36-112k -> 21-46k), Easy and cubicles about unchanged
    # (docs/strategies.md)
    mesh_sparse_factor: float = param(8.0, 1.0, 64.0)


class _Planner:
    def __init__(self, ctx: Context, p: BridgeParams, deadline: float, motions, retractor=None):
        self.ctx, self.p, self.deadline = ctx, p, deadline
        self.space, self.checker = ctx.space, ctx.checker
        self.motions = motions
        self.uniform = p.joint_uniform_fraction if self.space.kind != "se3" else p.uniform_fraction
        self.shift = _shift_fraction(p, self.checker)
        self.rrt = RRTConnect(self.checker, p.range_fraction * self.space.extent, deadline, motions)
        self.spent = 0.0  # seconds this planner has run (``Bridge.modify`` resumes it)
        self.reached = 0  # samples its tree reached in one extension (``Bridge._modify``'s order)
        self.limit = p.max_samples  # samples it may draw (``Bridge.modify``'s rounds escalate it)
        self.extend, self.connect = self.rrt.extend, self.rrt.connect
        # contact-guided corrections of shifted hints, where the checker reports contacts (not
        # needed where no shifted hint is tried)
        self.retractor = retractor if self.shift > 0 else None

    trees = None  # anchor bytes -> Tree, shared by a segment's attempts (``Bridge._advance``)

    def _tree(self, q):
        """The tree rooted at ``q``: the one a segment's earlier attempt grew from the same
        anchor (its nodes are valid on the same grid, found by the same kind of search), or a
        new one."""
        if self.trees is None:
            return Tree(q)
        key = np.asarray(q, float).tobytes()
        if key not in self.trees:
            self.trees[key] = Tree(q)
        return self.trees[key]

    def solve(self, qa, qb, hint: np.ndarray, rng: np.random.Generator) -> tuple[list | None, int]:
        """Nodes strictly between qa and qb (excluded), or None; and the samples used."""
        steps = self.steps(qa, qb, hint, rng)
        try:
            while True:
                next(steps)
        except StopIteration as done:
            return done.value

    def steps(self, qa, qb, hint: np.ndarray, rng: np.random.Generator):
        """``solve`` as a generator: it yields the samples spent before each sample it draws (a
        caller may stop there and resume later, ``Bridge.modify``'s rounds), and returns what
        ``solve`` returns. The deadline is read at each sample (a caller may move it)."""
        if self.motions.valid(qa, qb):
            return [], 0
        ta, tb = self._tree(qa), self._tree(qb)
        # 1. follow the hint: each tree extends toward the hint nodes in order (its own way)
        for tree, other, order in ((ta, tb, hint), (tb, ta, hint[::-1])):
            i = 0
            for h in order:
                status, i = self.extend(tree, h)
                if status == TRAPPED:
                    break
            s2, j = self.connect(other, tree.q[i])
            if s2 == REACHED:
                return join(ta, tb, tree, i, j), 0
        poly = np.vstack([qa[None], hint, qb[None]]) if len(hint) else np.vstack([qa, qb])
        # 2. the hint's interior moved as a whole out of contact (an operator off by an offset);
        # not where shifted hints are not tried at all (joint space, by default)
        if len(hint) and self.shift > 0:
            chain = self._corrected(hint)
            if chain is not None:
                got = self._through(ta, tb, chain)
                if got is not None:
                    return got, 0
        # 3. RRT-Connect with tube sampling around the hint polyline, plus shifted copies of it
        cum = arc_lengths(poly, self.space)
        rmin = max(self.checker.resolution, 1e-9)
        rmax = max(cum[-1], 0.05 * self.space.extent, rmin * 2)
        a, b = ta, tb
        samples, batch, portals = 0, [], []
        while samples < self.limit and time.monotonic() < self.deadline:
            yield samples
            if time.monotonic() >= self.deadline:
                break
            samples += 1
            if rng.random() < self.shift:
                chain = self._shifted(rng, poly, rmin, rmax)
                if chain is not None:
                    portals.append(chain)
                    got = self._through(ta, tb, chain)
                    if got is not None:
                        return got, samples
                continue
            if not batch:
                batch = list(self._samples(rng, poly, cum, rmin, rmax, 32, samples))
            target = batch.pop()
            status, i = self.extend(a, target)
            self.reached += status == REACHED
            if status != TRAPPED:
                s2, j = self.connect(b, a.q[i])
                if s2 == REACHED:
                    return join(ta, tb, a, i, j), samples
                if portals and samples % 8 == 0:  # the trees have grown: try the portals again
                    for chain in portals[-4:]:
                        got = self._through(ta, tb, chain)
                        if got is not None:
                            return got, samples
            a, b = b, a
        return None, samples

    def _uniform(self, rng, poly, n, spent):
        """``n`` uniform samples: in bounds (free body), or in the hint's box with a margin that
        grows with the samples ``spent`` (joints, ``joint_box_margin``)."""
        sp, p = self.space, self.p
        margin = min(p.joint_box_margin * 2.0 ** (spent / p.joint_box_doubling),
                     p.joint_box_first * 2.0 ** (spent / p.joint_box_first_doubling))
        if sp.kind == "se3" or margin >= 1 or p.joint_box_margin >= 1:
            return sp.sample_uniform(rng, n)
        if getattr(self, "_bounds", None) is None:  # the space's, as arrays once per planner
            self._bounds = np.asarray(sp.low, float), np.asarray(sp.high, float)
        low, high = self._bounds
        pad = margin * (high - low)
        return rng.uniform(np.maximum(low, poly.min(axis=0) - pad), np.minimum(high, poly.max(axis=0) + pad),
                           size=(n, sp.dim))

    def _shifted(self, rng, poly, rmin, rmax):
        """The hint polyline moved as a whole by one random displacement across the direction
        of travel (a sloppy operator is often just off by an offset); None unless valid."""
        sp = self.space
        travel = poly[-1] - poly[0]
        dq = perturb(sp, rng, poly[:1], rmin, rmax)[0]
        if sp.kind == "se3":
            dv = dq[:3] - poly[0, :3]
            u = travel[:3] / (np.linalg.norm(travel[:3]) or 1.0)
            dv = dv - (dv @ u) * u
            rot = quat_mul(dq[3:], quat_conj(poly[0, 3:]))  # the world-frame rotation applied
            chain = np.empty_like(poly)
            chain[:, :3] = poly[:, :3] + dv
            chain[:, 3:] = quat_normalize(quat_mul(np.broadcast_to(rot, (len(poly), 4)), poly[:, 3:]))
        else:
            dv = dq - poly[0]
            u = travel / (np.linalg.norm(travel) or 1.0)
            chain = poly + (dv - (dv @ u) * u)
        chain = sp.enforce_bounds(chain)
        return self._corrected(chain)

    def _corrected(self, chain):
        """``chain`` if valid, else up to ``p.retract`` rigid contact corrections of it (None if
        it stays invalid)."""
        if self.retractor is None or self.p.retract == 0:
            return chain if self.motions.chain(chain) else None
        travel = self.retractor.travel_dofs(chain[0], chain[-1])
        return self.retractor.correct(chain, travel, self.p.retract, strict=self.motions.strict)

    def _through(self, ta: Tree, tb: Tree, chain: np.ndarray):
        """Connect tree A to the chain's first node and tree B to its last: a solution or None."""
        sa, ia = self.connect(ta, chain[0])
        if sa != REACHED:
            return None
        sb, ib = self.connect(tb, chain[-1])
        if sb != REACHED:
            return None
        nodes = ta.branch(ia)[1:] + list(chain[1:-1]) + tb.branch(ib)[::-1][:-1]
        return dedupe(nodes)

    def _samples(self, rng, poly, cum, rmin, rmax, n, spent=0):
        sp = self.space
        out = np.empty((n, sp.dim))
        uni = rng.random(n) < self.uniform
        out[uni] = self._uniform(rng, poly, int(uni.sum()), spent)
        k = int((~uni).sum())
        if k:
            # a point on the hint polyline, then a perturbation of log-uniform size
            s = rng.uniform(0, cum[-1], size=k) if cum[-1] > 0 else np.zeros(k)
            idx, t = locate(cum, s)
            bases = np.array([sp.interpolate(poly[ii], poly[ii + 1], tt) for ii, tt in zip(idx, t)])
            out[~uni] = sp.enforce_bounds(perturb(sp, rng, bases, rmin, rmax))
        return out



def _clear_of(seg: Segment, replaced) -> Segment:
    """``seg`` with its start moved back to that of an earlier replacement its first anchor lies
    in (``Context.replaced``): that anchor is no longer on the path, and a bridge from it would
    bring back the input's nodes between the two starts (spirelli seed 0, one-sided widenings:
    a bridge over 97:179 after one over 65:112 left 21 colliding nodes)."""
    for lo, hi in replaced or ():
        if seg.before is not None and lo <= seg.before < hi:
            return Segment(seg.kind, lo, seg.hi, lo - 1 if lo > 0 else None, seg.after)
    return seg


def _on_meshes(checker) -> bool:
    """A free body whose checker's contacts are estimates (``Checker.contacts_estimated``: FCL
    between triangle meshes, the OMPL.app problems): where the ``mesh_*`` parameters apply."""
    return checker.space.kind == "se3" and bool(getattr(checker, "contacts_estimated", False))


def _shift_fraction(p: BridgeParams, checker) -> float:
    """The share of a search's iterations that try the hint shifted as a whole, for this checker."""
    if checker.space.kind != "se3":
        return p.joint_shift_fraction
    return p.mesh_shift_fraction if _on_meshes(checker) else p.shift_fraction


def _strict(ctx: Context, p: BridgeParams, deadline: float, qa, qb, nodes: list, hint,
            retractor=None, proven=None) -> tuple[list | None, int, str]:
    """A coarse search's bridge made valid on both grids: (nodes, samples spent, note). Each
    edge that fails the strict grid is bridged again on its own, checking both grids
    throughout (two nearby valid nodes: usually a few samples); if one of those fails, the
    whole search runs again that way. ``proven``: per edge, already checked valid on the
    checker's grid (only the strict one is left to check there)."""
    checker = ctx.checker
    chain = np.array([qa, *nodes, qb])
    ok = _both_grids(checker, chain, proven)
    remember(ctx, chain, ok)
    if ok.all():
        return nodes, 0, ""
    out, used = [], 0
    if checker.valid_batch(chain).all():
        for k in range(len(chain) - 1):
            if not ok[k]:
                sub, n = _Planner(ctx, p, deadline, Strict(checker)).solve(chain[k], chain[k + 1], chain[k:k], ctx.rng)
                used += n
                if sub is None:
                    break
                out.extend(sub)
            out.append(chain[k + 1])
        else:
            return dedupe(out[:-1]), used, f"{int((~ok).sum())} edge(s) re-bridged on the strict grid"
    again, n = _Planner(ctx, p, deadline, Strict(checker), retractor).solve(qa, qb, hint, ctx.rng)
    return again, used + n, "searched again on both grids"


def _deferred(ctx: Context, qa, qb, nodes: list, proven=None) -> bool:
    """Whether the coarse search's bridge qa -> ``nodes`` -> qb is valid on the checker's grid
    (its nodes, and the edges ``proven`` does not mark as checked there: a search's backed-off
    extensions and the edges its shortcut kept were not walked on their own grid); if so its
    edges go into ``ctx.deferred``, their strict grid left to the check of what is kept."""
    checker = ctx.checker
    chain = np.array([qa, *nodes, qb])
    ok = checker.valid_batch(chain)
    if not ok.all():
        return False
    known = None if proven is None or len(proven) != len(chain) - 1 else np.asarray(proven, bool)
    if not known_edges_valid(checker, chain, ok, known).all():
        return False
    ctx.deferred.update(edge_keys(chain))
    return True


def _both_grids(checker, chain: np.ndarray, proven=None) -> np.ndarray:
    """``path_motions_valid(checker, chain)``, without the checker's grid on the edges ``proven``
    valid there (the same answers, a fifth fewer states on those edges)."""
    if proven is None or len(proven) != len(chain) - 1 or not any(proven):
        return path_motions_valid(checker, chain)
    nodes = checker.valid_batch(chain)
    out = nodes[:-1] & nodes[1:]
    fine = fine_resolution(checker)
    for e in np.flatnonzero(out):
        grids = (fine,) if proven[e] else (checker.resolution, fine)
        out[e] = edges_valid(checker, chain[e:e + 2], grids, nodes[e:e + 2])[0]
    return out


def perturb(space, rng, qs: np.ndarray, rmin: float, rmax: float) -> np.ndarray:
    """Random displacements of log-uniform size in [rmin, rmax], applied to a random subset of
    the configuration's components (SE(3): position and rotation separately; joints: each joint
    kept or not), so that samples that leave most components exactly as the hint had them are
    common: a narrow passage is usually narrow in a few components only."""
    n = len(qs)
    logr = lambda k: np.exp(rng.uniform(np.log(rmin), np.log(rmax), size=k))
    if space.kind == "se3":
        mask = rng.random((n, 2)) < 0.6
        mask[~mask.any(axis=1), rng.integers(2)] = True
        # np.linalg.norm(v, axis=1)'s own formula, without its overhead (the same values)
        v = rng.normal(size=(n, 3))
        v *= (logr(n) * mask[:, 0] / np.sqrt(np.add.reduce(v * v, axis=1)))[:, None]
        w = rng.normal(size=(n, 3))
        w *= (logr(n) * mask[:, 1] / np.sqrt(np.add.reduce(w * w, axis=1)) / space.rotation_weight)[:, None]
        return space.step_many(qs, np.hstack([v, w]))
    mask = rng.random((n, space.dim)) < max(0.5, 1.0 / space.dim)
    g = rng.normal(size=(n, space.dim)) * mask
    norm = np.linalg.norm(g, axis=1)
    norm[norm == 0] = 1.0
    return qs + g * (logr(n) / norm)[:, None]


@dataclass
class _Attempt:
    """One of a segment's bridge attempts (``w`` widenings), its search paused between rounds."""
    w: int
    seg: Segment
    qa: np.ndarray
    qb: np.ndarray
    head: list
    tail: list
    hint: np.ndarray
    runs: tuple
    gen: object = None  # the search (``_Planner.steps``), once started
    planner: object = None
    paused: int = 0  # samples spent when it last paused
    samples: int = 0  # samples spent, once done
    done: bool = False
    trees: dict = None


@register("strategy", "bridge")
class Bridge(Strategy):
    node_evaluator = "collision-and-strict-edges"
    segmenter = "invalid-runs-and-edges"
    Params = BridgeParams

    def modify(self, segment: Segment, ctx: Context) -> SegmentOutcome:
        # the modifier's deadline is a hard stop inside the bridge: a check after it raises
        # OutOfTime, caught where the bridge can keep what it has (below). Without it the checks
        # after a search (the bridge's shortcut, its strict check) ran on: 12.8 s of work past
        # the deadline on jaco_shelf with a 1 ms check, the time kept for the path's verdict
        self._outer = stop_of(ctx.checker)
        with hard_stop(ctx.checker, ctx.deadline):
            try:
                return self._modify(segment, ctx)
            except OutOfTime:  # past the deadline where nothing is kept (the anchors' checks)
                self._cut()
                return SegmentOutcome(ctx.states[segment.lo:segment.hi], False, "out of time; not fixed")

    def _cut(self) -> None:
        """Called on ``OutOfTime`` inside: the repair's own hard stop passes it on (the modifier
        keeps what the other segments got); the bridge's deadline ends the bridge."""
        if expired(self._outer):
            raise

    def _modify(self, segment: Segment, ctx: Context) -> SegmentOutcome:
        p, states = self.params, ctx.states
        invalid = [s for s in ctx.segments if s.kind == "invalid"]  # the modifier's segmentation
        k = next((i for i, s in enumerate(invalid) if (s.lo, s.hi) == (segment.lo, segment.hi)), None)
        notes, used, levels = [], 0, []
        # the attempts: the segment, then each widening (``widen``), each with its own search;
        # with ``one_sided``, each widening on one side alone first (left, right), then both
        seen = set()
        made = self._attempts(segment, self._levels(p), invalid, k, ctx, seen, notes, True)
        if isinstance(made, SegmentOutcome):
            return made
        levels += made
        shared = {}  # anchor -> tree, one for all the attempts from that anchor
        for lv in levels:
            lv.trees = shared
        # rounds: each open attempt's search resumes with the budget, doubled every round, up to
        # ``cap`` samples each (an attempt there is exhausted: it pauses); when every attempt is
        # exhausted or failed, the cap doubles (``escalate`` times) and the rounds go on
        cap = p.max_samples
        mesh = _on_meshes(ctx.checker)
        first = min(p.mesh_first_samples if mesh else p.first_samples, cap)
        budget = first
        by_reach = p.mesh_order_by_reach if mesh else p.order_by_reach
        raised, extra, made = 0, 0, []
        more = p.mesh_more_widen if mesh else p.more_widen
        while True:
            for lv in sorted(levels, key=self._reach) if by_reach else levels:
                if lv.done or (lv.gen is not None and lv.paused >= cap):
                    continue
                if ctx.expired():
                    break  # the open searches stay paused (below)
                found = self._advance(lv, budget, ctx)
                if not lv.done:
                    continue
                used += lv.samples
                if found is not None:
                    nodes, n2, how, verified = found
                    used += n2
                    for other in levels:  # the searches it overtook: exhausted, or paused
                        if other.gen is not None and not other.done:
                            used += other.paused
                            span = f"bridge over {other.seg.lo}:{other.seg.hi}"
                            notes.append(f"{span} failed ({other.paused} samples)" if other.paused >= cap
                                         else f"{span} left after {other.paused} samples")
                    if how:
                        notes.append(how)
                    out = np.array(lv.head + list(nodes) + lv.tail).reshape(-1, ctx.space.dim)
                    note = f"bridged {len(lv.seg)} node(s) with {len(out)} in {lv.samples + n2} sample(s)"
                    if lv.w:
                        notes.append(f"widened to nodes {lv.seg.lo}:{lv.seg.hi}")
                        return SegmentOutcome(out, verified, "; ".join(notes + [note]),
                                              widened_to=(lv.seg.lo, lv.seg.hi))
                    return SegmentOutcome(out, verified, "; ".join(notes + [note]))
                notes.append(f"bridge over {lv.seg.lo}:{lv.seg.hi} failed ({lv.samples} samples)")
            if ctx.expired():
                notes.append("out of time")
                break
            # every attempt failed, or spent what the rounds give it
            spent = all(lv.done or lv.paused >= cap for lv in levels) and (
                budget >= cap or all(lv.done for lv in levels))
            if spent and extra < more:
                while extra < more:  # first wider attempts, from the first round's budget
                    extra += 1
                    w = p.widen + extra
                    made = self._attempts(segment, self._sides(p, w), invalid, k, ctx, seen, notes)
                    if made:
                        break
                if made:
                    for lv in made:
                        lv.trees = shared
                    levels += made
                    notes.append(f"every attempt spent its samples: widened {w} times")
                    budget, made = first, []
                    continue
            if all(lv.done for lv in levels):
                break
            if spent and budget >= cap:
                if raised == p.escalate:
                    break
                raised += 1
                cap *= 2
                notes.append(f"every attempt spent its samples: up to {cap} each")
            budget = min(2 * budget, cap)
        for lv in levels:  # exhausted, or out of time: what the open searches spent
            if not lv.done:
                used += lv.paused
                what = "failed" if lv.paused >= cap else "stopped"
                notes.append(f"bridge over {lv.seg.lo}:{lv.seg.hi} {what} ({lv.paused} samples)")
        return SegmentOutcome(states[segment.lo:segment.hi], False, "; ".join(notes) + "; not fixed")

    def _attempts(self, segment: Segment, pairs, invalid: list, k, ctx: Context, seen: set, notes: list,
                  first: bool = False):
        """The attempts for the widenings ``pairs`` ((left, right) each) not ``seen`` yet; with
        ``first`` (the segment's own attempt is the first pair), the outcome when the segment
        itself has no anchor to bridge from."""
        states, out = ctx.states, []
        for wl, wr in pairs:
            w = max(wl, wr)
            seg = segment if w == 0 else self._widened(segment, invalid, k, wl, wr, len(states))
            if seg is None:
                break
            seg = _clear_of(seg, ctx.replaced)
            w = int((seg.lo, seg.hi) != (segment.lo, segment.hi))  # widened: ``widened_to``
            key = (seg.lo, seg.hi, seg.before, seg.after)
            if key in seen:
                continue  # cannot widen any further on that side
            seen.add(key)
            qa, qb, head, tail = anchors(seg, ctx)
            if qa is None or qb is None:
                which = "start" if qa is None else "goal"
                why = f"no valid {which} to bridge from: the query's {which} is invalid or missing"
                if first and not out:
                    return SegmentOutcome(states[segment.lo:segment.hi], False, why)
                notes.append(f"widening to nodes {seg.lo}:{seg.hi}: {why}")
                continue  # a widening on the other side may still have its anchors
            out.append(_Attempt(w, seg, np.asarray(qa, float), np.asarray(qb, float), head, tail,
                                states[seg.lo:seg.hi], self._runs(seg, invalid, ctx)))
        return out

    @staticmethod
    def _reach(lv: "_Attempt") -> float:
        """The share of its samples attempt ``lv``'s trees reached in one extension (0 before
        it ran)."""
        return lv.planner.reached / lv.paused if lv.planner is not None and lv.paused else 0.0

    def _advance(self, lv: "_Attempt", budget: int, ctx: Context):
        """Run attempt ``lv``'s coarse search until it has spent ``budget`` samples (it pauses, to
        resume in a later round) or ends (``lv.done``). On a solution: the bridge made valid on
        both grids (``_search``'s simplification and further tries, then ``_strict``):
        (nodes, samples spent there, note, True), or None if that failed; the deadline cutting
        those checks: (the search's nodes, samples, note, False), valid on the checker's grid."""
        p = self.params
        if lv.gen is None:
            search = Coarse(ctx.checker)
            sparse = p.joint_sparse_search if ctx.space.kind != "se3" else p.sparse_search
            defer = p.joint_defer_strict if ctx.space.kind != "se3" else p.defer_strict
            mesh = _on_meshes(ctx.checker)
            if defer and ctx.lazy and ctx.deferred is not None:
                if mesh and p.mesh_sparse_factor > 1:
                    search = SparseSearch(ctx.checker, p.mesh_sparse_factor)
                elif sparse:
                    search = SparseSearch(ctx.checker)
            lv.planner = _Planner(ctx, p, ctx.deadline_within(p.time_limit), search,
                                  self._retractor(ctx.checker))
            # the rounds pause it at their cap; the search itself may go as far as they escalate
            lv.planner.limit = p.max_samples * 2 ** p.escalate
            lv.planner.trees = lv.trees
            lv.gen = lv.planner.steps(lv.qa, lv.qb, lv.hint, ctx.rng)
        elif p.time_limit:  # its own time limit counts the time it ran, not the other attempts'
            lv.planner.deadline = lv.planner.rrt.deadline = ctx.deadline_within(max(1e-9, p.time_limit - lv.planner.spent))
        else:
            lv.planner.deadline = lv.planner.rrt.deadline = ctx.deadline_within(None)
        t0 = time.monotonic()
        try:
            while True:
                lv.paused = next(lv.gen)
                if lv.paused >= budget:
                    return None
        except StopIteration as end:
            nodes, lv.samples = end.value
            lv.done = True
        except OutOfTime:  # a check past the deadline: the search is over (stopped, below)
            self._cut()
            nodes = None
        finally:
            lv.planner.spent += time.monotonic() - t0
        if nodes is None and ctx.expired():  # cut by the modifier's deadline: stopped, not failed
            lv.done, lv.paused = False, max(lv.samples, lv.paused)
            return None
        if nodes is None:
            return None
        deadline = ctx.deadline_within(p.time_limit)
        try:
            nodes, n, proven = self._search(ctx, deadline, lv.qa, lv.qb, lv.hint, lv.runs, first=nodes)
        except OutOfTime:  # the search's bridge as it was found, unsimplified
            self._cut()
            n, proven = 0, None
        if nodes is None:
            return None
        defer = p.joint_defer_strict if ctx.space.kind != "se3" else p.defer_strict
        if defer and ctx.lazy and ctx.deferred is not None and _deferred(ctx, lv.qa, lv.qb, nodes, proven):
            return nodes, n, "", True
        try:
            got, n2, how = _strict(ctx, p, deadline, lv.qa, lv.qb, nodes, lv.hint, self._retractor(ctx.checker),
                                   proven)
        except OutOfTime:
            # the bridge is valid on the checker's grid as searched, but its strict check did not
            # finish: kept, not claimed fixed; the path's verdict checks it on both grids
            self._cut()
            return nodes, n, "found on the checker's grid; its strict check cut by the deadline", False
        return None if got is None else (got, n + n2, how, True)

    def _retractor(self, checker):
        """One Retractor (it holds an MjData) per checker for this strategy's run, not one per
        bridge; None if the checker reports no contacts, or where no shifted hint is tried (the
        only user: its MjData cost 0.6 ms a repair on the arms, 3% of it)."""
        if not checker.supports_contacts or _shift_fraction(self.params, checker) <= 0:
            return None
        if getattr(self, "_retr", None) is None or self._retr.checker is not checker:
            self._retr = Retractor(checker, RetractionParams())
        return self._retr

    @staticmethod
    def _runs(seg: Segment, invalid: list, ctx: Context) -> tuple[np.ndarray, np.ndarray]:
        """The path's valid nodes before ``qa`` and after ``qb``, up to the neighbouring invalid
        segments: what the post-processing shortcuts a bridge together with."""
        states = ctx.states
        left = right = states[:0]
        if seg.before is not None:
            lo = max([s.after for s in invalid if s.after is not None and s.after <= seg.before], default=0)
            left = states[lo:seg.before]
        if seg.after is not None:
            hi = min([s.before for s in invalid if s.before is not None and s.before >= seg.after],
                     default=len(states) - 1)
            right = states[seg.after + 1:hi + 1]
        return left, right

    def _search(self, ctx: Context, deadline: float, qa, qb, hint, runs, first=None) -> tuple[list | None, int, list]:
        """The coarse search's bridge (simplified): the shortest of up to ``tries`` searches (free
        body: ``tries``; joints: ``joint_tries``), the samples they used (``first``: the
        nodes the first search found, already run: its samples are not counted here), and per
        edge of qa -> bridge -> qb whether the shortcut checked it on the checker's grid (``_strict``
        then checks only the strict grid there: 20% of its states). A bridge is judged
        by the length of the stretch the post-processing will see (``runs``: the valid nodes
        beside it, greedily shortcut with it), not by its own: where the anchors lie in a
        detour, a bridge that is longer alone can give the shorter path."""
        p, coarse, sp = self.params, Coarse(ctx.checker), ctx.space
        tries = p.joint_tries if sp.kind != "se3" else p.tries
        length = lambda q: float(np.sum(sp.distance_many(q[:-1], q[1:])))
        operator = length(np.vstack([runs[0], qa, hint, qb, runs[1]]))
        best, best_len, used, best_proven = None, np.inf, 0, None
        for t in range(tries):
            if t == 0 and first is not None:
                nodes = first
            else:
                nodes, n = _Planner(ctx, p, deadline, coarse, self._retractor(ctx.checker)).solve(qa, qb, hint, ctx.rng)
                used += n
            if nodes is None:
                break  # the budget is what one search may spend: no second try after a failure
            chain, proven = np.array([qa, *nodes, qb]), []
            if p.simplify:  # the post-processing's greedy shortcut, on the bridge alone
                # on triangle meshes its probes as sparse as the search's (``mesh_sparse_factor``):
                # the jumps they choose are checked on the checker's grid all the same
                mesh = _on_meshes(ctx.checker) and p.mesh_sparse_factor > 1
                chain = greedy_shortcut(chain, ctx.checker, deadline, coarse, proven,
                                        **({"probe_factor": p.mesh_sparse_factor} if mesh else {}))
            proven = proven or None
            if tries == 1:
                return list(chain[1:-1]), used, proven  # nothing to compare it with: no stretch to judge
            whole = length(greedy_shortcut(np.vstack([runs[0], chain, runs[1]]), ctx.checker, deadline, coarse))
            if whole < best_len:
                best, best_len, best_proven = list(chain[1:-1]), whole, proven
            if not nodes or best_len <= p.good_enough * operator:
                break  # the direct motion (nothing is shorter), or short enough
        return best, used, best_proven

    @staticmethod
    def _levels(p: BridgeParams) -> list[tuple[int, int]]:
        """The attempts' widenings (left, right), in the order they take their turns."""
        return [(0, 0)] + [lr for w in range(1, p.widen + 1) for lr in Bridge._sides(p, w)]

    @staticmethod
    def _sides(p: BridgeParams, w: int) -> tuple[tuple[int, int], ...]:
        """Widening ``w``'s attempts, (left, right) each: one side alone, then both
        (``one_sided``), or both only."""
        return ((0, w), (w, 0), (w, w)) if p.one_sided else ((w, w),)

    @staticmethod
    def _widened(segment: Segment, invalid: list, k: int | None, wl: int, wr: int, n: int) -> Segment | None:
        """The segment merged with ``wl`` invalid neighbours before it and ``wr`` after it; where
        there are none, the anchor moves that many times the segment's span further into the
        valid run."""
        span = max(4, (segment.after if segment.after is not None else n) -
                   (segment.before if segment.before is not None else -1))
        if k is None:
            return None
        first, last = invalid[max(0, k - wl)], invalid[min(len(invalid) - 1, k + wr)]
        before, after = first.before, last.after
        if wl and k - wl < 0 and before is not None:  # no more invalid neighbours before: extend into valid nodes
            before = max(0, before - (wl - k) * span)
        if wr and k + wr >= len(invalid) and after is not None:
            after = min(n - 1, after + (k + wr - len(invalid) + 1) * span)
        lo = before + 1 if before is not None else 0
        hi = after if after is not None else n
        return Segment("invalid", lo, hi, before, after)
