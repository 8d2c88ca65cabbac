"""Input devices behind one interface (base.Device), chosen by name: ``make_device(name, scene)``."""

from .base import (DEVICES, Command, Device, DeviceConfig, DeviceSettings, DeviceError, cli_options, make_device,
                   option, register_device)
from . import scripted, keyboard, spacemouse  # noqa: F401  (each registers itself)

__all__ = ["DEVICES", "Command", "Device", "DeviceConfig", "DeviceSettings", "DeviceError", "cli_options", "make_device", "option",
           "register_device"]
