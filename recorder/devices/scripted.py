"""A simulated haptic device: a seeded, human-like operator driving the agent along a route.

SE(3) agents (walls, hook_rigid) are driven as a stylus moves a body: positions and an
orientation. A jointed arm (arm_shelf) is driven as a leader arm is: the route's waypoints are
joint values, and aiming error, spring, tremor and drift act on each joint (in radians); with
feedback, the leader arm's joint springs pull toward the proxy and the force field acts along
the distance's gradient over the joints (``FeedbackResult.gradient``).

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

*Force feedback.* When the teleop loop hands it each sample's collision feedback
(:meth:`ScriptedDevice.feel`, ``pathmod.feedback``; on by default), the operator holds a
force-feedback device and the motion is simulated tick by tick instead (:class:`Operator`, the
same seeded plan and spring): the device's rendering spring toward the proxy (``haptic_hz``) and
its force field inside the feedback's margin push the hand back, so it slides along obstacles
instead of sinking in; feeling contact, the operator slows down (``contact_pace``) and corrects
its aiming error toward the route's true opening, and lets that correction go once free; the
wrist yields to the felt torque, and the stiff device holds the tremor back along the surface
normal. An episode with feedback can therefore last longer than
``duration``.
"""

from __future__ import annotations

import bisect
import math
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
    haptic_hz: float = option(15.0, "with feedback: the device's spring toward the proxy, as the hand's natural "
                                    "frequency in Hz (the arm tracks its aim at about 2 Hz)")
    contact_pace: float = option(0.3, "with feedback: the operator's pace while in contact (1 = the plan's)")

    def __post_init__(self):
        super().__post_init__()
        if not self.duration > 0:
            raise DeviceError("duration must be positive")
        if not self.haptic_hz > 0 or not 0 < self.contact_pace <= 1:
            raise DeviceError("haptic_hz must be positive and contact_pace in (0, 1]")


@register_device("scripted", ScriptedConfig)
class ScriptedDevice(Device):
    rate_hz = 1000.0

    def __init__(self, scene, config: ScriptedConfig | None = None, **options):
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
        self._marks: dict[int, str] = {}
        self._k = 0

    def info(self) -> dict:
        return {**super().info(), "seed": self.seed, "duration": self.duration}

    def _open(self) -> None:
        if self._states is None:
            self._states, self._marks = simulate(self.route, self.scene.space, self.dt, self.duration, self.seed)
        self._k = 0
        self._op = None

    def feel(self, feedback) -> None:
        """Feedback for the sample just read. From the first tick on, the motion becomes the
        online operator's (its tick 0 is the plan's); feedback that starts later is ignored."""
        if self._op is None and self._k == 1:
            self._op = Operator(plan(self.route, self.scene.space, self.dt, self.duration, self.seed), self.route,
                                self.scene.space, self.dt, self.config.haptic_hz, self.config.contact_pace)
        if self._op is not None:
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
            events = [{"event": "mark", "label": m} for m in marks] + ([{"event": "stop"}] if done else [])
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


def simulate(route: Route, space, dt: float, duration: float, seed: int):
    """The operator's planned motion: (ticks x states, {tick: mark label}); states are 7-vectors
    for SE(3) routes, joint vectors for joint routes.

    Scalar recurrences (the aim's progress, the spring, the drift) run as plain-float loops and
    everything else is vectorised, so a minute at 1 kHz takes a fraction of a second."""
    pl = plan(route, space, dt, duration, seed)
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


def _dot(a, b) -> float:
    # numpy's (BLAS) dot, not a Python sum: it rounds differently (fused multiply-adds), and the
    # online operator stays bit-identical to its numpy formulation (tests/test_scripted_fast.py)
    return float(np.dot(a, b))


