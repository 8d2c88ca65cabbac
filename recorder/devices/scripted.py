"""A simulated haptic device: a seeded, human-like operator driving the agent along a route.

Real haptic devices (Phantom, Novint Falcon) report at 1 kHz, so that is the default rate. The
operator model, all of it drawn from ``numpy.random.default_rng(seed)`` (same seed, same motion):

- *aim*: the operator aims at each waypoint of the scene's route (:mod:`recorder.routes`) with a
  seeded aiming error, so the agent sometimes clips a window frame or a slot edge;
- *arm*: the agent follows the moving aim point like an under-damped spring (natural frequency
  ``stiffness_hz``, damping ratio ``damping`` < 1): it lags, overshoots turns and corrects, and
  cuts corners, through obstacle edges as the paper's haptic paths do;
- *pace*: the aim point moves slower (``tight_slowdown``) near waypoints marked tight;
- *tremor*: physiological tremor (a few sinusoids between 7 and 12 Hz with random phases) plus a
  slow drift, on position and orientation.

The whole motion is simulated when the device opens; ``read()`` returns one tick of it per call
(the teleop loop clocks it at ``rate_hz``). Events: ``start`` on the first tick, ``mark`` (with
the passage's label) when passing a marked waypoint, ``stop`` on the last, after which
``Command.done`` is true. Button 0 is held while recording, like a stylus button.
"""

from __future__ import annotations

import numpy as np

from pathmod.space import quat_from_rotvec, quat_mul, quat_normalize, slerp

from ..routes import Route, route_for
from .base import Command, Device, DeviceError, register_device


@register_device("scripted")
class ScriptedDevice(Device):
    rate_hz = 1000.0

    def __init__(self, scene, rate_hz: float | None = None, operator: str = "", seed: int = 0,
                 duration: float = 4.0, route: Route | None = None):
        super().__init__(scene, rate_hz, operator or f"scripted-seed{seed}")
        if scene.space.kind != "se3":
            raise DeviceError("the scripted operator drives SE(3) agents only")
        if not duration > 0:
            raise DeviceError("duration must be positive")
        self.seed, self.duration = int(seed), float(duration)
        self.route = route or route_for(scene)
        self._states: np.ndarray | None = None
        self._marks: dict[int, str] = {}
        self._k = 0

    def info(self) -> dict:
        return {**super().info(), "seed": self.seed, "duration": self.duration}

    def _open(self) -> None:
        if self._states is None:
            self._states, self._marks = simulate(self.route, self.scene.space, self.dt, self.duration, self.seed)
        self._k = 0

    @property
    def ticks(self) -> int:
        if self._states is None:
            self._open()
        return len(self._states)

    def read(self) -> Command:
        if not self.is_open:
            raise DeviceError("device is not open")
        n = len(self._states)
        k = min(self._k, n - 1)
        events = []
        if self._k == 0:
            events.append({"event": "start"})
        if self._k in self._marks:
            events.append({"event": "mark", "label": self._marks[self._k]})
        done = self._k >= n - 1
        if self._k == n - 1:
            events.append({"event": "stop"})
        self._k += 1
        return Command(self._states[k].copy(), buttons=0 if done else 1, events=events, done=done)


def simulate(route: Route, space, dt: float, duration: float, seed: int):
    """The operator's motion: (ticks x 7 states, {tick: mark label})."""
    rng = np.random.default_rng(seed)
    P = route.positions()
    Q = route.quaternions()
    aim = P.copy()
    inner = slice(1, len(P) - 1)  # start and goal are not aimed at with error
    aim[inner] += rng.normal(0.0, route.aim_error, size=aim[inner].shape)
    rot_err = quat_from_rotvec(rng.normal(0.0, route.rot_error, size=(len(Q), 3)))
    Qa = quat_normalize(quat_mul(rot_err, Q))
    Qa[0], Qa[-1] = Q[0], Q[-1]
    # the aim point's route, by arc length
    seg = np.linalg.norm(np.diff(aim, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    tight = aim[[i for i, w in enumerate(route.waypoints) if w.tight]]

    def point(s):
        i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
        t = 0.0 if seg[i] == 0 else (s - cum[i]) / seg[i]
        return aim[i] + t * (aim[i + 1] - aim[i]), i, t

    def pace(p):
        if not len(tight) or route.tight_radius <= 0:
            return 1.0
        d = float(np.min(np.linalg.norm(tight - p, axis=1))) / route.tight_radius
        x = np.clip(d, 0.0, 1.0)
        return route.tight_slowdown + (1 - route.tight_slowdown) * x * x * (3 - 2 * x)

    settle = min(0.4, 0.15 * duration)
    grid = np.linspace(0, total, 400)
    v_free = float(np.sum(np.diff(grid) / [pace(point(s)[0]) for s in grid[1:]])) / max(duration - settle, dt)
    w0, zeta = 2 * np.pi * route.stiffness_hz, route.damping
    # tremor: three sinusoids per axis in the physiological band, plus a slow drift
    freqs = rng.uniform(7.0, 12.0, size=(3, 6))
    phases = rng.uniform(0, 2 * np.pi, size=(3, 6))
    amps = rng.uniform(0.5, 1.0, size=(3, 6))
    amps /= np.sqrt(np.sum(amps ** 2, axis=0) / 2)  # unit RMS per axis
    drift = np.zeros(6)
    rot_scale = route.rot_error * 0.3
    n = int(round(duration / dt)) + 1
    out = np.empty((n, 7))
    marks: dict[int, str] = {}
    marked = set()
    p, v = aim[0].copy(), np.zeros(3)
    q = Qa[0].copy()
    s = 0.0
    tau = 0.15  # orientation lag (s)
    for k in range(n):
        t = k * dt
        ref, i, frac = point(s)
        qref = slerp(Qa[i], Qa[i + 1], np.array([frac]))[0]
        for j in (i, i + 1):  # mark a passage when the aim point passes it
            if route.waypoints[j].mark and j not in marked and (j <= i or frac >= 1.0):
                marked.add(j)
                marks[k] = route.waypoints[j].mark
        a = w0 * w0 * (ref - p) - 2 * zeta * w0 * v
        v = v + a * dt
        p = p + v * dt
        q = slerp(q, qref, np.array([1 - np.exp(-dt / tau)]))[0]
        s = min(total, s + v_free * pace(ref) * dt)
        drift += rng.normal(0, np.sqrt(dt) * 2.0, size=6) - drift * dt * 2.0
        trem = np.sum(amps * np.sin(2 * np.pi * freqs * t + phases), axis=0) * 0.8 + drift * 0.3
        fade = 1.0 if t < duration - settle else max(0.0, (duration - t) / settle)  # docked at the end
        out[k, :3] = p + route.tremor * fade * trem[:3]
        out[k, 3:] = quat_normalize(quat_mul(quat_from_rotvec(rot_scale * fade * trem[3:]), q))
    out[:, 3:] = quat_normalize(out[:, 3:])
    out = space.enforce_bounds(out)
    return out, marks
