"""World poses of an agent's link along a path, by MuJoCo forward kinematics (``mj_kinematics``
at each configuration, everything outside the space at the scene's reference pose).

For a jointed agent the default link is the body that carries the space's last joint (the
end of the chain: Jaco's ``b_6``, a UR5's ``wrist_3_link``); any body of the model may be
named. For an SE(3) agent the pose is the configuration itself. Poses are ``x y z qw qx qy
qz`` (MuJoCo's order, as SE(3) configurations), unit quaternions with w >= 0.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .path import validate_states
from .space import quat_normalize


class LinkError(ValueError):
    """A link that is not in the model (one-line message)."""


def end_link(scene) -> str:
    """The body at the end of the agent's chain: the one carrying the space's last joint."""
    m = scene.model
    return m.body(int(m.jnt_bodyid[scene.joint_ids[-1]])).name


def link_poses(scene, states, link: str | None = None) -> np.ndarray:
    """N x 7 world poses of ``link`` (default :func:`end_link`) at each configuration."""
    states = validate_states(np.asarray(states, float), scene.space.dim)
    if scene.space.kind == "se3" and link is None:
        return np.concatenate([states[:, :3], quat_normalize(states[:, 3:])], axis=1)
    m = scene.model
    name = link or end_link(scene)
    try:
        b = m.body(name).id
    except KeyError:
        raise LinkError(f"no body named {name!r} in scene {scene.name!r}") from None
    d = mujoco.MjData(m)
    qpos = scene.reference_qpos.copy()
    out = np.empty((len(states), 7))
    adr = scene.qpos_adr
    for i, q in enumerate(states):  # ~5 us each: a minute at 1 kHz in about half a second
        qpos[adr] = q
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        out[i, :3] = d.xpos[b]
        out[i, 3:] = d.xquat[b]
    out[:, 3:] = quat_normalize(out[:, 3:])
    return out
