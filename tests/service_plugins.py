"""Strategies that misbehave on purpose, loaded into repair-service workers with ``--plugin``:
one ignores its deadline (timeout handling), one allocates too much (the memory limit), one
kills its process (crash handling)."""

import os
import time
from dataclasses import dataclass

from pathmod.parts import SegmentOutcome, Strategy, register


@dataclass(frozen=True)
class SleepParams:
    seconds: float = 5.0


@register("strategy", "test-sleep")
class Sleep(Strategy):
    Params = SleepParams

    def modify(self, segment, ctx):
        time.sleep(self.params.seconds)  # deliberately deaf to ctx.deadline
        return SegmentOutcome(ctx.states[segment.lo:segment.hi], False, "slept")


@dataclass(frozen=True)
class HogParams:
    megabytes: float = 1024.0


@register("strategy", "test-hog")
class Hog(Strategy):
    """Allocates and touches ``megabytes`` (the worker memory limit's test)."""
    Params = HogParams

    def modify(self, segment, ctx):
        import numpy as np
        block = np.ones(int(self.params.megabytes * 2 ** 20 / 8))
        return SegmentOutcome(ctx.states[segment.lo:segment.hi], False, f"held {block.nbytes} bytes")


@register("strategy", "test-crash")
class Crash(Strategy):

    def modify(self, segment, ctx):
        os._exit(3)


@dataclass(frozen=True)
class WorkParams:
    seconds: float = 1.0


@register("strategy", "test-work")
class Work(Strategy):
    """Does ``seconds`` of work per segment (10 ms steps, counted, so a pause does not do any
    of it) and fails if the budget's deadline comes first: a request whose paused seconds were
    charged to its budget cannot finish."""
    Params = WorkParams

    def modify(self, segment, ctx):
        steps = round(self.params.seconds / 0.01)
        for done in range(steps):
            if ctx.deadline is not None and time.monotonic() > ctx.deadline:
                raise ValueError(f"out of budget after {done} of {steps} steps of work")
            time.sleep(0.01)
        return SegmentOutcome(ctx.states[segment.lo:segment.hi], False, "worked")
