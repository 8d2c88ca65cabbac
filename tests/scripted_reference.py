"""The scripted operator's online loop as it was before its per-tick arithmetic moved to Python
floats (recorder/devices/scripted.py before commit "scripted operator: per-tick math in floats"):
the reference tests/test_scripted_fast.py compares the new one against, seed by seed, at run time."""

from __future__ import annotations

import numpy as np

from pathmod.path import locate
from pathmod.space import quat_from_rotvec, quat_mul, quat_normalize, slerp
from recorder.devices.routes import Route


class ReferenceOperator:
    """The planned operator run tick by tick with a force-feedback device (the module docstring).

    Same plan, spring, drift, wrist lag and tremor as :func:`simulate`; what the feedback adds:
    the rendering spring and field accelerate the hand, contact slows the progress and fades the
    aiming error (``alpha``: 1 = the plan's error, 0 = aiming at the true opening)."""

    #: the motion's reference only: how an episode ends (giving up) is Operator's alone
    end_reason = None

    def __init__(self, pl: dict, route: Route, space, dt: float, haptic_hz: float, contact_pace: float,
                 stall_s: float = 0.0, max_duration: float = 0.0):
        self.pl, self.route, self.space, self.dt = pl, route, space, dt
        self.wh, self.contact_pace = 2 * np.pi * haptic_hz, contact_pace
        w0, zeta = 2 * np.pi * route.stiffness_hz, route.damping
        self.w0, self.kp, self.kd = w0, w0 * w0 * dt, 2 * zeta * w0 * dt
        self.decay, self.lag_a = 1.0 - 2.0 * dt, 1 - np.exp(-dt / 0.15)
        self.k, self.s, self.s_lag, self.docked = 0, 0.0, 0.0, 0.0
        self.se3, kk = pl["se3"], pl["k"]
        self.p, self.v = pl["aim"][0].astype(float), np.zeros(kk)
        self.dr = np.zeros(pl["m"])
        self.accel, self.wrist = np.zeros(kk), np.zeros(3)
        # the direction out of the obstacle in the hand's coordinates: SE(3) the world normal;
        # joints the felt pull (the feedback's normal is a world vector, not a joint one)
        self.normal, self.guard = np.zeros(kk), 0.0
        self.rho, self.alpha = 1.0, 1.0
        self.marks = [(float(pl["cum"][j]), w.mark) for j, w in enumerate(route.waypoints) if w.mark]
        # how far the aim may lead the tool: the spring's lag at full pace (tracking error of a
        # ramp, 2 zeta v / w0), twice over
        self.max_lead = 2.0 * 2 * zeta * pl["v_free"] / w0
        self.ref = pl["aim"][0].astype(float)
        self.tick()  # tick 0, which the device has already sent from the plan

    def feel(self, fb) -> None:
        dt, wh, kk = self.dt, self.wh, self.pl["k"]
        pull = np.asarray(fb.pull[:kk], dtype=float)
        a = wh * wh * pull  # the device's spring, hand -> proxy (joints: a leader arm's joint springs)
        n = pull / max(float(np.linalg.norm(pull)), 1e-12)
        if fb.in_contact:
            a -= 2 * 0.7 * wh * float(self.v @ n) * n  # the device damps it: no bouncing off
        near, away = 0.0, np.asarray(fb.normal, dtype=float)
        if not self.se3:  # joints: the distance's gradient is the field's direction
            g = np.zeros(kk) if fb.gradient is None else np.asarray(fb.gradient, dtype=float)
            gn = float(g @ g)
            away = g / gn if gn > 1e-24 else np.zeros(kk)  # the joint motion that opens the gap by 1
        if np.isfinite(fb.distance) and 0 < fb.margin < np.inf:  # the field inside the margin: a
            near = 1.0 - fb.distance / fb.margin  # warning about as strong as the arm's own pull
            a += self.w0 * self.w0 * near * fb.margin * 1.5 * away
        self.accel = a
        # the stiff device holds the tremor back along the surface normal near an obstacle
        if fb.in_contact and not self.se3:
            self.normal, self.guard = n, 1.0
        else:
            norm = float(np.linalg.norm(away))
            self.normal = away / norm if norm > 0 else away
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
        lead = float(np.linalg.norm(self.ref - np.asarray(fb.proxy[:kk])))
        self.rho *= float(np.clip(2.0 - lead / self.max_lead, 0.0, 1.0))
        if len(fb.pull) == 6 and fb.in_contact:  # the wrist yields to the felt torque
            self.wrist += dt * (wh * np.asarray(fb.pull[3:], dtype=float) - self.wrist / 0.5)
        elif len(fb.pull) == 6:
            self.wrist -= dt * self.wrist / 0.5

    def tick(self):
        """The next state, the marks passed, and whether this is the last tick."""
        pl, dt, k = self.pl, self.dt, self.k
        total = pl["total"]
        s_prev = self.s
        if self.k > 0:
            self.s = min(total, self.s + pl["v_free"] * pl["pace"][min(2000, int(self.s / pl["step"]))] * dt * self.rho)
        marks = [m for c, m in self.marks if s_prev < c <= self.s or (k == 0 and c == 0.0)]
        r = pl["points"](self.s) + 0.0
        if self.alpha < 1.0:
            true = pl["points"](self.s, pl["P"])
            r = true + self.alpha * (r - true)
        self.ref = r
        self.v += self.kp * (r - self.p) - self.kd * self.v + self.accel * dt
        self.p = self.p + self.v * dt
        self.dr = self.dr * self.decay + np.asarray(pl["noise"][k % pl["n"]])
        t = k * dt
        trem = (pl["amps"] * np.sin(2 * np.pi * pl["freqs"] * t + pl["phases"])).sum(axis=0) * 0.8 + self.dr * 0.3
        if self.s >= total:
            self.docked += dt
        fade = float(np.clip(1.0 - self.docked / pl["settle"], 0.0, 1.0)) if pl["settle"] > 0 else 0.0
        kk = pl["k"]
        shake = self.route.tremor * fade * trem[:kk]
        inward = float(shake @ self.normal)
        if self.guard > 0 and inward < 0:
            shake -= self.guard * inward * self.normal
        self.k += 1
        done = self.docked >= pl["settle"]
        if not self.se3:
            return self.space.enforce_bounds(self.p + shake), marks, done
        self.s_lag += self.lag_a * (self.s - self.s_lag)
        i, frac = locate(pl["cum"], np.array([self.s_lag]))
        quat = slerp(pl["Qa"][i[0]], pl["Qa"][i[0] + 1], frac)[0]
        out = np.empty(7)
        out[:3] = self.p + shake
        rot = quat_from_rotvec(self.wrist + self.route.rot_error * 0.3 * fade * trem[3:])
        out[3:] = quat_normalize(quat_mul(rot, quat))
        return self.space.enforce_bounds(out), marks, done
