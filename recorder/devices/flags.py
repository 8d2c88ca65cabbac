"""The devices' command-line options for ``pathmod teleop``: one group per device, from its config.

Each device's Settings fields marked ``option`` become flags (an option two devices share
appears once and says who takes it); ``--opt KEY=VALUE`` sets any of them; an option of another
device than the one chosen is an error, not ignored.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

from .base import DEVICES, cli_options


def device_options(args, operator: str | None = None) -> dict:
    """The chosen device's options: the common ones (``operator`` when none is given), its own
    config fields given on the command line, and ``--opt KEY=VALUE``; an option of another
    device is an error, not ignored."""
    from pathmod.cli import CliError
    opts = {k: v for k, v in (("rate_hz", args.rate), ("operator", args.operator or operator)) if v}
    own = {name for name, _ in cli_options(DEVICES[args.device].Settings)}
    for name in sorted(all_device_options()):
        if hasattr(args, f"dev_{name}"):  # given (the default is SUPPRESS)
            if name not in own:
                raise CliError(f"--{name.replace('_', '-')} is not an option of the {args.device} device "
                               f"(its options: {', '.join('--' + o.replace('_', '-') for o in sorted(own)) or 'none'})")
            opts[name] = getattr(args, f"dev_{name}")
    for item in args.opt:
        k, sep, v = item.partition("=")
        if not sep:
            raise CliError(f"--opt takes KEY=VALUE, got {item!r}")
        try:
            opts[k] = json.loads(v)
        except json.JSONDecodeError:
            opts[k] = v
    return opts


def all_device_options() -> dict[str, list[str]]:
    """Every registered device's command-line options: option name -> the devices that take it."""
    out: dict[str, list[str]] = {}
    for kind, cls in sorted(DEVICES.items()):
        for name, _ in cli_options(cls.Settings):
            out.setdefault(name, []).append(kind)
    return out


def add_device_options(p) -> None:
    """One option group per device, from its config (an option two devices share appears once)."""
    added: set[str] = set()
    takers = all_device_options()
    for kind, cls in sorted(DEVICES.items()):
        opts = [(n, kw) for n, kw in cli_options(cls.Settings) if n not in added]
        if not opts:
            continue
        g = p.add_argument_group(f"{kind} device options")
        for name, kw in opts:
            added.add(name)
            default = next(f.default for f in dataclasses.fields(cls.Settings) if f.name == name)
            devs = takers[name]
            who = "" if devs == [kind] else f" [{', '.join(devs)}]"
            shown = "" if default is None or kw.get("action") else f" (default: {default})"
            g.add_argument(f"--{name.replace('_', '-')}", dest=f"dev_{name}", default=argparse.SUPPRESS,
                           **{**kw, "help": kw["help"] + shown + who})
