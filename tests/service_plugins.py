"""Strategies that misbehave on purpose, loaded into repair-service workers with ``--plugin``:
one ignores its deadline (timeout handling), one kills its process (crash handling)."""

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


@register("strategy", "test-crash")
class Crash(Strategy):

    def modify(self, segment, ctx):
        os._exit(3)
