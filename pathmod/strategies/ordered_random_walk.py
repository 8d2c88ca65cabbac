"""Ordered Random Walk: the paper's Random Walk without its back-and-forth motion.

The candidates are found as in Random Walk (section 2.3): for each invalid node, ``d`` random
directions, along each up to ``m`` steps of size ``s``, the first free configuration kept. The
difference is the order: all candidates of the segment are sorted by their progress along the
segment (the fraction of the hint polyline, anchor -> invalid nodes -> anchor, at which their
nearest point lies), and added greedily in that order, each only if its edge from the last added
node is valid and it moves forward. So the result never goes back toward where it came from,
the paper's own diagnosis of its long paths (section 3.2). Unlike the faithful version, the edge
to the first valid node after the segment is checked, and edges are checked at the strict
resolution too, so ``fixed`` is honest.
"""

from __future__ import annotations

import numpy as np

from ..parts import Context, Segment, SegmentOutcome, Strategy, register
from ..path import arc_lengths
from ..standard_parts import anchors
from ..validity.motion import motion_valid
from .random_walk import RandomWalkParams


#: the same d, m, s as the faithful method, so the two compare parameter for parameter
OrderedRandomWalkParams = RandomWalkParams


def _progress(space, poly: np.ndarray, qs: np.ndarray) -> np.ndarray:
    """Arc-length fraction of the nearest point (on a densified ``poly``) to each of ``qs``."""
    dense = [poly[0][None]]
    for a, b in zip(poly[:-1], poly[1:]):
        dense.append(space.interpolate(a, b, np.linspace(0, 1, 9)[1:]))
    dense = np.vstack(dense)
    cum = arc_lengths(dense, space)
    total = cum[-1] if cum[-1] > 0 else 1.0
    return np.array([cum[int(np.argmin(space.distance_many(dense, q)))] / total for q in qs])


@register("strategy", "ordered-random-walk")
class OrderedRandomWalk(Strategy):
    node_evaluator = "collision-and-strict-edges"
    segmenter = "invalid-runs-and-edges"
    Params = OrderedRandomWalkParams

    def modify(self, segment: Segment, ctx: Context) -> SegmentOutcome:
        p, space, checker, states = self.params, ctx.space, ctx.checker, ctx.states
        qa, qb, head, tail = anchors(segment, ctx)
        hint = states[segment.lo:segment.hi]
        if len(hint) == 0 and qa is not None and qb is not None:  # bad edge: walk from its midpoint
            hint = space.interpolate(qa, qb, np.array([0.5]))
        candidates = []
        for node in hint:
            dirs = space.random_directions(ctx.rng, p.directions)
            walks = np.stack([np.stack([space.step(node, d, p.step_size * (k + 1)) for k in range(p.max_steps)])
                              for d in dirs])  # (directions, steps, dim)
            ok = checker.valid_batch(walks.reshape(-1, space.dim)).reshape(p.directions, p.max_steps)
            for i in range(p.directions):
                if ok[i].any():
                    candidates.append(walks[i, int(np.argmax(ok[i]))])
        poly = np.vstack([x[None] for x in ([qa] if qa is not None else []) + list(hint) +
                          ([qb] if qb is not None else [])])
        added, last, last_t = [], qa, -1.0
        if candidates:
            ts = _progress(space, poly, np.array(candidates))
            for t, q in sorted(zip(ts, candidates), key=lambda c: c[0]):
                if t <= last_t:
                    continue  # never step back
                if last is None or motion_valid(checker, last, q):
                    added.append(q)
                    last, last_t = q, t
        fixed = qa is not None and qb is not None and last is not None and motion_valid(checker, last, qb)
        note = f"{len(added)} ordered free node(s) from {len(candidates)} candidate(s) for {len(segment)} invalid"
        if not fixed:
            note += "; the segment is not connected"
        out = np.array(head + added + tail).reshape(-1, space.dim)
        return SegmentOutcome(out, fixed, note)
