"""3Dconnexion SpaceMouse: six axes mapped to a twist (in the agent's frame), two buttons.

Backends (``backend=``): ``"pyspacemouse"`` (the optional extra ``pip install pathmod[spacemouse]``;
needs ``hidapi``), ``"hidraw"`` (reads ``/dev/hidrawN`` directly and decodes the reports itself
with :func:`decode_report`; no extra package), or any callable returning the latest
:class:`AxisState` (what the tests use with recorded readings).

Mapping: pushing the cap forward (+y on the device) moves the agent along its +x, left (-x on the
device) along +y, lifting it along +z; tilting and twisting it roll, pitch and yaw the agent.
Readings inside ``deadzone`` are zero (a resting cap is never perfectly still), the rest is
rescaled so motion starts smoothly at the dead-zone edge. Buttons act on release: left starts /
stops an episode, right marks, and both held together (in any order) discard the episode.

Linux permissions (udev rule, e.g. ``/etc/udev/rules.d/99-spacemouse.rules``)::

    KERNEL=="hidraw*", ATTRS{idVendor}=="256f", MODE="0666"
    KERNEL=="hidraw*", ATTRS{idVendor}=="046d", ATTRS{idProduct}=="c6*", MODE="0666"

then ``sudo udevadm control --reload-rules && sudo udevadm trigger`` and re-plug the device.
"""

from __future__ import annotations

import os
import select
import struct
from dataclasses import dataclass, replace

import numpy as np

from .twist import integrate_twist
from .base import Command, Device, DeviceSettings, DeviceError, option, register_device
from .keyboard import default_speeds, start_pose

#: full-scale raw count of a 3Dconnexion axis (readings are divided by it to give [-1, 1])
FULL_SCALE = 350.0


@dataclass(frozen=True)
class AxisState:
    """One reading, axes in [-1, 1] (pyspacemouse's convention), buttons as a list of 0/1."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    buttons: tuple = (0, 0)


def decode_report(report: bytes, state: AxisState) -> AxisState:
    """Update ``state`` from one raw HID report of a 3Dconnexion device.

    Report 1: translation x, y, z as little-endian int16 (older devices, 7 bytes), or translation
    then rotation (newer devices, 13 bytes); report 2: rotation (pitch, roll, yaw) as int16;
    report 3: the button bit mask. Other reports (LEDs, battery) are ignored. The device's z
    points down and its y toward the user; they are flipped here to a right-handed up/forward frame.
    """
    if not report:
        return state
    rid, body = report[0], bytes(report[1:])

    def axes(b):
        a, c, d = struct.unpack("<hhh", b[:6])
        return a / FULL_SCALE, c / FULL_SCALE, d / FULL_SCALE

    clip = lambda v: float(np.clip(v, -1.0, 1.0))  # noqa: E731
    if rid == 1 and len(body) >= 6:
        x, y, z = axes(body)
        state = replace(state, x=clip(x), y=clip(-y), z=clip(-z))
        if len(body) >= 12:
            p, r, yw = axes(body[6:])
            state = replace(state, pitch=clip(-p), roll=clip(-r), yaw=clip(-yw))
    elif rid == 2 and len(body) >= 6:
        p, r, yw = axes(body)
        state = replace(state, pitch=clip(-p), roll=clip(-r), yaw=clip(-yw))
    elif rid == 3 and len(body) >= 1:
        state = replace(state, buttons=(body[0] & 1, (body[0] >> 1) & 1))
    return state


def twist_from_state(s: AxisState, deadzone: float, linear: float, angular: float):
    """(v, w) in the agent's frame from one reading (see the module docstring for the mapping)."""
    raw = np.array([s.y, -s.x, s.z, s.roll, s.pitch, s.yaw], dtype=float)
    mag = np.abs(raw)
    scaled = np.where(mag > deadzone, np.sign(raw) * (mag - deadzone) / (1 - deadzone), 0.0)
    return scaled[:3] * linear, scaled[3:] * angular


class _HidrawReader:
    """Latest state from ``/dev/hidrawN`` (non-blocking; reports decoded by decode_report)."""

    def __init__(self, path: str | None):
        path = path or _find_hidraw()
        try:
            self.fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        except OSError as e:
            raise DeviceError(f"cannot open {path}: {e} (see the udev rule in docs/recorder.md)") from None
        self.state = AxisState()

    def __call__(self) -> AxisState:
        while select.select([self.fd], [], [], 0)[0]:
            try:
                rep = os.read(self.fd, 64)
            except BlockingIOError:
                break
            self.state = decode_report(rep, self.state)
        return self.state

    def close(self):
        os.close(self.fd)


