"""Validity checkers: is a configuration, a batch, an edge valid? See ``base.Checker``."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .base import Checker, CheckStats
    from .motion import bisection_order

#: checker kind -> "module:Class"; a new checker is one module plus one line here
CHECKERS = {
    "mujoco": "pathmod.validity.mujoco_checker:MujocoChecker",
    "fcl": "pathmod.validity.fcl_checker:FclChecker",
}


def checker_class(kind: str) -> type[Checker]:
    """The class registered as ``kind`` (its capabilities, e.g. ``threaded``, are class attributes)."""
    import importlib
    if kind not in CHECKERS:
        raise ValueError(f"unknown checker {kind!r} (choose from {', '.join(CHECKERS)})")
    mod, cls = CHECKERS[kind].split(":")
    return getattr(importlib.import_module(mod), cls)


def make_checker(kind: str, scene, resolution: float, **kw) -> Checker:
    return checker_class(kind)(scene, resolution, **kw)


__all__ = ["Checker", "CheckStats", "bisection_order", "make_checker", "checker_class", "CHECKERS"]


def __getattr__(name: str):
    # the checkers' base classes (numpy) on first use: the command line reads CHECKERS without them
    if name in ("Checker", "CheckStats"):
        from . import base
        return getattr(base, name)
    if name == "bisection_order":
        from .motion import bisection_order
        return bisection_order
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
