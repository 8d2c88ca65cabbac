"""The one interface every input device implements, and the registry that picks one by name.

A device produces, each time :meth:`Device.read` is called, the latest :class:`Command`: the
agent's configuration, the buttons held, and the episode events raised since the previous read.
The teleop loop calls ``read()`` at the device's fixed rate (``rate_hz``), so a device that
integrates velocities uses ``1 / rate_hz`` as its time step. Devices hold resources (a terminal
in raw mode, a HID handle), hence ``open``/``close`` and the context manager.

A new device is one module in ``recorder/devices/`` with a class decorated by
``@register_device("name")`` and one import line in ``recorder/devices/__init__.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DEVICES: dict[str, type["Device"]] = {}


class DeviceError(RuntimeError):
    """A device that cannot be opened or used (missing hardware, unsupported scene, ...)."""


def register_device(name: str):
    def deco(cls):
        if name in DEVICES:
            raise ValueError(f"device {name!r} is already registered")
        cls.kind = name
        DEVICES[name] = cls
        return cls
    return deco


def make_device(name: str, scene, **options) -> "Device":
    """An unopened device of kind ``name`` for ``scene`` (options go to its constructor)."""
    try:
        cls = DEVICES[name]
    except KeyError:
        raise DeviceError(f"unknown device {name!r} (available: {', '.join(sorted(DEVICES))})") from None
    return cls(scene, **options)


@dataclass
class Command:
    q: np.ndarray  # the agent's configuration (the scene's space)
    buttons: int = 0  # bit mask of the buttons held
    events: list = field(default_factory=list)  # [{"event": "start"|"stop"|"mark"|..., ...}]
    done: bool = False  # the device has nothing more to send (route finished, quit key)


class Device:
    """Base class: subclasses set ``rate_hz`` and implement ``_open``, ``read`` and ``_close``."""

    kind = "device"
    rate_hz: float = 100.0

    def __init__(self, scene, rate_hz: float | None = None, operator: str = ""):
        self.scene = scene
        if rate_hz is not None:
            if not rate_hz > 0:
                raise DeviceError("rate must be positive")
            self.rate_hz = float(rate_hz)
        self.operator = operator
        self.is_open = False

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def open(self) -> "Device":
        if not self.is_open:
            self._open()
            self.is_open = True
        return self

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            self._close()

    def read(self) -> Command:  # pragma: no cover - abstract
        raise NotImplementedError

    def info(self) -> dict:
        """What the recorder stores with an episode (see messages.device_info)."""
        return {"kind": self.kind, "rate_hz": self.rate_hz, "operator": self.operator}

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()