def _find_hidraw() -> str:
    for name in sorted(os.listdir("/sys/class/hidraw")) if os.path.isdir("/sys/class/hidraw") else []:
        try:
            uevent = open(f"/sys/class/hidraw/{name}/device/uevent").read()
        except OSError:
            continue
        if "0000256F" in uevent.upper() or "0000046D:0000C6" in uevent.upper():
            return f"/dev/{name}"
    raise DeviceError("no 3Dconnexion device found under /sys/class/hidraw")


class _PySpaceMouseReader:
    def __init__(self):
        try:
            import pyspacemouse
        except ImportError:
            raise DeviceError("the spacemouse device needs pyspacemouse: pip install 'pathmod[spacemouse]'"
                              " (or use backend='hidraw')") from None
        self._m = pyspacemouse
        if not pyspacemouse.open():
            raise DeviceError("pyspacemouse found no SpaceMouse (is it plugged in? see the udev rule)")

    def __call__(self) -> AxisState:
        s = self._m.read()
        return AxisState(s.x, s.y, s.z, s.roll, s.pitch, s.yaw, tuple(s.buttons[:2]) + (0,) * (2 - len(s.buttons[:2])))

    def close(self):
        self._m.close()


BACKENDS = {"pyspacemouse": lambda path: _PySpaceMouseReader(), "hidraw": _HidrawReader}


@dataclass(frozen=True)
class SpaceMouseSettings(DeviceSettings):
    backend: object = option("pyspacemouse", "how to read the device (or, in Python, a callable returning "
                             "an AxisState)", choices=tuple(BACKENDS), type=str)
    hidraw: str | None = option(None, "the /dev/hidrawN node the hidraw back end reads (default: the first SpaceMouse found)")
    deadzone: float = option(0.08, "fraction of full deflection ignored, 0..1")
    linear_speed: float | None = option(None, "translation speed at full deflection, scene units/s (default: 5%% of "
                                        "the scene's extent)")
    angular_speed: float | None = option(None, "rotation speed at full deflection, rad/s (default: 0.8)")

    def __post_init__(self):
        super().__post_init__()
        if not 0 <= self.deadzone < 1:
            raise DeviceError("deadzone must be in [0, 1)")
        if not callable(self.backend) and self.backend not in BACKENDS:
            raise DeviceError(f"unknown SpaceMouse backend {self.backend!r} ({', '.join(BACKENDS)} or a callable)")


@register_device("spacemouse", SpaceMouseSettings)
class SpaceMouseDevice(Device):
    rate_hz = 100.0

    def __init__(self, scene, config: SpaceMouseSettings | None = None, **options):
        super().__init__(scene, config, **options)
        c = self.config
        self.operator = self.operator or os.environ.get("USER", "spacemouse")
        if scene.space.kind != "se3":
            raise DeviceError("SpaceMouse teleop drives SE(3) agents only")
        self.backend, self.hidraw, self.deadzone = c.backend, c.hidraw, c.deadzone
        lin, ang = default_speeds(scene)
        self.linear_speed = c.linear_speed or lin
        self.angular_speed = c.angular_speed or ang
        self.q = start_pose(scene)
        self._reader = None
        self._prev = (0, 0)
        self._first = 0  # the button pressed first in the current press
        self._chord = False  # both buttons were down during the current press
        self._recording = False

    def _open(self) -> None:
        self._reader = self.backend if callable(self.backend) else BACKENDS[self.backend](self.hidraw)

    def _close(self) -> None:
        close = getattr(self._reader, "close", None)
        if close:
            close()
        self._reader = None

    def read(self) -> Command:
        if not self.is_open:
            raise DeviceError("device is not open")
        s = self._reader()
        v, w = twist_from_state(s, self.deadzone, self.linear_speed, self.angular_speed)
        self.q = integrate_twist(self.q, v, w, self.dt, "body", self.scene.space)
        b = (int(bool(s.buttons[0])) if len(s.buttons) > 0 else 0, int(bool(s.buttons[1])) if len(s.buttons) > 1 else 0)
        # buttons act on release, so pressing both (never exactly at once by hand) is a chord
        # (discard) and not a start/stop followed by a mark
        events = []
        if b == (1, 1):
            self._chord = True
        if any(b) and not any(self._prev):
            self._first = 0 if b[0] else 1
        if not any(b) and any(self._prev):
            if self._chord:
                if self._recording:
                    events.append({"event": "discard"})
                    self._recording = False
            elif self._first == 0:
                self._recording = not self._recording
                events.append({"event": "start" if self._recording else "stop"})
            else:
                events.append({"event": "mark", "label": "button"})
            self._chord = False
        self._prev = b
        return Command(self.q.copy(), buttons=b[0] | (b[1] << 1), events=events)

    def feel(self, feedback) -> None:
        """A velocity device has no position of its own to spring back to: the next twist moves
        the proxy, so the pose slides along obstacles instead of drifting into them."""
        self.q = np.array(feedback.proxy, dtype=float)


SpaceMouseConfig = SpaceMouseSettings  # the old name, kept for one release
