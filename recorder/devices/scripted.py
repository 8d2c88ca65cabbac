"""A simulated haptic device: a seeded, human-like operator driving the agent along a route.

SE(3) agents (walls, hook_rigid) are driven as a stylus moves a body: positions and an
orientation. A jointed arm (arm_shelf) is driven as a leader arm is: the route's waypoints are
joint values, and aiming error, spring, tremor and drift act on each joint (in radians); with
feedback, the leader arm's joint springs pull toward the proxy and the force field acts along
the distance's gradient over the joints (``FeedbackResult.gradient``).

Real haptic devices (Phantom, Novint Falcon) report at 1 kHz, so that is the default rate. The
operator model, all of it drawn from ``numpy.random.default_rng(seed)`` (same seed, same motion):

- *aim*: the operator aims at each waypoint of the scene's route (:mod:`recorder.devices.routes`) with a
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

*Force feedback.* When the teleop loop hands it each sample's collision feedback
(:meth:`ScriptedDevice.feel`, ``pathmod.feedback``; on by default), the operator holds a
force-feedback device and the motion is simulated tick by tick instead (:class:`Operator`, in
recorder.devices.online_operator: the same seeded plan and spring): the device's rendering
spring toward the proxy (``haptic_hz``) and its force field inside the feedback's margin push the hand back, so it slides along obstacles
instead of sinking in; feeling contact, the operator slows down (``contact_pace``) and corrects
its aiming error toward the route's true opening, and lets that correction go once free; the
wrist yields to the felt torque, and the stiff device holds the tremor back along the surface
normal. An episode with feedback can therefore last longer than
``duration``. It does not last forever: held at an obstacle it cannot slide past (its progress
under a twentieth of the plan's pace for ``stall_s``), or past ``max_duration``, the operator
gives up and the episode ends there, its ``stop`` event saying why (``reason``: the goal was not
reached); dm_control's Jaco on jaco_shelf, seed 1, is held at the shelf 98% along its route.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from pathmod.path import arc_lengths, locate
from pathmod.space import quat_from_rotvec, quat_mul, quat_normalize, slerp

from .routes import Route, route_for
from .base import Command, Device, DeviceSettings, DeviceError, option, register_device
from .online_operator import Operator


@dataclass(frozen=True)
class ScriptedSettings(DeviceSettings):
    seed: int = option(0, "operator seed (same seed, same motion)")
    duration: float = option(4.0, "seconds for the route")
    route: Route | None = option(None, "the waypoints to follow (default: the scene's route)", cli=False)
    haptic_hz: float = option(15.0, "with feedback: the device's spring toward the proxy, as the hand's natural "
                                    "frequency in Hz (the arm tracks its aim at about 2 Hz)")
    contact_pace: float = option(0.3, "with feedback: the operator's pace while in contact (1 = the plan's)")
    stall_s: float = option(1.5, "with feedback: the operator gives up (the episode ends, the goal not reached) when "
                                 "its progress along the route stays under a twentieth of the plan's pace this many seconds "
                                 "(held at an obstacle it cannot slide past; 0: never)")
    max_duration: float = option(0.0, "with feedback: the episode ends after this many seconds, reached or not "
                                      "(0: 3 x duration + 2)")
    reaction_ms: float = option(0.0, "with feedback: the operator's reaction delay in ms: the hand responds to "
                                     "what the device rendered that long ago, so it overshoots into an obstacle "
                                     "before the force pushes it back (the demo uses 40; from about 70 ms the delayed spring oscillates; 0: at once)")

    def __post_init__(self):
        super().__post_init__()
        if not self.duration > 0:
            raise DeviceError("duration must be positive")
        if not self.haptic_hz > 0 or not 0 < self.contact_pace <= 1:
            raise DeviceError("haptic_hz must be positive and contact_pace in (0, 1]")
        if not (self.stall_s >= 0 and self.max_duration >= 0):
            raise DeviceError("stall_s and max_duration must not be negative")
        if not 0 <= self.reaction_ms <= 2000:
            raise DeviceError("reaction_ms must be between 0 and 2000")


@register_device("scripted", ScriptedSettings)
class ScriptedDevice(Device):
    rate_hz = 1000.0

    def __init__(self, scene, config: ScriptedSettings | None = None, **options):
        super().__init__(scene, config, **options)
        self._op: Operator | None = None
        self.seed, self.duration = int(self.config.seed), float(self.config.duration)
        self.operator = self.operator or f"scripted-seed{self.seed}"
        self.route = self.config.route or route_for(scene)
        want = 3 if scene.space.kind == "se3" else scene.space.dim
        if any(len(w.pos) != want for w in self.route.waypoints):
            raise DeviceError(f"the route's waypoints must have {want} coordinates for scene {scene.name!r} "
                              f"({'positions' if want == 3 and scene.space.kind == 'se3' else 'joint values'})")
        self._states: np.ndarray | None = None
        self._plan: dict | None = None
        self._ready: Operator | None = None
        self._marks: dict[int, str] = {}
        self._k = 0

    @property
    def end_reason(self) -> str | None:
        """Why the episode ended short of the goal (the online operator gave up or ran out of
        time), or None (it reached the goal, or has not ended)."""
        return None if self._op is None else self._op.end_reason

    def info(self) -> dict:
        return {**super().info(), "seed": self.seed, "duration": self.duration}

    def _open(self) -> None:
        if self._states is None:
            self._plan = plan(self.route, self.scene.space, self.dt, self.duration, self.seed)
            self._states, self._marks = simulate(self.route, self.scene.space, self.dt, self.duration, self.seed,
                                                 self._plan)
        self._k = 0
        self._op = None
        self._delay = int(round(self.config.reaction_ms / 1000.0 * self.rate_hz))
        self._felt = collections.deque()
        # the online operator is made here, not on the first feedback: the plan takes ~20 ms,
        # twenty frames of a 1 kHz loop (the plan is only read, so one serves every episode)
        cap = self.config.max_duration or 3 * self.duration + 2
        self._ready = Operator(self._plan, self.route, self.scene.space, self.dt, self.config.haptic_hz,
                               self.config.contact_pace, self.config.stall_s, cap)

    def feel(self, feedback) -> None:
        """Feedback for the sample just read. From the first tick on, the motion becomes the
        online operator's (its tick 0 is the plan's); feedback that starts later is ignored."""
        if self._op is None and self._k == 1:
            self._op = self._ready
        if self._op is not None:
            if self._delay:  # the hand answers the feedback of reaction_ms ago (none felt before that)
                self._felt.append(feedback)
                if len(self._felt) <= self._delay:
                    return
                feedback = self._felt.popleft()
            self._op.feel(feedback)

    @property
    def ticks(self) -> int:
        if self._states is None:
            self._open()
        return len(self._states)

    def read(self) -> Command:
        if not self.is_open:
            raise DeviceError("device is not open")
        if self._op is not None:
            q, marks, done = self._op.tick()
            self._k += 1
            stop = {"event": "stop", **({"reason": self._op.end_reason} if self._op.end_reason else {})}
            events = [{"event": "mark", "label": m} for m in marks] + ([stop] if done else [])
            return Command(q, buttons=0 if done else 1, events=events, done=done)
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


def plan(route: Route, space, dt: float, duration: float, seed: int) -> dict:
    """Everything the operator draws from its seed, and its route's geometry and pace (shared by
    the planned motion and the online operator, so both draw the same numbers in the same order)."""
    rng = np.random.default_rng(seed)
    se3 = space.kind == "se3"
    P = route.positions()  # SE(3): positions (the orientation rides in Qa); joints: joint values
    aim = P.copy()
    inner = slice(1, len(P) - 1)  # start and goal are not aimed at with error
    aim[inner] += rng.normal(0.0, route.aim_error, size=aim[inner].shape)
    Qa = None
    if se3:
        Q = route.quaternions()
        rot_err = quat_from_rotvec(rng.normal(0.0, route.rot_error, size=(len(Q), 3)))
        Qa = quat_normalize(quat_mul(rot_err, Q))
        Qa[0], Qa[-1] = Q[0], Q[-1]
    k = P.shape[1]
    m = k + 3 if se3 else k  # tremor and drift axes: position (and rotation) or joints
    cum = arc_lengths(aim)  # Euclidean, over the aimed positions (joint values)
    total = float(cum[-1])
    n = int(round(duration / dt)) + 1

    def points(s, where=aim):  # positions (joint values) at arc lengths s (vectorised)
        return np.stack([np.interp(s, cum, where[:, j]) for j in range(k)], axis=-1)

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
    noise = rng.normal(0, np.sqrt(dt) * 2.0, size=(n, m)).tolist()
    # tremor: three sinusoids per axis in the physiological band (7-12 Hz), unit RMS
    freqs = rng.uniform(7.0, 12.0, size=(3, m))
    phases = rng.uniform(0, 2 * np.pi, size=(3, m))
    amps = rng.uniform(0.5, 1.0, size=(3, m))
    amps /= np.sqrt(np.sum(amps ** 2, axis=0) / 2)
    return {"se3": se3, "k": k, "m": m, "P": P, "aim": aim, "Qa": Qa, "cum": cum, "total": total, "n": n,
            "points": points,
            "pace": pace.tolist(), "step": total / 2000 if total > 0 else 1.0, "settle": settle, "v_free": v_free,
            "noise": noise, "freqs": freqs, "phases": phases, "amps": amps}


def simulate(route: Route, space, dt: float, duration: float, seed: int, pl: dict | None = None):
    """The operator's planned motion: (ticks x states, {tick: mark label}); states are 7-vectors
    for SE(3) routes, joint vectors for joint routes.

    Scalar recurrences (the aim's progress, the spring, the drift) run as plain-float loops and
    everything else is vectorised, so a minute at 1 kHz takes a fraction of a second. ``pl``: this
    seed's :func:`plan`, if already made."""
    pl = pl or plan(route, space, dt, duration, seed)
    aim, Qa, cum, total, n = pl["aim"], pl["Qa"], pl["cum"], pl["total"], pl["n"]
    points, settle, v_free, noise = pl["points"], pl["settle"], pl["v_free"], pl["noise"]
    # the aim point's progress s(t)
    pace_l, step, s_now = pl["pace"], pl["step"], 0.0
    s_t = [0.0] * n
    for k in range(n):
        s_t[k] = s_now
        s_now = min(total, s_now + v_free * pace_l[min(2000, int(s_now / step))] * dt)
    s_t = np.asarray(s_t)
    ref = points(s_t)
    # the arm: an under-damped spring toward the aim (semi-implicit Euler), plus a slow drift
    w0, zeta = 2 * np.pi * route.stiffness_hz, route.damping
    kp, kd = w0 * w0 * dt, 2 * zeta * w0 * dt
    kk, m = pl["k"], pl["m"]
    pos = np.empty((n, kk))
    drift = np.empty((n, m))
    p, v, dr = aim[0].tolist(), [0.0] * kk, [0.0] * m
    ref_l = ref.tolist()
    decay = 1.0 - 2.0 * dt
    for k in range(n):
        r = ref_l[k]
        for j in range(kk):
            v[j] += kp * (r[j] - p[j]) - kd * v[j]
            p[j] += v[j] * dt
        pos[k] = p
        nk = noise[k]
        for j in range(m):
            dr[j] = dr[j] * decay + nk[j]
        drift[k] = dr
    # tremor, plus drift
    freqs, phases, amps = pl["freqs"], pl["phases"], pl["amps"]
    t = np.arange(n) * dt
    trem = np.zeros((n, m))
    for c in range(3):
        trem += amps[c] * np.sin(2 * np.pi * freqs[c] * t[:, None] + phases[c])
    trem = trem * 0.8 + drift * 0.3
    fade = np.clip((duration - t) / settle, 0.0, 1.0)[:, None]  # docked at the end: tremor fades out
    marks = {}
    for j, w in enumerate(route.waypoints):
        if w.mark:
            k = int(np.searchsorted(s_t, cum[j]))
            marks[min(k, n - 2)] = w.mark
    if not pl["se3"]:  # joints: the hand's joint values and their tremor
        return space.enforce_bounds(pos + route.tremor * fade * trem), marks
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
    out = np.empty((n, 7))
    out[:, :3] = pos + route.tremor * fade * trem[:, :3]
    out[:, 3:] = quat_normalize(quat_mul(quat_from_rotvec(route.rot_error * 0.3 * fade * trem[:, 3:]), quat))
    return space.enforce_bounds(out), marks


ScriptedConfig = ScriptedSettings  # the old name, kept for one release
