"""A validity checker written exactly as docs/extending.md says: a ``Checker`` subclass with one
method, no contacts. Tests use it to prove that strategies do not assume more than that."""

import mujoco
import numpy as np

from pathmod.validity.base import Checker


class PlainChecker(Checker):
    name = "plain"

    def __init__(self, scene, resolution, **kw):
        super().__init__(scene.space, resolution)
        self.scene, self.data = scene, mujoco.MjData(scene.model)  # the scene's own model

    def _collision_free(self, qs):  # (n, dim) in-bounds configurations -> (n,) bool
        out = np.empty(len(qs), bool)
        for i, q in enumerate(qs):
            self.data.qpos[:] = self.scene.full_qpos(q)
            mujoco.mj_kinematics(self.scene.model, self.data)
            mujoco.mj_collision(self.scene.model, self.data)
            out[i] = self.data.ncon == 0
        return out
