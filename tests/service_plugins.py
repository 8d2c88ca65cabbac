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
