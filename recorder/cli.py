"""Capture commands: ``pathmod teleop``, ``pathmod serve recorder``, ``pathmod recorder OP``,
``pathmod demo``.

zenoh (and the device back ends) are imported only inside the command functions, so building
the parser stays cheap.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import threading

from services.net.control import CONTROL_OPS
from services.net.keys import DEFAULT_PREFIX


def _zargs(p, prefix: str = DEFAULT_PREFIX):
    from services.net.zenoh_config import add_zenoh_args
    add_zenoh_args(p)
    p.add_argument("--prefix", default=prefix, help=f"key expression prefix (default: {prefix})")


def cmd_teleop(args) -> int:
    import zenoh
    from pathmod.cli import CliError
    from pathmod.scenes import load_scene
    from services.net.zenoh_config import DEFAULT_ROUTER, config_from_args, config_identity, device_config
    from .client import wait_for_recorder
    from .devices import DeviceError, make_device
    from .devices.flags import device_options
    from pathmod.realtime import RealtimeSettings

    from .teleop import teleop
    scene = load_scene(args.scene, agent=args.agent, joints=tuple(j for j in (args.joints or "").split(",") if j),
                       keyframe=args.keyframe, self_collision=False if args.no_self_collision else None)
    conf = device_config(config_from_args(args, default_connect=(DEFAULT_ROUTER,)))
    # under a `pathmod secure` operator identity the router passes only its own devices, NAME.<...>
    ident = config_identity(conf)
    owner = ident[1] if ident and ident[0] == "operator" else None
    dev_id = args.device_id or (f"{owner}." if owner else "") + f"{args.device}-{os.getpid()}"
    if owner and not dev_id.startswith(owner + "."):
        raise CliError(f"as operator {owner!r}, device ids must start with '{owner}.' (the router drops any other), "
                       f"got {dev_id!r}")
    try:
        dev = make_device(args.device, scene, **device_options(args, owner))
    except (DeviceError, TypeError) as e:
        raise CliError(str(e)) from None
    if args.realtime and args.cpu not in (None, -1) and args.cpu not in os.sched_getaffinity(0):
        raise CliError(f"--cpu {args.cpu}: not a CPU this process may use ({sorted(os.sched_getaffinity(0))})")
    if not args.spin_us >= 0:
        raise CliError(f"--spin-us must be 0 or more, got {args.spin_us:g}")
    stop, running = threading.Event(), threading.Event()

    def interrupt(*_):
        # Ctrl-C or SIGTERM while the device runs ends the session at the next tick (whole samples,
        # the channel closed properly); before that, or a second time, it interrupts at once
        if running.is_set() and not stop.is_set():
            stop.set()
        else:
            raise KeyboardInterrupt
    old_handlers = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    stats: dict = {}  # filled in by teleop as it runs, so the summary below has numbers however it ends
    try:
        with zenoh.open(conf) as session:
            if args.wait_recorder > 0 and not wait_for_recorder(session, args.prefix, "*", args.wait_recorder):
                raise CliError(f"no recorder reachable under {args.prefix!r} within {args.wait_recorder:g} s "
                               f"(is `pathmod serve recorder` running and connected to the same zenoh network?)")
            if dev.usage:
                print(dev.usage, file=sys.stderr, flush=True)
            running.set()
            try:
                teleop(session, dev, dev_id, args.prefix, stop, args.linger, history_seconds=args.history,
                       stats=stats, feedback=not args.no_feedback, reconnect_wait=args.reconnect_wait,
                       realtime=RealtimeSettings(cpu=args.cpu, spin=args.spin_us * 1e-6) if args.realtime else None)
            except DeviceError as e:
                raise CliError(str(e)) from None
    except KeyboardInterrupt:  # Ctrl-C (or SIGTERM) is how most sessions end
        stop.set()
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
        if "samples" in stats:  # the device ran: say what it sent, however it ended
            print(f"{dev_id}: {stats['samples']} samples at {stats.get('rate_hz', 0.0):.1f} Hz (nominal "
                  f"{dev.rate_hz:g}), {stats.get('late_ticks', 0)} late ticks", flush=True)
            if getattr(dev, "end_reason", None):  # the device gave up short of its goal
                print(f"{dev_id}: ended early: {dev.end_reason}", flush=True)
            if "realtime" in stats:  # its own line: the summary above keeps its form
                print(f"{dev_id}: loop paced as {stats['realtime']}", flush=True)
        if args.stats_json:  # for a program that runs operators as processes (pathmod bench streaming)
            with open(args.stats_json, "w") as f:
                json.dump({**stats, "device": dev_id, "nominal_hz": dev.rate_hz}, f)
    return 0


def _cpu_arg(text: str):
    """``--cpu``: an integer, or ``any`` (None: not pinned)."""
    if text == "any":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--cpu takes a CPU number or 'any', got {text!r}") from None


def cmd_serve_recorder(args) -> int:
    import zenoh
    from pathmod.cli import CliError
    from services.net.zenoh_config import DEFAULT_ROUTER, config_from_args, config_identity
    from .service import Recorder
    from .service.store import StoreError, check_store
    conf = config_from_args(args, default_connect=(DEFAULT_ROUTER,))
    try:  # before any session: a store that cannot be written is one line and exit 2
        check_store(args.store)
    except StoreError as e:
        raise CliError(str(e)) from None
    if args.scene_dir and not os.path.isdir(args.scene_dir):
        raise CliError(f"scene directory {args.scene_dir!r} does not exist")
    # a `pathmod secure` router passes NAME.<...> ids only from user NAME
    settings = settings_from_args(args, identity="owner" if config_identity(conf) else "session")
    # SIGINT/SIGTERM set an event instead of raising KeyboardInterrupt wherever the main thread
    # happens to be: one that came right after the liveliness token (inside start(), or before
    # the wait began) used to skip rec.close() and exit 130
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.nice:
        _set_nice(args.nice)
    with zenoh.open(conf) as session:
        rec = Recorder(session, settings)
        try:
            rec.start()
            print(f"recorder {args.id}: storing in {os.path.abspath(args.store)}", flush=True)
            while not stop.wait(0.2):
                pass
        finally:
            rec.close()
    return 0


#: ``pathmod serve recorder``'s options that are RecorderSettings fields: flag dest -> field
SERVE_FIELDS = {"store": "store", "prefix": "prefix", "id": "recorder_id", "flush_interval": "flush_interval",
                "write_each_batch": "write_each_batch", "fsync": "fsync", "spacing": "spacing",
                "resume_timeout": "resume_timeout", "repair_source": "repair_source", "live_repair": "live_repair",
                "live_seed": "live_seed", "live_per_identity": "live_per_identity", "scene_dir": "scene_dir"}
DEFAULT_STORE = "recordings"  # the command's own: the class has no default store


def _recorder_defaults() -> dict:
    """RecorderSettings' defaults, the one place they live (read by the flags below)."""
    from .service.settings import RecorderSettings
    return {f.name: f.default for f in dataclasses.fields(RecorderSettings)}