class _Polyline:
    """``np.interp`` per coordinate at one arc length, in floats: the same slope per segment and
    formula as numpy's (so the same bits), without building arrays every tick."""

    def __init__(self, cum: np.ndarray, rows: np.ndarray):
        self.cum, self.rows = cum.tolist(), rows.tolist()
        c, r = self.cum, self.rows
        self.slopes = [[(r[j + 1][d] - r[j][d]) / (c[j + 1] - c[j]) if c[j + 1] != c[j] else 0.0
                        for d in range(len(r[0]))] for j in range(len(c) - 1)]

    def at(self, x: float) -> list:
        c, r = self.cum, self.rows
        if x >= c[-1]:
            return list(r[-1])
        if x < c[0]:
            return list(r[0])
        j = bisect.bisect_right(c, x) - 1
        if c[j] == x:
            return list(r[j])
        u, row = x - c[j], r[j]
        return [sl * u + y for sl, y in zip(self.slopes[j], row)]


class _Slerp:
    """``slerp(Qa[i], Qa[i + 1], [t])[0]`` with ``locate``'s segment and fraction, in floats; each
    segment's dot, arc and sine are numpy's, computed once."""

    def __init__(self, cum: np.ndarray, Qa: np.ndarray):
        self.cum = cum.tolist()
        self.seg = []
        for j in range(len(cum) - 1):
            a, b = Qa[j], Qa[j + 1]
            dot = float(np.dot(a, b))
            if dot < 0.0:
                b, dot = -b, -dot
            if dot > 0.9995:
                self.seg.append((a.tolist(), b.tolist(), None, None))
            else:
                theta = np.arccos(dot)
                self.seg.append((a.tolist(), b.tolist(), float(theta), float(np.sin(theta))))

    def at(self, s: float) -> list:
        c = self.cum
        i = min(max(bisect.bisect_right(c, s) - 1, 0), max(len(c) - 2, 0))
        span = c[i + 1] - c[i]
        t = min(max((s - c[i]) / span if span > 0 else 0.0, 0.0), 1.0)
        a, b, theta, sn = self.seg[i]
        if theta is None:
            out = [x + t * (y - x) for x, y in zip(a, b)]
        else:
            ka, kb = math.sin((1.0 - t) * theta) / sn, math.sin(t * theta) / sn
            out = [ka * x + kb * y for x, y in zip(a, b)]
        return _unit(out)


def _unit(q: list) -> list:
    """``quat_normalize`` of one quaternion, in floats (the same sum order)."""
    n = math.sqrt(((q[0] * q[0] + q[1] * q[1]) + q[2] * q[2]) + q[3] * q[3])
    if n < 1e-12:
        raise ValueError("zero quaternion")
    q = [x / n for x in q]
    return [-x for x in q] if q[0] < 0 else q


def _rotvec_quat(v: list) -> list:
    """``quat_from_rotvec`` of one rotation vector, in floats (np.sinc's formula)."""
    half = 0.5 * math.sqrt((v[0] * v[0] + v[1] * v[1]) + v[2] * v[2])
    y = math.pi * (half / math.pi)
    y = y if y != 0 else 2.220446049250313e-16  # np.finfo(float).eps, as np.sinc
    k = 0.5 * (math.sin(y) / y)
    return [math.cos(half), v[0] * k, v[1] * k, v[2] * k]


def _qmul(a: list, b: list) -> list:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw]


