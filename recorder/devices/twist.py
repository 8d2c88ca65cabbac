"""Twists integrated into SE(3) configurations (keyboard and SpaceMouse share this)."""

from __future__ import annotations

import numpy as np

from pathmod.space import quat_from_rotvec, quat_mul, quat_normalize, quat_to_matrix


def integrate_twist(q: np.ndarray, v: np.ndarray, w: np.ndarray, dt: float, frame: str = "body",
                    space=None) -> np.ndarray:
    """``q`` (x y z qw qx qy qz) moved for ``dt`` by linear velocity ``v`` and angular velocity
    ``w``. ``frame="body"``: both are in the agent's frame (what an operator holding the object
    expects); ``"world"``: in the world frame. Exact for a constant twist over ``dt`` up to the
    split of translation and rotation, which is what a fixed-rate integrator needs. The result is
    clamped to ``space``'s bounds when given."""
    q = np.asarray(q, dtype=np.float64)
    v, w = np.asarray(v, dtype=np.float64), np.asarray(w, dtype=np.float64)
    out = np.empty(7)
    if frame == "body":
        R = quat_to_matrix(q[3:])
        out[:3] = q[:3] + R @ v * dt
        out[3:] = quat_normalize(quat_mul(q[3:], quat_from_rotvec(w * dt)))
    elif frame == "world":
        out[:3] = q[:3] + v * dt
        out[3:] = quat_normalize(quat_mul(quat_from_rotvec(w * dt), q[3:]))
    else:
        raise ValueError("frame must be 'body' or 'world'")
    if space is not None:
        out = space.enforce_bounds(out)
    return out
