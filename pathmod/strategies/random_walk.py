"""Random Walk (Consuegra et al., section 2.3, Algorithm 2.4), faithful to the text.

Nodes in collision are invalid; an invalid segment carries the last valid node before it and the
first valid node after it. For each invalid node, in path order: draw ``d`` random directions;
along each, walk from the original node up to ``m`` steps of size ``s``; a free configuration is
kept only if its edge to the last node of the modified segment is valid (then stop walking that
direction), otherwise it is dropped and the walk goes on. Up to ``d`` nodes can be added per
invalid node, in direction order, which is where the method's back-and-forth motion (and its
longer paths) come from. The edge from the last added node to the first valid node after the
segment is never checked, so invalid edges can remain: the known weaknesses, kept on purpose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..parts import Context, Segment, SegmentOutcome, Strategy, param, register


@dataclass(frozen=True)
class RandomWalkParams:
    directions: int = param(5, 1, 1000)  # d: random directions per invalid node
    max_steps: int = param(5, 1, 1000)  # m: steps walked along a direction before giving up on it
    step_size: float = param(0.1, 1e-9, 1e6)  # s: length of one step, in the space's distance units


@register("strategy", "random-walk")
class RandomWalk(Strategy):
    node_evaluator = "collision"
    segmenter = "invalid-runs"
    Params = RandomWalkParams

    def modify(self, segment: Segment, ctx: Context) -> SegmentOutcome:
        p, space, checker = self.params, ctx.space, ctx.checker
        states = ctx.states
        last = states[segment.before] if segment.before is not None else None
        added = []
        for i in range(segment.lo, segment.hi):
            node = states[i]
            for direction in space.random_directions(ctx.rng, p.directions):
                if ctx.expired():  # the time budget bounds the walk whatever its parameters
                    break
                q = node
                for _ in range(p.max_steps):
                    q = space.step(q, direction, p.step_size)
                    if not checker.is_valid(q):
                        continue
                    if last is None or checker.edge_valid(last, q, check_ends=False):
                        added.append(q)
                        last = q
                        break
                    # free but not connectable: drop it and walk on
        out = np.array(added).reshape(-1, space.dim)
        fixed = bool(len(out)) or segment.before is not None
        if segment.after is not None:
            end = last if last is not None else None
            fixed = end is not None and checker.edge_valid(end, states[segment.after], check_ends=False)
        note = f"{len(out)} free node(s) for {len(segment)} invalid"
        return SegmentOutcome(out, fixed, note)