class Operator:
    """The planned operator run tick by tick with a force-feedback device (the module docstring).

    Same plan, spring, drift, wrist lag and tremor as :func:`simulate`; what the feedback adds:
    the rendering spring and field accelerate the hand, contact slows the progress and fades the
    aiming error (``alpha``: 1 = the plan's error, 0 = aiming at the true opening).

    Per tick it works on Python floats and per-segment coefficients computed once: numpy on 3-
    to 7-vectors cost ~10x more in call overhead than the arithmetic (docs/recorder.md). The
    formulas and their order of operations are numpy's, so the motion is bit-identical to the
    numpy formulation it replaced (tests/scripted_reference.py)."""

    def __init__(self, pl: dict, route: Route, space, dt: float, haptic_hz: float, contact_pace: float):
        self.pl, self.route, self.space, self.dt = pl, route, space, dt
        self.wh, self.contact_pace = 2 * np.pi * haptic_hz, contact_pace
        w0, zeta = 2 * np.pi * route.stiffness_hz, route.damping
        self.w0, self.kp, self.kd = w0, w0 * w0 * dt, 2 * zeta * w0 * dt
        self.decay, self.lag_a = 1.0 - 2.0 * dt, float(1 - np.exp(-dt / 0.15))
        self.k, self.s, self.s_lag, self.docked = 0, 0.0, 0.0, 0.0
        self.se3, kk, m = pl["se3"], pl["k"], pl["m"]
        self.p, self.v = pl["aim"][0].astype(float).tolist(), [0.0] * kk
        self.dr = [0.0] * m
        self.accel, self.wrist = [0.0] * kk, [0.0] * 3
        # the direction out of the obstacle in the hand's coordinates: SE(3) the world normal;
        # joints the felt pull (the feedback's normal is a world vector, not a joint one)
        self.normal, self.guard = [0.0] * kk, 0.0
        self.rho, self.alpha = 1.0, 1.0
        self.marks = [(float(pl["cum"][j]), w.mark) for j, w in enumerate(route.waypoints) if w.mark]
        # how far the aim may lead the tool: the spring's lag at full pace (tracking error of a
        # ramp, 2 zeta v / w0), twice over
        self.max_lead = 2.0 * 2 * zeta * pl["v_free"] / w0
        self.ref = pl["aim"][0].astype(float).tolist()
        self._aim, self._true = _Polyline(pl["cum"], pl["aim"]), _Polyline(pl["cum"], pl["P"])
        self._quat = _Slerp(pl["cum"], pl["Qa"]) if self.se3 else None
        # tremor: sin(w t + phase) per sinusoid and axis (w = 2 pi f as numpy forms it)
        w = 2 * np.pi * pl["freqs"]
        self._trem = [list(zip(pl["amps"][c].tolist(), w[c].tolist(), pl["phases"][c].tolist())) for c in range(3)]
        self._low, self._high = list(space.low[:kk]), list(space.high[:kk])
        self.tick()  # tick 0, which the device has already sent from the plan

    def feel(self, fb) -> None:
        dt, wh, kk = self.dt, self.wh, self.pl["k"]
        pull_a = np.asarray(fb.pull[:kk], dtype=float)
        pull = pull_a.tolist()
        wh2 = wh * wh
        a = [wh2 * x for x in pull]  # the device's spring, hand -> proxy (joints: a leader arm's joint springs)
        scale = max(math.sqrt(_dot(pull_a, pull_a)), 1e-12)
        n = [x / scale for x in pull]
        if fb.in_contact:
            damp = 2 * 0.7 * wh * _dot(self.v, n)  # the device damps it: no bouncing off
            a = [x - damp * y for x, y in zip(a, n)]
        near, away = 0.0, [float(x) for x in fb.normal]
        if not self.se3:  # joints: the distance's gradient is the field's direction
            g = np.zeros(kk) if fb.gradient is None else np.asarray(fb.gradient, dtype=float)
            gn = _dot(g, g)
            away = [x / gn for x in g.tolist()] if gn > 1e-24 else [0.0] * kk  # the joint motion that opens the gap by 1
        if math.isfinite(fb.distance) and 0 < fb.margin < math.inf:  # the field inside the margin: a
            near = 1.0 - fb.distance / fb.margin  # warning about as strong as the arm's own pull
            f = self.w0 * self.w0 * near * fb.margin * 1.5
            a = [x + f * y for x, y in zip(a, away)]
        self.accel = a
        # the stiff device holds the tremor back along the surface normal near an obstacle
        if fb.in_contact and not self.se3:
            self.normal, self.guard = n, 1.0
        else:
            norm = math.sqrt(_dot(away, away))
            self.normal = [x / norm for x in away] if norm > 0 else away
            self.guard = 1.0 if fb.in_contact else near
        if fb.in_contact:  # feeling the obstacle: slow down, aim at the true opening
            self.rho = self.contact_pace
            self.alpha = max(0.0, self.alpha - dt / 0.2)
        elif near > 0:  # close to one: slower, and more careful aiming
            self.rho = 1.0 - 0.5 * near
            self.alpha = max(0.0, self.alpha - near * dt / 0.3)
        else:  # free: back to pace; the correction fades over 3 s
            self.rho = 1.0
            self.alpha = min(1.0, self.alpha + dt / 3.0)
        # and never lets the aim run ahead of where the tool is (a hand held at a wall waits)
        gap = [x - float(y) for x, y in zip(self.ref, fb.proxy[:kk])]
        lead = math.sqrt(_dot(gap, gap))
        self.rho *= min(max(2.0 - lead / self.max_lead, 0.0), 1.0)
        if len(fb.pull) == 6:  # the wrist yields to the felt torque (in contact), else relaxes
            torque = [float(x) for x in fb.pull[3:]]
            if fb.in_contact:
                self.wrist = [x + dt * (wh * t - x / 0.5) for x, t in zip(self.wrist, torque)]
            else:
                self.wrist = [x - dt * x / 0.5 for x in self.wrist]

    def tick(self):
        """The next state, the marks passed, and whether this is the last tick."""
        pl, dt, k = self.pl, self.dt, self.k
        total = pl["total"]
        s_prev = self.s
        if self.k > 0:
            self.s = min(total, self.s + pl["v_free"] * pl["pace"][min(2000, int(self.s / pl["step"]))] * dt * self.rho)
        marks = [m for c, m in self.marks if s_prev < c <= self.s or (k == 0 and c == 0.0)]
        r = [x + 0.0 for x in self._aim.at(self.s)]
        if self.alpha < 1.0:
            alpha = self.alpha
            r = [t + alpha * (x - t) for x, t in zip(r, self._true.at(self.s))]
        self.ref = r
        kp, kd, p = self.kp, self.kd, self.p
        self.v = v = [vj + ((kp * (rj - pj) - kd * vj) + aj * dt) for vj, rj, pj, aj in zip(self.v, r, p, self.accel)]
        self.p = p = [pj + vj * dt for pj, vj in zip(p, v)]
        decay = self.decay
        self.dr = dr = [d * decay + z for d, z in zip(self.dr, pl["noise"][k % pl["n"]])]
        t = k * dt
        t0, t1, t2 = self._trem
        trem = [((a0 * math.sin(w0 * t + f0) + a1 * math.sin(w1 * t + f1)) + a2 * math.sin(w2 * t + f2)) * 0.8 + d * 0.3
                for (a0, w0, f0), (a1, w1, f1), (a2, w2, f2), d in zip(t0, t1, t2, dr)]
        if self.s >= total:
            self.docked += dt
        fade = min(max(1.0 - self.docked / pl["settle"], 0.0), 1.0) if pl["settle"] > 0 else 0.0
        kk = pl["k"]
        amp = self.route.tremor * fade
        shake = [amp * x for x in trem[:kk]]
        inward = _dot(shake, self.normal)
        if self.guard > 0 and inward < 0:
            push = self.guard * inward
            shake = [x - push * nj for x, nj in zip(shake, self.normal)]
        self.k += 1
        done = self.docked >= pl["settle"]
        hand = [min(max(pj + x, lo), hi) for pj, x, lo, hi in zip(p, shake, self._low, self._high)]
        if not self.se3:
            return np.array(hand), marks, done
        self.s_lag += self.lag_a * (self.s - self.s_lag)
        quat = self._quat.at(self.s_lag)
        rw = self.route.rot_error * 0.3 * fade
        rot = _rotvec_quat([w + rw * x for w, x in zip(self.wrist, trem[3:])])
        return np.array(hand + _unit(_unit(_qmul(rot, quat)))), marks, done
