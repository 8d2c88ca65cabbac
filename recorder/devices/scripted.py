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

from dataclasses import dataclass

import numpy as np

from pathmod.path import arc_lengths, locate
from pathmod.space import quat_from_rotvec, quat_mul, quat_normalize, slerp

from ..routes import Route, route_for
from .base import Command, Device, DeviceConfig, DeviceError, option, register_device


@dataclass(frozen=True)
class ScriptedConfig(DeviceConfig):
    seed: int = option(0, "operator seed (same seed, same motion)")
    duration: float = option(4.0, "seconds for the route")
    route: Route | None = option(None, "the waypoints to follow (default: the scene's route)", cli=False)

    def __post_init__(self):
        super().__post_init__()
        if not self.duration > 0:
            raise DeviceError("duration must be positive")


@register_device("scripted", ScriptedConfig)
class ScriptedDevice(Device):
    rate_hz = 1000.0

    def __init__(self, scene, config: ScriptedConfig | None = None, **options):
        super().__init__(scene, config, **options)
        if scene.space.kind != "se3":
            raise DeviceError("the scripted operator drives SE(3) agents only")
        self.seed, self.duration = int(self.config.seed), float(self.config.duration)
        self.operator = self.operator or f"scripted-seed{self.seed}"
        self.route = self.config.route or route_for(scene)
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
    """The operator's motion: (ticks x 7 states, {tick: mark label}).

    Scalar recurrences (the aim's progress, the spring, the drift) run as plain-float loops and
    everything else is vectorised, so a minute at 1 kHz takes a fraction of a second."""
    rng = np.random.default_rng(seed)
    P = route.positions()
    Q = route.quaternions()
    aim = P.copy()
    inner = slice(1, len(P) - 1)  # start and goal are not aimed at with error
    aim[inner] += rng.normal(0.0, route.aim_error, size=aim[inner].shape)
    rot_err = quat_from_rotvec(rng.normal(0.0, route.rot_error, size=(len(Q), 3)))
    Qa = quat_normalize(quat_mul(rot_err, Q))
    Qa[0], Qa[-1] = Q[0], Q[-1]
    cum = arc_lengths(aim)  # Euclidean, over the aimed positions
    total = float(cum[-1])
    n = int(round(duration / dt)) + 1

    def points(s):  # aim positions at arc lengths s (vectorised)
        return np.stack([np.interp(s, cum, aim[:, k]) for k in range(3)], axis=-1)

    # pace along the route: slower near tight waypoints (a table over arc length)
    grid = np.linspace(0.0, total, 2001)
    tight = aim[[i for i, w in enumerate(route.waypoints) if w.tight]]
    if len(tight) and route.tight_radius > 0:
        dist = np.min(np.linalg.norm(points(grid)[:, None, :] - tight[None], axis=2), axis=1) / route.tight_radius
        x = np.clip(dist, 0.0, 1.0)
        pace = route.tight_slowdown + (1 - route.tight_slowdown) * x * x * (3 - 2 * x)
    else:
        pace = np.ones_like(grid)
    settle = min(0.4, 0.15 * duration)
    v_free = float(np.sum(np.diff(grid) / pace[1:])) / max(duration - settle, dt)
    # the aim point's progress s(t)
    pace_l, step, s_now = pace.tolist(), total / 2000 if total > 0 else 1.0, 0.0
    s_t = [0.0] * n
    for k in range(n):
        s_t[k] = s_now
        s_now = min(total, s_now + v_free * pace_l[min(2000, int(s_now / step))] * dt)
    s_t = np.asarray(s_t)
    ref = points(s_t)
    # the arm: an under-damped spring toward the aim (semi-implicit Euler), plus a slow drift
    w0, zeta = 2 * np.pi * route.stiffness_hz, route.damping
    kp, kd = w0 * w0 * dt, 2 * zeta * w0 * dt
    pos = np.empty((n, 3))
    noise = rng.normal(0, np.sqrt(dt) * 2.0, size=(n, 6)).tolist()
    drift = np.empty((n, 6))
    p, v, dr = aim[0].tolist(), [0.0, 0.0, 0.0], [0.0] * 6
    ref_l = ref.tolist()
    decay = 1.0 - 2.0 * dt
    for k in range(n):
        r = ref_l[k]
        for j in range(3):
            v[j] += kp * (r[j] - p[j]) - kd * v[j]
            p[j] += v[j] * dt
        pos[k] = p
        nk = noise[k]
        for j in range(6):
            dr[j] = dr[j] * decay + nk[j]
        drift[k] = dr
    # orientation: the reference orientation at a lagged progress (the wrist follows the hand)
    tau, lag, s_lag = 0.15, np.empty(n), 0.0
    a = 1 - np.exp(-dt / tau)
    for k, sv in enumerate(s_t.tolist()):
        s_lag += a * (sv - s_lag)
        lag[k] = s_lag
    i, frac = locate(cum, lag)
    quat = np.empty((n, 4))
    for j in range(len(cum) - 1):
        sel = i == j
        if np.any(sel):
            quat[sel] = slerp(Qa[j], Qa[j + 1], frac[sel])
    # tremor: three sinusoids per axis in the physiological band (7-12 Hz), unit RMS, plus drift
    freqs = rng.uniform(7.0, 12.0, size=(3, 6))
    phases = rng.uniform(0, 2 * np.pi, size=(3, 6))
    amps = rng.uniform(0.5, 1.0, size=(3, 6))
    amps /= np.sqrt(np.sum(amps ** 2, axis=0) / 2)
    t = np.arange(n) * dt
    trem = np.zeros((n, 6))
    for c in range(3):
        trem += amps[c] * np.sin(2 * np.pi * freqs[c] * t[:, None] + phases[c])
    trem = trem * 0.8 + drift * 0.3
    fade = np.clip((duration - t) / settle, 0.0, 1.0)[:, None]  # docked at the end: tremor fades out
    out = np.empty((n, 7))
    out[:, :3] = pos + route.tremor * fade * trem[:, :3]
    out[:, 3:] = quat_normalize(quat_mul(quat_from_rotvec(route.rot_error * 0.3 * fade * trem[:, 3:]), quat))
    out = space.enforce_bounds(out)
    marks = {}
    for j, w in enumerate(route.waypoints):
        if w.mark:
            k = int(np.searchsorted(s_t, cum[j]))
            marks[min(k, n - 2)] = w.mark
    return out, marks
