"""The generic path modifier: five swappable steps, strategies with fallback. See generic.py."""

from .generic import Attempt, ModifierSettings, ModifyResult, apply_strategy, modify
from .parts import (Context, NodeReport, Segment, SegmentOutcome, SegmentReport, Strategy, Verdict, lookup,
                    register)

__all__ = ["Attempt", "ModifierSettings", "ModifyResult", "apply_strategy", "modify", "Context", "NodeReport",
           "Segment", "SegmentOutcome", "SegmentReport", "Strategy", "Verdict", "lookup", "register"]
