"""Keyboard teleoperation in a terminal: no GUI, the terminal in cbreak mode.

Keys (lower case; upper case moves 4x faster):

====================  ===========================================
w / s                 +x / -x (world frame)
a / d                 +y / -y
r / f                 +z / -z
u / o                 roll  + / -  (about the agent's x axis)
i / k                 pitch + / -  (about y)
j / l                 yaw   + / -  (about z)
space                 start / stop an episode
m                     mark (a labelled point in the episode)
x                     discard the current episode
q                     quit (stops a running episode first)
====================  ===========================================

A terminal sends a key once, then repeats it while held (after a delay of about 0.25-0.5 s), so a
key counts as held for ``hold`` seconds after its last byte. Velocities are integrated at the
device's fixed rate (100 Hz by default) into SE(3) configurations; time is counted in ticks, so
the motion depends only on the bytes read, not on wall-clock jitter. With collision feedback
(``feel``) each tick integrates from the proxy, as the SpaceMouse does.
"""

from __future__ import annotations

import os
import select
import sys

from dataclasses import dataclass

import numpy as np

from .twist import integrate_twist
from .base import Command, Device, DeviceSettings, DeviceError, option, register_device

# key -> (index into the 6-vector twist [vx vy vz wx wy wz], sign)
AXES = {"w": (0, 1), "s": (0, -1), "a": (1, 1), "d": (1, -1), "r": (2, 1), "f": (2, -1),
        "u": (3, 1), "o": (3, -1), "i": (4, 1), "k": (4, -1), "j": (5, 1), "l": (5, -1)}
EVENT_KEYS = {" ": "toggle", "m": "mark", "x": "discard", "q": "quit"}


def start_pose(scene) -> np.ndarray:
    if scene.start is not None:
        return np.array(scene.start, dtype=float)
    lo, hi = np.asarray(scene.space.low), np.asarray(scene.space.high)
    return np.concatenate([(lo + hi) / 2, [1.0, 0, 0, 0]])


def default_speeds(scene) -> tuple[float, float]:
    """Linear speed (scene units/s): 5% of the workspace diagonal; angular: 0.8 rad/s."""
    ext = float(np.linalg.norm(np.subtract(scene.space.high, scene.space.low)))
    return 0.05 * ext, 0.8


@dataclass(frozen=True)
class KeyboardSettings(DeviceSettings):
    hold: float = option(0.3, "seconds an axis stays held after its key (bridges key-repeat gaps)")
    linear_speed: float | None = option(None, "translation speed, scene units/s (default: 5%% of the workspace diagonal)")
    angular_speed: float | None = option(None, "rotation speed, rad/s (default: 0.8)")
    fd: int | None = option(None, "the terminal's file descriptor (default: stdin)", cli=False)
    status: object = option(None, "where contact is shown (a text stream; default: stderr)", cli=False)


@register_device("keyboard", KeyboardSettings)
class KeyboardDevice(Device):
    rate_hz = 100.0
    usage = "keys: w/s a/d r/f move, u/o i/k j/l rotate, space start/stop, m mark, x discard, q quit"

    def __init__(self, scene, config: KeyboardSettings | None = None, **options):
        super().__init__(scene, config, **options)
        c = self.config
        self.operator = self.operator or os.environ.get("USER", "keyboard")
        if scene.space.kind != "se3":
            raise DeviceError("keyboard teleop drives SE(3) agents only")
        self.fd = sys.stdin.fileno() if c.fd is None else c.fd
        self.hold_ticks = max(1, int(round(c.hold * self.rate_hz)))
        lin, ang = default_speeds(scene)
        self.linear_speed = c.linear_speed or lin
        self.angular_speed = c.angular_speed or ang
        self.q = start_pose(scene)
        self._contact = False  # the last feedback's contact state, shown when it changes
        self._until = np.zeros(6, dtype=np.int64)  # tick until which each axis is held
        self._sign = np.zeros(6)
        self._fast = np.ones(6)
        self._tick = 0
        self._recording = False
        self._done = False
        self._saved = None

    def _open(self) -> None:
        import termios
        import tty
        if not os.isatty(self.fd):
            raise DeviceError("keyboard teleop needs a terminal (stdin is not a tty)")
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)  # keys arrive one by one, no echo; Ctrl-C still interrupts

    def _close(self) -> None:
        import termios
        if self._saved is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None

    def _pending(self) -> str:
        out = []
        while select.select([self.fd], [], [], 0)[0]:
            b = os.read(self.fd, 256)
            if not b:
                break
            out.append(b.decode("latin-1"))
        return "".join(out)

    def read(self) -> Command:
        if not self.is_open:
            raise DeviceError("device is not open")
        events = []
        for ch in self._pending():
            key = ch.lower()
            if key in AXES:
                i, sign = AXES[key]
                self._sign[i] = sign
                self._fast[i] = 4.0 if ch.isupper() else 1.0
                self._until[i] = self._tick + self.hold_ticks
            elif key in EVENT_KEYS and not self._done:
                what = EVENT_KEYS[key]
                if what == "toggle":
                    self._recording = not self._recording
                    events.append({"event": "start" if self._recording else "stop"})
                elif what == "quit":
                    if self._recording:
                        events.append({"event": "stop"})
                        self._recording = False
                    self._done = True
                elif what == "discard":
                    if self._recording:
                        events.append({"event": "discard"})
                        self._recording = False
                else:
                    events.append({"event": "mark", "label": f"key@{self._tick}"})
        active = self._until > self._tick
        twist = np.where(active, self._sign * self._fast, 0.0)
        v = twist[:3] * self.linear_speed
        w = twist[3:] * self.angular_speed
        if np.any(active):
            # translations in the world frame, rotations about the agent's own axes
            self.q = integrate_twist(self.q, v, np.zeros(3), self.dt, "world", self.scene.space)
            self.q = integrate_twist(self.q, np.zeros(3), w, self.dt, "body", self.scene.space)
        self._tick += 1
        return Command(self.q.copy(), buttons=int(self._recording), events=events, done=self._done)

    def feel(self, feedback) -> None:
        """The keys give velocities, so, as the SpaceMouse does, the next tick integrates from the
        proxy (a held key slides the pose along an obstacle instead of driving it through); and
        contact shows in the terminal: one line when it begins (with the depth and the normal)
        and one when it ends, so a held key does not flood the screen."""
        self.q = np.array(feedback.proxy, dtype=float)
        if feedback.in_contact == self._contact:
            return
        self._contact = feedback.in_contact
        out = self.config.status or sys.stderr
        if feedback.in_contact:
            n = ", ".join(f"{x:+.2f}" for x in feedback.normal)
            out.write(f"\r[contact] depth {feedback.depth:.3g}, normal ({n}): the proxy holds at the surface\n")
        else:
            out.write("\r[free]\n")
        out.flush()


KeyboardConfig = KeyboardSettings  # the old name, kept for one release
