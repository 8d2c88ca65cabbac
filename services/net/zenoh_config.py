"""One place for the zenoh flags every networked command takes (as zenoh-python's examples do).

``-m/--mode``, ``-e/--connect``, ``-l/--listen``, ``-c/--config`` (JSON5 file), ``--cfg KEY:VALUE``
(repeatable; VALUE is JSON5), ``--multicast-scouting``; the ``ZENOH_CONFIG`` environment
variable names a config file used when ``-c`` is not given. Flags override the file. Relative
file names inside a config file (a usrpwd dictionary, TLS files) are taken relative to the
file's own directory, so a directory of configs (``pathmod secure init``) works from anywhere.

Safe by default (issue 23): a command given no mode is a zenoh *client* of the router (a client
listens on nothing and meets the others through the router, also where there is no multicast);
multicast scouting is off unless ``--multicast-scouting`` (or a ``--cfg``) asks for it; a peer (``-m peer``) given no ``-l`` listens on 127.0.0.1 only
(zenoh's own default is every interface); ``pathmod router`` listens on 127.0.0.1 only.
Every session caps the size of one message (``WIRE_CAPS``) at what the protocol itself accepts,
so a 500 MB query is refused by the transport instead of being buffered.
"""

from __future__ import annotations

import argparse
import json
import os

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
LOOPBACK_ANY = "tcp/127.0.0.1:0"
#: how often a session tries its connect endpoints again after losing them (a router restart, a
#: partition): zenoh's default, 1 s doubling to 4 s, made a client wait up to ~4 s after its
#: router was back (3-7 s measured); from 0.1 s growing 1.5x to at most 0.5 s a session is back
#: within about half a second (``pathmod bench faults``), at the cost of one TCP connect attempt
#: per 0.5 s while the router is gone. Applied when the config (file or --cfg) sets none.
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}
#: zenoh's own limit on one message (1 GiB): a session still at it gets ``MAX_MESSAGE_BYTES``
ZENOH_DEFAULT_MAX_MESSAGE = 1 << 30
#: the largest message the protocol sends: a recorder's ``get`` reply with two paths (recorded and
#: repaired) of the repair protocol's largest (services.net.protocol.Limits.max_bytes, 16 MiB), plus
#: a megabyte of headers and metadata; anything larger is refused by the transport
MAX_MESSAGE_BYTES = 2 * 16 * 1024 * 1024 + 1024 * 1024
#: zenoh closes a link when a BLOCK put has waited this long for room in a full transmission
#: queue (microseconds; its default is 5 s). On a device that is also how long its 1 kHz loop
#: stands still: cut off from the router by a blackhole, the device's 5 s put froze the loop and
#: closed the link 5.7 s in; zenoh reconnects only once the close is done, and closing a TCP link
#: with unsent bytes takes the flush (2.5 s) and SO_LINGER (10 s, fixed in the wheel), so after a
#: 10 s partition the device was back up to 8 s late, past the recorder's resume_timeout (issue 23:
#: the flaky netns test). At 1 s the loop stands still 1 s, the close starts ~1.6 s in and is over
#: by ~14 s in at worst, not ~18 s (the usual case, the close ending at the heal, is no faster:
#: heard again 0.22-0.47 s after it in 9 runs, 0.44-0.48 s in 6 runs before).
DEVICE_BLOCK_CLOSE_US = 1_000_000
BLOCK_CLOSE_KEY = "transport/link/tx/queue/congestion_control/block/wait_before_close"
ZENOH_DEFAULT_BLOCK_CLOSE_US = 5_000_000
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
    g.add_argument("--multicast-scouting", action="store_true",
                   help="find peers and routers by multicast (off by default: every session is a client of the router)")
    g.add_argument("--no-multicast-scouting", action="store_true",
                   help="(the default; kept so that older command lines still work)")


