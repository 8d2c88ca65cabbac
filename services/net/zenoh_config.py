"""One place for the zenoh flags every networked command takes (as zenoh-python's examples do).

``-m/--mode``, ``-e/--connect``, ``-l/--listen``, ``-c/--config`` (JSON5 file), ``--cfg KEY:VALUE``
(repeatable; VALUE is JSON5), ``--no-multicast-scouting``; the ``ZENOH_CONFIG`` environment
variable names a config file used when ``-c`` is not given. Flags override the file. Relative
file names inside a config file (a usrpwd dictionary, TLS files) are taken relative to the
file's own directory, so a directory of configs (``pathmod secure init``) works from anywhere.
"""

from __future__ import annotations

import argparse
import json
import os

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
#: how often a session tries its connect endpoints again after losing them (a router restart, a
#: partition): zenoh's default, 1 s doubling to 4 s, made a client wait up to ~4 s after its
#: router was back (3-7 s measured); from 0.1 s growing 1.5x to at most 0.5 s a session is back
#: within about half a second (``pathmod bench faults``), at the cost of one TCP connect attempt
#: per 0.5 s while the router is gone. Applied when the config (file or --cfg) sets none.
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}
# config entries that name files
FILE_KEYS = ("transport/auth/usrpwd/dictionary_file", *(f"transport/link/tls/{k}" for k in (
    "root_ca_certificate", "listen_private_key", "listen_certificate", "connect_private_key", "connect_certificate")))


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("-m", "--mode", choices=("peer", "client", "router"), help="zenoh session mode")
    g.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to connect to, e.g. {DEFAULT_ROUTER} (repeatable)")
    g.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable)")
    g.add_argument("-c", "--config", metavar="FILE", help="zenoh JSON5 config file (default: $ZENOH_CONFIG)")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="set a config key to a JSON5 value, e.g. --cfg 'scouting/gossip/enabled:false'")
    g.add_argument("--no-multicast-scouting", action="store_true", help="disable multicast scouting")


def make_config(mode: str | None = None, connect=(), listen=(), config_file: str | None = None,
                cfg=(), multicast: bool = True, default_connect=(), default_listen=()):
    """A ``zenoh.Config`` from explicit values (what the CLI flags and tests both use).

    ``default_connect``/``default_listen`` apply only when no config file (``-c`` or
    ``ZENOH_CONFIG``) and no explicit endpoints of that kind are given: how the commands find
    the local ``pathmod router`` with no flags at all.
    """
    import zenoh
    config_file = config_file or os.environ.get("ZENOH_CONFIG")
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if config_file:
        _resolve_files(conf, os.path.dirname(os.path.abspath(config_file)))
    if not config_file:
        connect = connect or default_connect
        listen = listen or default_listen
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if not multicast:
        conf.insert_json5("scouting/multicast/enabled", "false")
    for item in cfg:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ValueError(f"--cfg takes KEY:VALUE, got {item!r}")
        conf.insert_json5(key, value)
    if _get(conf, "connect/retry") is None:
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    return conf


def _get(conf, key):
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # not set, or not a key of this zenoh version
        return None


def _resolve_files(conf, base: str) -> None:
    for key in FILE_KEYS:
        v = _get(conf, key)
        if isinstance(v, str) and v and not os.path.isabs(v) and os.path.exists(os.path.join(base, v)):
            conf.insert_json5(key, json.dumps(os.path.join(base, v)))


def config_identity(conf) -> tuple[str, str] | None:
    """``(role, name)`` of a ``pathmod secure`` config (its ``metadata/pathmod``), else None."""
    m = _get(conf, "metadata")
    m = m.get("pathmod") if isinstance(m, dict) else None
    if isinstance(m, dict) and isinstance(m.get("role"), str) and isinstance(m.get("name"), str):
        return m["role"], m["name"]
    return None


def config_from_args(args: argparse.Namespace, default_mode: str | None = None, default_connect=(),
                     default_listen=()):
    return make_config(args.mode or default_mode, args.connect, args.listen, args.config, args.cfg,
                       multicast=not args.no_multicast_scouting, default_connect=default_connect,
                       default_listen=default_listen)


def describe_config(conf) -> str:
    """One line naming the mode and endpoints, for a command's start-up message."""
    mode = _get(conf, "mode") or "peer"
    listen = _get(conf, "listen/endpoints")
    if isinstance(listen, dict):
        listen = listen.get(mode)
    ident = config_identity(conf)
    who = f", as {ident[0]} {ident[1]!r}" if ident else ""
    return f"mode {mode}, connect {_get(conf, 'connect/endpoints') or []}, listen {listen or []}{who}"


def loopback_config(port: int, *, listen: bool = False, mode: str = "peer"):
    """A session on 127.0.0.1:``port`` with multicast scouting off (tests and the demo)."""
    ep = f"tcp/127.0.0.1:{port}"
    return make_config(mode, connect=() if listen else (ep,), listen=(ep,) if listen else (), multicast=False)
