"""Per-body contact filters kept in step with the geoms' (MuJoCo 4.1+ culls by them first).

In a module of its own because both the checker's collision model and the allowed-collision
matrix rewrite geom bits and must refresh the bodies' aggregates after.
"""

from __future__ import annotations

import mujoco
import numpy as np


def refresh_body_filters(m: mujoco.MjModel) -> None:
    """Recompute each body's contype/conaffinity (the OR of its geoms') after geom filters change.

    Why: the compiler stores these per-body aggregates, and MuJoCo 4.2's mj_collision culls with
    them before any geom test (a world geom against the other body's aggregate bits). With geom
    bits rewritten after compiling and body bits stale, it silently dropped 96% of the Jaco's
    contacts (arm contype 3/conaffinity 2 against the world's 1/1: every arm-world pair culled;
    the pair loop and mj_geomDistance still saw them). mujoco_support's canary checks this."""
    if not hasattr(m, "body_contype"):
        return
    m.body_contype[:] = 0
    m.body_conaffinity[:] = 0
    np.bitwise_or.at(m.body_contype, m.geom_bodyid, m.geom_contype)
    np.bitwise_or.at(m.body_conaffinity, m.geom_bodyid, m.geom_conaffinity)