def make_config(mode: str | None = None, connect=(), listen=(), config_file: str | None = None,
                cfg=(), multicast: bool = False, default_connect=(), default_listen=(), default_mode=None):
    """A ``zenoh.Config`` from explicit values (what the CLI flags and tests both use).

    ``default_connect``/``default_listen``/``default_mode`` apply only when no config file
    (``-c`` or ``ZENOH_CONFIG``) and no explicit value of that kind are given: how the commands
    find the local ``pathmod router`` with no flags at all. Scouting (multicast and gossip) is
    off unless ``multicast``; a ``--cfg`` item (applied last) can still turn it on.
    """
    import zenoh
    config_file = config_file or os.environ.get("ZENOH_CONFIG")
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if config_file:
        _resolve_files(conf, os.path.dirname(os.path.abspath(config_file)))
    if not config_file:
        connect = connect or default_connect
        listen = listen or default_listen
        mode = mode or default_mode
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    eff_mode = _get(conf, "mode") or "peer"
    if not listen and eff_mode == "peer" and not config_file:
        # zenoh's peer default is tcp/[::]:0, every interface: a peer asked for with no -l listens
        # on loopback only (peers meet each other directly, learning where from the router's
        # gossip: a router does not relay between peers)
        conf.insert_json5("listen/endpoints", json.dumps([LOOPBACK_ANY]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    # (gossip is left on: it goes only to sessions already connected, and is how peers behind a
    # router learn where the others listen; `pathmod secure` turns it off, every session a client)
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if _get(conf, "transport/link/rx/max_message_size") == ZENOH_DEFAULT_MAX_MESSAGE:
        conf.insert_json5("transport/link/rx/max_message_size", json.dumps(MAX_MESSAGE_BYTES))
    for item in cfg:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ValueError(f"--cfg takes KEY:VALUE, got {item!r}")
        conf.insert_json5(key, value)
    if _get(conf, "connect/retry") is None:
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    return conf


#: sessions one router accepts at once (zenoh's default is 1000): operators, recorders, services
#: and viewers of one lab, with room to spare; a flood of connections is refused beyond it
MAX_SESSIONS = 256
#: history queries one link may send per device key each second (a recorder asks a few per gap;
#: 400 viewer queries a second made a device send 2 GB in 20 s, issue 23)
HISTORY_QUERIES_HZ = 50.0
#: one history reply: 500 samples (recorder.teleop.HISTORY_BATCH) of a 64-D joint space with proxy
#: are about 700 kB
MAX_HISTORY_REPLY = 2 * 1024 * 1024


def wire_caps(prefix: str = "pathmod", router: bool = True) -> dict:
    """The caps a generated config (``pathmod router``, ``pathmod secure init``) sets, from the
    protocol's own limits: one message at most ``MAX_MESSAGE_BYTES``; on the router, at most
    ``MAX_SESSIONS`` sessions, device messages no larger than a sample may be
    (capture.MAX_SAMPLE_BYTES), history replies no larger than a batch and history
    queries at most ``HISTORY_QUERIES_HZ`` per key and link (``low_pass_filter`` and
    ``downsampling``, applied where messages enter the router)."""
    from .capture import MAX_SAMPLE_BYTES
    caps: dict = {"transport": {"link": {"rx": {"max_message_size": MAX_MESSAGE_BYTES}}}}
    if not router:
        return caps
    caps["transport"]["unicast"] = {"max_sessions": MAX_SESSIONS}
    t = f"{prefix}/teleop"
    caps["low_pass_filter"] = [
        {"id": "device-messages", "flows": ["ingress"], "messages": ["put"], "key_exprs": [f"{t}/**"],
         "size_limit": MAX_SAMPLE_BYTES},
        {"id": "history-replies", "flows": ["ingress"], "messages": ["reply"], "key_exprs": [f"{t}/*/history"],
         "size_limit": MAX_HISTORY_REPLY},
        {"id": "control-requests", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [f"{prefix}/recorder/**", f"{t}/**"], "size_limit": MAX_SAMPLE_BYTES},
    ]
    caps["downsampling"] = [
        {"id": "history-queries", "flows": ["ingress"], "messages": ["query"],
         "rules": [{"key_expr": f"{t}/*/history", "freq": HISTORY_QUERIES_HZ}]},
    ]
    return caps


def apply_caps(conf, prefix: str = "pathmod", router: bool = True) -> None:
    """``wire_caps`` inserted into ``conf`` (a ``zenoh.Config``) where it sets nothing itself."""
    caps = wire_caps(prefix, router)
    conf.insert_json5("transport/link/rx/max_message_size", json.dumps(MAX_MESSAGE_BYTES))
    if router:
        if _get(conf, "transport/unicast/max_sessions") == 1000:
            conf.insert_json5("transport/unicast/max_sessions", json.dumps(MAX_SESSIONS))
        for key in ("low_pass_filter", "downsampling"):
            if not _get(conf, key):
                conf.insert_json5(key, json.dumps(caps[key]))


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


def device_config(conf):
    """``conf`` for a device's session (``pathmod teleop``): ``DEVICE_BLOCK_CLOSE_US`` where the
    config keeps zenoh's default; returns ``conf``."""
    if _get(conf, BLOCK_CLOSE_KEY) == ZENOH_DEFAULT_BLOCK_CLOSE_US:
        conf.insert_json5(BLOCK_CLOSE_KEY, json.dumps(DEVICE_BLOCK_CLOSE_US))
    return conf


def config_from_args(args: argparse.Namespace, default_mode: str | None = "client", default_connect=(),
                     default_listen=()):
    """The session a command opens: with no flags, a client of the local router (``default_mode``
    applies only without a config file, which names its own mode)."""
    return make_config(args.mode, args.connect, args.listen, args.config, args.cfg,
                       multicast=getattr(args, "multicast_scouting", False), default_connect=default_connect,
                       default_listen=default_listen, default_mode=default_mode)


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
