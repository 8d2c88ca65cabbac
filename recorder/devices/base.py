"""The one interface every input device implements, its options, and the registry by name.

A device produces, each time :meth:`Device.read` is called, the latest :class:`Command`: the
agent's configuration, the buttons held, and the episode events raised since the previous read.
The teleop loop calls ``read()`` at the device's fixed rate (``rate_hz``), so a device that
integrates velocities uses ``1 / rate_hz`` as its time step. Devices hold resources (a terminal
in raw mode, a HID handle), hence ``open``/``close`` and the context manager.

Each device declares its options as a frozen settings dataclass (a :class:`DeviceSettings`
subclass, one :func:`option` per field, validated in ``__post_init__``) and registers both under
one name, as LeRobot's teleoperators do::

    @dataclass(frozen=True)
    class GamepadSettings(DeviceSettings):
        deadzone: float = option(0.1, "stick deadzone, 0..1")

    @register_device("gamepad", GamepadSettings)
    class GamepadDevice(Device): ...

``pathmod teleop`` turns every settings field into a command-line option (``--deadzone``), so a
new device is one module in ``recorder/devices/`` plus its import line in
``recorder/devices/__init__.py``; nothing else names it.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field

import numpy as np

DEVICES: dict[str, type["Device"]] = {}


class DeviceError(RuntimeError):
    """A device that cannot be opened or used (missing hardware, unsupported scene, bad option)."""


def option(default, help: str = "", *, cli: bool = True, choices=None, type=None):
    """A config field: its default, a one-line help (shown by ``pathmod teleop --help``), and
    whether it is a command-line option (``cli=False`` for Python-only values such as a file
    descriptor or a callable back end)."""
    return field(default=default, metadata={"help": help, "cli": cli, "choices": choices, "type": type})


@dataclass(frozen=True)
class DeviceSettings:
    """The options every device takes (on the CLI: ``--rate`` and ``--operator``)."""

    rate_hz: float | None = option(None, "samples per second (default: the device's own rate)", cli=False)
    operator: str = option("", "operator name stored with the episodes (default: the device's)", cli=False)

    def __post_init__(self):
        if self.rate_hz is not None and not self.rate_hz > 0:
            raise DeviceError("rate must be positive")


def register_device(name: str, config: type[DeviceSettings] = DeviceSettings):
    """Register a :class:`Device` subclass as ``name`` with its options ``config``."""
    if not (isinstance(config, type) and issubclass(config, DeviceSettings)):
        raise TypeError(f"device {name!r}: config must be a DeviceSettings subclass, got {config!r}")

    def deco(cls):
        if name in DEVICES:
            raise ValueError(f"device {name!r} is already registered")
        cls.kind, cls.Settings = name, config
        cls.Config = config  # the name before *Settings was made one (kept for one release)
        DEVICES[name] = cls
        return cls
    return deco


def make_device_settings(config: type[DeviceSettings], kind: str, **options) -> DeviceSettings:
    """``config(**options)``, with an unknown option named clearly (and the known ones listed)."""
    known = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise DeviceError(f"device {kind!r} has no option {', '.join(map(repr, unknown))} "
                          f"(its options: {', '.join(sorted(known))})")
    return config(**options)


def make_device(name: str, scene, **options) -> "Device":
    """An unopened device of kind ``name`` for ``scene`` (``options``: fields of its config)."""
    try:
        cls = DEVICES[name]
    except KeyError:
        raise DeviceError(f"unknown device {name!r} (available: {', '.join(sorted(DEVICES))})") from None
    return cls(scene, make_device_settings(cls.Settings, name, **options))


def cli_options(config: type[DeviceSettings]) -> list[tuple[str, dict]]:
    """The command-line options of a device config: ``[(field name, argparse keywords)]``, one
    per field marked ``cli`` (type from the field's annotation, or the ``type`` of its option)."""
    out = []
    for f in dataclasses.fields(config):
        if not f.metadata.get("cli", False):
            continue
        typ = f.metadata.get("type") or _plain_type(typing.get_type_hints(config)[f.name])
        kw = {"help": f.metadata.get("help", ""), "metavar": f.name.upper()}
        if typ is bool:
            kw = {"help": kw["help"], "action": "store_true"}
        else:
            kw["type"] = typ
            if f.metadata.get("choices"):
                kw["choices"] = f.metadata["choices"]
                del kw["metavar"]  # argparse shows the choices instead
        out.append((f.name, kw))
    return out


def _plain_type(hint):
    """``float | None`` -> float; a plain type as is."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    typ = args[0] if len(args) == 1 else hint
    if typ not in (int, float, str, bool):
        raise TypeError(f"a command-line option needs int, float, str or bool (or option(type=...)), not {hint}")
    return typ


@dataclass
class Command:
    q: np.ndarray  # the agent's configuration (the scene's space)
    buttons: int = 0  # bit mask of the buttons held
    events: list = field(default_factory=list)  # [{"event": "start"|"stop"|"mark"|..., ...}]
    done: bool = False  # the device has nothing more to send (route finished, quit key)


class Device:
    """Base class: subclasses set ``rate_hz`` and implement ``_open``, ``read`` and ``_close``.

    ``Device(scene, config)`` or ``Device(scene, **options)`` (the fields of its ``Settings``).
    ``usage``, when set, is what ``pathmod teleop`` tells the operator before the device starts.
    """

    kind = "device"
    Settings: type[DeviceSettings] = DeviceSettings
    Config = Settings  # the old name, kept for one release
    rate_hz: float = 100.0
    usage: str | None = None

    def __init__(self, scene, config: DeviceSettings | None = None, **options):
        if config is None:
            config = make_device_settings(self.Settings, self.kind, **options)
        elif options:
            raise TypeError("give a config or options, not both")
        self.scene, self.config = scene, config
        if config.rate_hz is not None:
            self.rate_hz = float(config.rate_hz)
        self.operator = config.operator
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

    def feel(self, feedback) -> None:
        """The collision feedback of the sample just read (a ``pathmod.feedback.FeedbackResult``),
        before the next ``read()``; devices that render or use it override this."""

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


#: the names before the *Settings naming was made one (kept for one release)
DeviceConfig = DeviceSettings
make_config = make_device_settings
