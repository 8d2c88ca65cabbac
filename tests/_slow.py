"""A deliberately slow checker on a work clock: MuJoCo's answers (Python loop, no C loop), each
state checked or distance measured costing ``DT`` seconds of ``WORK``, a clock that advances
only with work, so a time budget is tested without timing anything (``work_clock``)."""

from __future__ import annotations

import sys
import time

import numpy as np

from pathmod.validity.fcl_checker import FclChecker
from pathmod.validity.mujoco_checker import MujocoChecker

DT = 1e-3  # work-clock seconds per state checked or measured


class Work:
    done = 0  # states checked or measured since the clock was made

    def __init__(self):
        self.t0 = time.monotonic()

    def monotonic(self) -> float:
        return self.t0 + Work.done * DT

    def __getattr__(self, name):
        return getattr(time, name)


class SlowChecker(MujocoChecker):
    name = "slow"

    def __init__(self, scene, resolution, **kw):
        kw.pop("engine", None)
        super().__init__(scene, resolution, engine="loop", **kw)

    def _collision_free(self, qs):
        Work.done += len(qs)
        return super()._collision_free(qs)

    def _collision_free_one(self, q):
        Work.done += 1
        return super()._collision_free_one(q)

    def distances(self, qs, cap=None):
        Work.done += len(np.atleast_2d(qs))
        return super().distances(qs, cap)


def work_clock(monkeypatch) -> Work:
    """Every pathmod module's ``time`` becomes the work clock (imported first, so each is given it)."""
    import importlib
    for mod in ("pathmod.cli", "pathmod.repair", "pathmod.modifier", "pathmod.budget", "pathmod.quality",
                "pathmod.parts", "pathmod.postprocess", "pathmod.sweep", "pathmod.semantics", "pathmod.stringpull",
                "pathmod.strategies.bridge", "pathmod.strategies.rrt_connect", "pathmod.strategies.random_walk",
                "pathmod.strategies.retraction"):
        importlib.import_module(mod)
    clock = Work()
    Work.done = 0
    for name, mod in list(sys.modules.items()):
        if name.startswith("pathmod") and getattr(mod, "time", None) is time:
            monkeypatch.setattr(mod, "time", clock)
    return clock


class SlowFcl(FclChecker):
    """FCL on exact triangles (slow for real on a robot's meshes), each state it tests costing
    ``DT`` of ``WORK`` (``_collides_now``: valid_batch, first_invalid and is_valid alike), each
    distance measured too, like ``SlowChecker``."""
    name = "slow-fcl"

    def _collides_now(self):
        Work.done += 1
        return super()._collides_now()

    def distances(self, qs, cap=None):
        Work.done += len(np.atleast_2d(qs))
        return super().distances(qs, cap)