def _onoff(flag: bool) -> str:
    return "on" if flag else "off"


def settings_from_args(args, identity: str = "session"):
    """The RecorderSettings ``pathmod serve recorder`` runs with."""
    from pathmod.cli import CliError
    from .service.settings import RecorderSettings
    spacing = args.spacing
    if spacing != "auto":
        try:
            spacing = float(spacing) or None
        except ValueError:
            raise CliError(f"--spacing takes 'auto' or a number, got {spacing!r}") from None
    return RecorderSettings(**{f: getattr(args, a) for a, f in SERVE_FIELDS.items() if a != "spacing"},
                            spacing=spacing, publish=not args.no_publish, identity=identity)


def _set_nice(nice: int) -> None:
    """Run this process at niceness ``nice`` (before zenoh starts its threads, which inherit it).
    Lowering it needs root or CAP_SYS_NICE; without, say so and go on at the current one."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError as e:
        print(f"recorder: cannot run at nice {nice} ({e.strerror}; lowering it needs root or CAP_SYS_NICE): "
              f"staying at nice {os.getpriority(os.PRIO_PROCESS, 0)}", file=sys.stderr, flush=True)


def cmd_export_dir(args) -> int:
    """``pathmod recorder export EPISODE_DIR --format F -o OUT``: from the episode's folder, no
    recorder needed."""
    from pathmod.cli import CliError
    from pathmod.trajectory import TrajectoryError
    from .export import EXPORTERS, export_episode
    fmt = args.format or "mcap"
    if fmt not in EXPORTERS and fmt != "lerobot":
        raise CliError(f"unknown export format {fmt!r}")
    dirs = [args.dir] + list(args.more or [])
    for d in dirs:
        if not os.path.isfile(os.path.join(d, "episode.rec")):
            raise CliError(f"{d} is not an episode folder (no episode.rec)")
    if len(dirs) > 1 and fmt != "lerobot":
        raise CliError(f"--format {fmt} exports one episode (lerobot takes several)")
    out = args.output or (os.path.join(dirs[0], "lerobot") if fmt == "lerobot" else
                          os.path.join(dirs[0], f"{os.path.basename(os.path.abspath(dirs[0]))}.{'mcap' if fmt.startswith('mcap') else fmt}"))
    try:
        if fmt == "lerobot":
            from .export_lerobot import export_lerobot
            f = export_lerobot(dirs, out, fps=args.fps)
        else:
            f = export_episode(os.path.join(dirs[0], "episode.rec"), out, fmt, link=args.link)
    except (ValueError, RuntimeError, TrajectoryError, OSError) as e:
        raise CliError(str(e)) from None
    print(f"wrote {f}")
    return 0


def cmd_recorder(args) -> int:
    if args.op == "export" and args.dir:
        return cmd_export_dir(args)
    if args.dir:
        from pathmod.cli import CliError
        raise CliError(f"EPISODE_DIR is for export only (recorder {args.op} asks the running recorder)")
    import zenoh
    from pathmod.cli import CliError
    from services.net.zenoh_config import DEFAULT_ROUTER, config_from_args
    from .client import ControlError, control, status, wait_for_recorder
    fields = {k: v for k, v in (("device", args.device), ("episode", args.episode), ("label", args.label),
                                ("format", args.format)) if v}
    with zenoh.open(config_from_args(args, default_connect=(DEFAULT_ROUTER,))) as session:
        if not wait_for_recorder(session, args.prefix, args.id):
            raise CliError(f"no recorder {args.id!r} reachable under {args.prefix!r}")
        try:
            out = status(session, args.prefix, args.id) if args.op == "status" else \
                control(session, args.op, args.prefix, args.id, **fields)
        except ControlError as e:
            raise CliError(str(e)) from None
    out.pop("v", None)
    print(json.dumps(out, indent=1, default=str))
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo
    return run_demo(args)


def register(sub, serve_sub) -> None:
    """Add this package's commands to the ``pathmod`` CLI; zenoh is imported only when one runs.
    ``teleop``'s options come from the registered devices (their modules import numpy): they
    are added only when the parser is built for ``teleop`` or for every command
    (``pathmod.cli.builds``), and ``serve recorder`` only for ``serve``."""
    from pathmod.cli import builds
    p = sub.add_parser("teleop", help="drive the agent with a device and publish its samples over zenoh")
    if builds(sub, "teleop"):
        _teleop_args(p)
    p.set_defaults(fn=cmd_teleop)
    if builds(sub, "serve"):
        _add_serve_recorder(serve_sub)
    _register_rest(sub)


def _teleop_args(p) -> None:
    from .devices.base import DEVICES
    import recorder.devices  # noqa: F401  (registers the built-in devices; imports no zenoh)
    from .devices.flags import add_device_options
    p.add_argument("--device", required=True, choices=sorted(DEVICES), help="input device")
    p.add_argument("--scene", required=True, help="scene the agent moves in (a name, a file, or a scene reference "
                   "NAME?agent=A,B&joints=...: docs/protocol.md)")
    p.add_argument("--agent", action="append", metavar="BODY", help="the moving body; repeat it for several arms in "
                   "one space (default: the scene's)")
    p.add_argument("--joints", metavar="NAME,...", help="only these joints move (the rest stays at the reference pose)")
    p.add_argument("--keyframe", metavar="NAME|INDEX", help="the reference pose (default: the first keyframe, else qpos0)")
    p.add_argument("--no-self-collision", action="store_true", help="feedback ignores the agent's self pairs")
    p.add_argument("--device-id", help="id in key expressions (default: DEVICE-PID; under a `pathmod secure` "
                   "operator config: NAME.DEVICE-PID)")
    p.add_argument("--rate", type=float, help="sample rate in Hz (default: the device's: " + ", ".join(
        f"{k} {c.rate_hz:g}" for k, c in sorted(DEVICES.items())) + ")")
    p.add_argument("--operator", help="operator name stored with the episodes (default: the config's operator)")
    p.add_argument("--opt", action="append", default=[], metavar="KEY=VALUE", help="any device option (JSON value)")
    p.add_argument("--linger", type=float, default=2.0, help="seconds to keep serving history after the device is done")
    p.add_argument("--reconnect-wait", type=float, default=30.0, metavar="SECONDS",
                   help="when no recorder is reachable as the device ends (the link to the router is down), "
                        "keep serving its history up to SECONDS more for one to come back and fetch the tail")
    p.add_argument("--wait-recorder", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS for a recorder before the device starts (a scripted operator started "
                        "with the recorder, as in docker/); default 0: start at once")
    p.add_argument("--history", type=float, default=60.0, help="seconds of samples kept for recovery")
    add_device_options(p)
    p.add_argument("--no-feedback", action="store_true",
                   help="no collision feedback: no proxy stream, the device feels nothing (default: on)")
    p.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=True,
                   help="pace the device loop as a haptic loop (default: on; --no-realtime: plain sleeps): SCHED_FIFO "
                        "where permitted, pinned to one CPU, memory locked as touched, the collector paused, the GIL "
                        "handed over within 100 us, spinning the last 200 us to each tick (pathmod.realtime); what "
                        "the system refuses is skipped, and the summary says what was applied")
    p.add_argument("--cpu", type=_cpu_arg, default=-1, metavar="N|any",
                   help="with --realtime: the CPU the loop is pinned to (default -1: the last one; 'any': not pinned, "
                        "as for several devices on one small machine)")
    p.add_argument("--spin-us", type=float, default=200.0, metavar="US",
                   help="with --realtime: spin on the clock the last US microseconds before each tick (default 200, "
                        "20%% of a CPU at 1 kHz; 0: sleep only, for several devices sharing a small machine)")
    p.add_argument("--stats-json", metavar="FILE", help="when the session ends, write its numbers there as JSON "
                   "(samples, published, ticks, seconds, rate_hz, late_ticks: ticks started over one period late, realtime)")
    _zargs(p)


def _add_serve_recorder(serve_sub) -> None:
    d = _recorder_defaults()
    p = serve_sub.add_parser("recorder", help="record every device's episodes, publish them for repair")
    p.add_argument("--store", default=DEFAULT_STORE, help=f"directory for episodes (default: ./{DEFAULT_STORE})")
    p.add_argument("--id", default=d["recorder_id"], help="recorder id in key expressions (default: %(default)s)")
    p.add_argument("--flush-interval", type=float, default=d["flush_interval"],
                   help="the longest a received record waits in memory before it is written, in seconds "
                        "(default %(default)s)")
    p.add_argument("--write-each-batch", action=argparse.BooleanOptionalAction, default=d["write_each_batch"],
                   help=f"write after every batch of samples handled, at most 3 ms of them (default: {_onoff(d['write_each_batch'])}; "
                        "off: write only at the flush interval, fewer system calls, higher latency)")
    p.add_argument("--fsync", action=argparse.BooleanOptionalAction, default=d["fsync"],
                   help=f"fsync on every flush (survives power loss, slower; default: {_onoff(d['fsync'])})")
    p.add_argument("--nice", type=int, default=0,
                   help="run at this niceness, e.g. -10 so repairs and other work on the machine cannot delay "
                        "samples (lowering it needs root or CAP_SYS_NICE; default: unchanged)")
    p.add_argument("--spacing", default=d["spacing"], help="resample finished paths to this node spacing; 'auto' (the"
                   " scene's checking resolution) or 0 (keep every sample); default: %(default)s")
    p.add_argument("--resume-timeout", type=float, default=d["resume_timeout"],
                   help="seconds to wait for the device of an interrupted episode before finalising it "
                        "(default %(default)s)")
    p.add_argument("--no-publish", action="store_true", default=not d["publish"],
                   help="do not publish finished paths for repair")
    p.add_argument("--repair-source", choices=("proxy", "raw"), default=d["repair_source"],
                   help="the stream published for repair when a device sends both: the feedback's proxy "
                        "or the device's raw one (default: %(default)s)")
    p.add_argument("--live-repair", action=argparse.BooleanOptionalAction, default=d["live_repair"],
                   help="repair each episode while it records (pathmod.streaming, in a worker process; the stream "
                        f"--repair-source names) and publish the result at stop (default: {_onoff(d['live_repair'])})")
    p.add_argument("--live-seed", type=int, default=d["live_seed"], help="seed of the live repair (default %(default)s)")
    p.add_argument("--live-per-identity", type=int, metavar="N", default=d["live_per_identity"],
                   help="episodes of one identity repaired live at once; one beyond is left to the repair service "
                        "(default %(default)s)")
    p.add_argument("--scene-dir", metavar="DIR", default=d["scene_dir"],
                   help="directory of extra scenes, <name>.xml, that devices name (give the repair service the "
                        "same --scene-dir): a device on two arms of DIR/two_jacos.xml announces two_jacos?agent=...")
    _zargs(p, d["prefix"])
    p.set_defaults(fn=cmd_serve_recorder)


def _register_rest(sub) -> None:
    p = sub.add_parser("recorder", help="control a running recorder")
    p.add_argument("op", choices=("status", *CONTROL_OPS))
    p.add_argument("--device")
    p.add_argument("--episode")
    p.add_argument("--label")
    p.add_argument("dir", nargs="?", metavar="EPISODE_DIR", help="export: an episode's folder (recordings/<episode>/): "
                   "exported here, without asking a recorder")
    p.add_argument("more", nargs="*", metavar="EPISODE_DIR", help="--format lerobot: more episodes for the same dataset")
    p.add_argument("--format", choices=("mcap", "mcap-ros2", "npy", "lerobot"),
                   help="export: mcap (JSON, Foxglove), mcap-ros2 (ROS 2 messages, ros2 bag), npy, lerobot (a LeRobot v3 dataset; EPISODE_DIR only)")
    p.add_argument("-o", "--output", help="export with EPISODE_DIR: the file (mcap, npy) or new folder (lerobot) to write")
    p.add_argument("--fps", type=int, default=100, help="--format lerobot: frames per second (default 100)")
    p.add_argument("--link", metavar="BODY", help="--format mcap: the body whose world poses a jointed agent's path "
                   "tracks show (default: the end of its chain, e.g. Jaco's b_6)")
    p.add_argument("--id", default="main", help="recorder id")
    _zargs(p)
    p.set_defaults(fn=cmd_recorder)

    p = sub.add_parser("demo", help="record and repair a scripted operator's paths in Walls and Hook-Rigid")
    p.add_argument("--out", help="output directory (default: a new folder demo-YYYYmmdd-HHMMSS)")
    p.add_argument("--seed", type=int, default=1, help="operator and repair seed")
    p.add_argument("--duration", type=float, default=4.0, help="seconds per episode")
    p.add_argument("--scenes", default="walls,hook_rigid", help="comma-separated scenes")
    p.add_argument("--workers", type=int, default=1, help="repair service worker processes (default 1)")
    p.add_argument("--port", type=int, help="router port (default: a free one)")
    p.add_argument("--reaction-ms", type=float, default=40.0,
                   help="the operator's reaction delay with feedback on, in ms (default 40): its hand overshoots "
                        "into the obstacles before the force pushes it back, so the raw stream collides")
    p.add_argument("--no-second", action="store_true",
                   help="skip the second episode per scene (feedback off: a badly colliding path repaired)")
    p.set_defaults(fn=cmd_demo)
