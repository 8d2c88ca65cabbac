"""Routes the scripted operator follows: the scene's start, per-scene waypoints, the goal.

Waypoints are where a careful operator aims: the middle of each window or slot, a little before
and after it. ``tight`` marks waypoints inside a narrow passage (the operator slows down there);
``mark`` labels the passage (the operator presses "mark" when passing it). A scene without an
entry gets the straight line from start to goal. SE(3) waypoints are positions with an
orientation (a rotation vector, axis * angle); a jointed arm's are joint values (what a leader
arm's operator holds), with the model's scales in radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pathmod.space import quat_from_rotvec


@dataclass(frozen=True)
class Waypoint:
    pos: tuple[float, ...]  # SE(3): x, y, z; joints: one value per joint
    rotvec: tuple[float, float, float] = (0.0, 0.0, 0.0)  # SE(3) only
    tight: bool = False
    mark: str = ""


@dataclass(frozen=True)
class Route:
    waypoints: tuple[Waypoint, ...]
    # operator model scale, in the scene's units
    tremor: float = 0.0  # RMS tremor amplitude (position)
    aim_error: float = 0.0  # std of the per-waypoint aiming error (position)
    rot_error: float = 0.0  # std of the per-waypoint orientation error (radians)
    tight_slowdown: float = 0.3  # speed factor in tight spots
    tight_radius: float = 0.5  # distance around a tight waypoint where the operator slows
    stiffness_hz: float = 2.0  # natural frequency of the arm tracking its aim (lower: more lag)
    damping: float = 0.55  # damping ratio (below 1: overshoot and correction)

    def positions(self) -> np.ndarray:
        return np.array([w.pos for w in self.waypoints], dtype=float)

    def quaternions(self) -> np.ndarray:
        return quat_from_rotvec(np.array([w.rotvec for w in self.waypoints], dtype=float))


def _walls() -> list[Waypoint]:
    # window centres (x, y, z) of the five walls, from walls.xml (windows are 0.42 m, the cube 0.3 m)
    windows = [(2.5, 0.30, 0.10), (5.5, -0.20, 0.28), (8.5, 0.12, -0.30), (11.5, -0.32, -0.08),
               (14.5, 0.25, 0.22)]
    wps = [Waypoint((0.0, 0.0, 0.0))]
    for i, (x, y, z) in enumerate(windows):
        wps += [Waypoint((x - 0.45, y, z), tight=True),
                Waypoint((x, y, z), tight=True, mark=f"wall{i}"),
                Waypoint((x + 0.45, y, z), tight=True)]
    wps.append(Waypoint((16.0, 0.0, 0.0)))
    return wps


def _hook() -> list[Waypoint]:
    # slot 1 (x=100) is horizontal, 4 cm high: go flat; slot 2 (x=200) is vertical, 4 cm wide:
    # roll 90 degrees about x between the walls. The hook's geoms span y in [-4, 8].
    r = (np.pi / 2, 0.0, 0.0)
    return [Waypoint((40, 0, 0)), Waypoint((70, 0, 0)),
            Waypoint((82, 0, 0), tight=True), Waypoint((100, 0, 0), tight=True, mark="slot1"),
            Waypoint((118, 0, 0), tight=True),
            Waypoint((140, 0, 0), (0.3, 0, 0)), Waypoint((160, 0, -2), r),
            Waypoint((182, 0, -2), r, tight=True), Waypoint((200, 0, -2), r, tight=True, mark="slot2"),
            Waypoint((218, 0, -2), r, tight=True), Waypoint((260, 0, 0), r)]


def _arm_shelf() -> list[Waypoint]:
    # the arm folds its elbow and turns to face the shelf above it, lowers to the middle
    # compartment's height with the hand tucked in, then reaches in (joints: yaw, shoulder,
    # elbow, wrist; start and goal from arm_shelf.xml). Each straight leg is collision free
    # (5-9 cm from the shelf) and stays so under 0.04 rad of aiming error at the inner waypoints
    # (99 of 100 seeded trials); the operator's 0.1 rad makes an unlucky seed clip the shelf.
    return [Waypoint((0.9, -1.1, 0.9, 0.6)), Waypoint((0.6, -1.2, 1.9, -0.9)), Waypoint((0.0, -1.0, 1.9, -1.1)),
            Waypoint((0.0, -0.55, 1.3, -0.8), tight=True), Waypoint((0.0, -0.25, 0.6, -0.35), tight=True, mark="shelf"),
            Waypoint((0.0, 0.0, 0.0, 0.0), tight=True)]


ROUTES = {
    "walls": lambda: Route(tuple(_walls()), tremor=0.01, aim_error=0.07, rot_error=0.05,
                           tight_radius=0.5, stiffness_hz=2.2, damping=0.6),
    "hook_rigid": lambda: Route(tuple(_hook()), tremor=0.25, aim_error=0.6, rot_error=0.03,
                                tight_radius=15.0, stiffness_hz=2.0, damping=0.6),
    "arm_shelf": lambda: Route(tuple(_arm_shelf()), tremor=0.004, aim_error=0.1, tight_radius=0.4,
                               stiffness_hz=2.0, damping=0.6),
}


def route_for(scene) -> Route:
    """The scene's route, or the straight start -> goal line for scenes without one (for a
    jointed agent, through the model's ``pathmod_via`` configuration when it has one: the two-arm
    rig's, where only the arms touch each other)."""
    if scene.name in ROUTES:
        return ROUTES[scene.name]()
    if scene.start is None or scene.goal is None:
        from .base import DeviceError
        raise DeviceError(f"scene {scene.name!r} has no route and no start/goal for the scripted operator")
    if scene.space.kind != "se3":  # joints: the straight line in joint space
        ext = float(np.linalg.norm(np.subtract(scene.space.high, scene.space.low)))
        via = _via(scene)
        return Route((Waypoint(tuple(map(float, scene.start))),
                      *([Waypoint(tuple(map(float, via)))] if via is not None else []),
                      Waypoint(tuple(map(float, scene.goal)))), tremor=ext * 3e-4, tight_radius=0.0)
    rv = lambda q: _quat_to_rotvec(q)  # noqa: E731
    ext = float(np.linalg.norm(np.subtract(scene.space.high, scene.space.low)))
    return Route((Waypoint(tuple(scene.start[:3]), tuple(rv(scene.start[3:]))),
                  Waypoint(tuple(scene.goal[:3]), tuple(rv(scene.goal[3:])))),
                 tremor=ext * 3e-4, aim_error=0.0, tight_radius=0.0)


def _via(scene):
    """The model's ``pathmod_via`` configuration (one of the agent's dimension), or None."""
    model = getattr(scene, "model", None)
    if model is None:
        return None
    from pathmod.scene import _custom_numeric
    via = _custom_numeric(model, "pathmod_via")
    return via if via is not None and via.shape == (scene.space.dim,) else None


def _quat_to_rotvec(q) -> np.ndarray:
    q = np.asarray(q, float)
    w = np.clip(q[0], -1, 1)
    angle = 2 * np.arccos(abs(w))
    s = np.linalg.norm(q[1:])
    if s < 1e-12:
        return np.zeros(3)
    return np.sign(w or 1) * q[1:] / s * angle
