"""The scripted operator's online loop: its planned motion run tick by tick with a force-feedback
device (recorder.devices.scripted, whose docstring describes the operator model).

Per tick it works on Python floats and per-segment coefficients computed once: numpy on 3- to
7-vectors cost several times more in call overhead than the arithmetic (docs/recorder.md, the
teleop tick). The formulas and their order of operations are numpy's, so the motion is
bit-identical to the numpy formulation it replaced (tests/scripted_reference.py, compared seed by
seed in tests/test_scripted_fast.py)."""

from __future__ import annotations

import bisect
import math

import numpy as np

from .routes import Route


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

    Same plan, spring, drift, wrist lag and tremor as ``scripted.simulate``; what the feedback adds:
    the rendering spring and field accelerate the hand, contact slows the progress and fades the
    aiming error (``alpha``: 1 = the plan's error, 0 = aiming at the true opening). Floats per
    tick (the module docstring)."""

    def __init__(self, pl: dict, route: Route, space, dt: float, haptic_hz: float, contact_pace: float,
                 stall_s: float = 0.0, max_duration: float = 0.0):
        self.pl, self.route, self.space, self.dt = pl, route, space, dt
        # giving up: no progress worth the name (under a twentieth of the plan's pace) for
        # ``stall_s``, or ``max_duration`` over (0: never); ``end_reason`` says which
        self.stall_ticks = int(round(stall_s / dt)) if stall_s > 0 else 0
        self.stall_gain = 0.05 * pl["v_free"] * stall_s
        self.max_ticks = int(round(max_duration / dt)) if max_duration > 0 else 0
        self._held = (0, 0.0)  # (tick, progress) the last time progress was worth the name
        self.end_reason: str | None = None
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

    def _gives_up(self) -> bool:
        """Whether the operator stops here, short of the goal (``end_reason`` then says why)."""
        if self.s >= self.pl["total"]:
            return False  # docking at the goal
        k0, s0 = self._held
        if self.s - s0 >= self.stall_gain:
            self._held = (self.k, self.s)
        done_pct = 100.0 * self.s / self.pl["total"] if self.pl["total"] > 0 else 100.0
        if self.stall_ticks and self.k - self._held[0] >= self.stall_ticks:
            self.end_reason = (f"held at an obstacle {done_pct:.0f}% along the route: no progress for "
                               f"{self.stall_ticks * self.dt:g} s; the goal was not reached")
        elif self.max_ticks and self.k >= self.max_ticks:
            self.end_reason = (f"out of time after {self.max_ticks * self.dt:g} s, {done_pct:.0f}% along the "
                               "route; the goal was not reached")
        return self.end_reason is not None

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
        done = self.docked >= pl["settle"] or self._gives_up()
        hand = [min(max(pj + x, lo), hi) for pj, x, lo, hi in zip(p, shake, self._low, self._high)]
        if not self.se3:
            return np.array(hand), marks, done
        self.s_lag += self.lag_a * (self.s - self.s_lag)
        quat = self._quat.at(self.s_lag)
        rw = self.route.rot_error * 0.3 * fade
        rot = _rotvec_quat([w + rw * x for w, x in zip(self.wrist, trem[3:])])
        return np.array(hand + _unit(_unit(_qmul(rot, quat)))), marks, done
