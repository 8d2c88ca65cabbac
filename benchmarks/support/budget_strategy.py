"""A strategy that takes the whole budget it is given and changes nothing, for ``pathmod bench
faults``'s repair-queue monopoly: a legal request that uses all the seconds it asked for, as a
hard problem would, so one identity's flood holds the workers as long as the issue 23 probe's
maximum-budget requests did. Loaded into the service's workers as a plugin."""

from __future__ import annotations

import time

from pathmod.parts import SegmentOutcome, Strategy, register


@register("strategy", "bench-use-budget")
class UseBudget(Strategy):

    def modify(self, segment, ctx):
        while ctx.deadline is not None and time.monotonic() < ctx.deadline - 0.01:
            time.sleep(0.01)  # works until the modifier's deadline, as a search that finds nothing
        return SegmentOutcome(ctx.states[segment.lo:segment.hi], False, "used its budget")
