"""Networked commands: ``serve repair``, ``remote repair``, ``remote list``, ``router``.

``request`` and ``services`` are the old names of ``remote repair`` and ``remote list`` (kept for
one release; they say so on stderr).

zenoh is imported only inside the command functions, so ``pathmod`` itself never needs it.
With no zenoh flags (and no ``ZENOH_CONFIG``) every command connects to the local router at
``tcp/127.0.0.1:7447`` (``pathmod router`` listens there by default) as a zenoh client, with
scouting off (services/net/zenoh_config.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

from .net.keys import DEFAULT_PREFIX
from .net.zenoh_config import DEFAULT_ROUTER, add_zenoh_args, config_from_args


def _zenoh_conf(args, **kw):
    from pathmod.cli import CliError
    try:
        return config_from_args(args, **kw)
    except Exception as e:  # a bad --cfg or config file: one line, not a traceback
        raise CliError(f"zenoh configuration: {e}") from None


def _open(conf):
    import zenoh
    from pathmod.cli import CliError
    try:
        return zenoh.open(conf)
    except Exception as e:
        raise CliError(f"no repair service reachable: cannot open a zenoh session ({e})") from None


# --- serve repair ------------------------------------------------------------------------
def cmd_serve_repair(args) -> int:
    from pathmod.cli import CliError
    from .net.protocol import Limits
    from .repair_service import main
    from .settings import RepairServiceSettings
    try:
        k, _, n = args.auto_shard.partition("/")
        limits = Limits(max_bytes=args.max_bytes, max_nodes=args.max_nodes)
        config = RepairServiceSettings(
            prefix=args.prefix, service_id=args.id, workers=args.workers, queue_limit=args.queue,
            scene_dir=args.scene_dir, plugins=tuple(args.plugin), default_time_budget=args.default_time_budget,
            max_time_budget=args.max_time_budget, timeout_grace=args.timeout_grace, limits=limits,
            cache_size=args.cache_size, cache_bytes=int(args.cache_mb * 1024 * 1024), auto_repair=args.auto_repair,
            auto_shard=(int(k), int(n)),
            auto_methods=tuple(args.auto_method) or None, auto_seed=args.auto_seed,
            auto_time_budget=args.auto_time_budget, auto_query=args.auto_query, drain_timeout=args.drain_timeout,
            worker_threads=args.worker_threads, worker_memory_mb=args.worker_memory,
            identity_queue=args.identity_queue, identity_budget=args.identity_budget,
            spare_workers=args.spare_workers, preempt_after=args.preempt_after,
            zenoh=_zenoh_conf(args, default_connect=(DEFAULT_ROUTER,)))
    except (ValueError, ImportError) as e:
        raise CliError(str(e)) from None
    from .workers import WorkerStartError
    try:
        return main(config)
    except (ImportError, WorkerStartError) as e:  # a bad --plugin, a worker that cannot start
        raise CliError(str(e)) from None
    except Exception as e:
        if type(e).__name__ == "ZError":  # zenoh could not open the session (e.g. no router in client mode)
            raise CliError(f"cannot open a zenoh session: {e}") from None
        raise


def _add_serve_repair(serve_sub) -> None:
    from .settings import RepairServiceSettings
    d = {f.name: f.default for f in dataclasses.fields(RepairServiceSettings)}  # the one place defaults live
    lim = d["limits"]
    p = serve_sub.add_parser("repair", help="serve repairs over zenoh (worker processes, bounded queue)")
    p.add_argument("--prefix", default=d["prefix"], help="key expression prefix")
    p.add_argument("--id", help="service id in key expressions (default: repair-<random>)")
    p.add_argument("--workers", type=int, help="worker processes (default: one per core)")
    p.add_argument("--queue", type=int, default=d["queue_limit"], help="requests that may wait; beyond it the reply is 'busy'")
    p.add_argument("--scene-dir", help="directory of extra scenes, <name>.xml, requested by name")
    p.add_argument("--plugin", action="append", default=[], metavar="MODULE",
                   help="module to import in the service and its workers (registers strategies)")
    p.add_argument("--default-time-budget", type=float, default=d["default_time_budget"], help="seconds when a request gives none")
    p.add_argument("--max-time-budget", type=float, default=d["max_time_budget"], help="most seconds a request may ask for")
    p.add_argument("--timeout-grace", type=float, default=d["timeout_grace"], help="seconds past the budget before a worker is killed")
    p.add_argument("--max-nodes", type=int, default=lim.max_nodes, help="largest path accepted")
    p.add_argument("--max-bytes", type=int, default=lim.max_bytes, help="largest message accepted")
    p.add_argument("--cache-size", type=int, default=d["cache_size"], help="answers kept for retried request ids")
    p.add_argument("--cache-mb", type=float, default=d["cache_bytes"] / (1024 * 1024), help="megabytes of answers kept for retried request ids")
    p.add_argument("--auto-repair", action=argparse.BooleanOptionalAction, default=d["auto_repair"],
                   help="repair paths published on <prefix>/paths/<id>, publish on <prefix>/repaired/<id>")
    p.add_argument("--auto-shard", default="{}/{}".format(*d["auto_shard"]), metavar="K/N",
                   help="with N services, each takes the recorded paths whose id hashes to K mod N")
    p.add_argument("--auto-method", action="append", default=[], metavar="NAME",
                   help="strategy chain for recorded paths (default: pathmod's default chain)")
    p.add_argument("--auto-seed", type=int, default=d["auto_seed"], help="seed for recorded paths")
    p.add_argument("--auto-time-budget", type=float, help="budget for recorded paths (default: --default-time-budget)")
    p.add_argument("--auto-query", choices=("path", "scene"), default=d["auto_query"],
                   help="recorded paths keep their own ends (path) or go to the scene's start/goal")
    p.add_argument("--worker-threads", type=int,
                   help="MuJoCo batch threads per worker (default: cores divided among the workers)")
    p.add_argument("--worker-memory", type=float, default=d["worker_memory_mb"], metavar="MB",
                   help="megabytes a worker may grow past its start (RLIMIT_AS); a request needing more fails "
                        "with 'resource' (0: no limit)")
    p.add_argument("--drain-timeout", type=float, default=d["drain_timeout"], help="seconds running work may finish on shutdown")
    p.add_argument("--identity-queue", type=int, default=d["identity_queue"], metavar="N",
                   help="requests one identity (an operator; in open mode a client session) may have waiting; "
                        "beyond it the reply is 'over_quota'")
    p.add_argument("--identity-budget", type=float, default=d["identity_budget"], metavar="SECONDS",
                   help="seconds of repair budget one identity may have queued or running at once (at least "
                        "--max-time-budget); beyond it the reply is 'over_quota'")
    p.add_argument("--spare-workers", type=int, default=d["spare_workers"], metavar="N",
                   help="spare worker processes: when every worker is busy and an identity with nothing running "
                        "waits, a spare serves it while the longest-running request (another identity's) is "
                        "paused, its paused seconds not charged to its budget; at most --workers run at once "
                        "(0: no spares, no pausing; each spare is one more worker's memory)")
    p.add_argument("--preempt-after", type=float, default=d["preempt_after"], metavar="SECONDS",
                   help="a request may be paused for another identity's once it has run this long (0: at "
                        "once; more lets short requests finish unpaused, and the waiter waits up to that long)")
    add_zenoh_args(p)
    p.set_defaults(fn=cmd_serve_repair)


# --- request -----------------------------------------------------------------------------
def _read_path(filename: str):
    """(states or Path, timestamps or None): a path file, or a recording (.npz with t and q)."""
    import numpy as np
    from pathmod.cli import CliError
    from pathmod.path import Path, PathError
    if not os.path.exists(filename):
        raise CliError(f"no such file: {filename}")
    ext = os.path.splitext(filename)[1].lower()
    try:
        if ext == ".npy":
            return np.load(filename, allow_pickle=False), None
        if ext == ".msgpack":
            with open(filename, "rb") as f:
                return Path.from_msgpack(f.read()), None
        if ext == ".npz":  # a recording with its times, as `pathmod retime` reads it
            with np.load(filename, allow_pickle=False) as z:
                if "t" not in z or "q" not in z:
                    raise CliError(f"{filename}: a recording (.npz) needs arrays t and q")
                t, q = np.asarray(z["t"], dtype=np.float64), np.asarray(z["q"], dtype=np.float64)
            if t.ndim != 1 or q.ndim != 2 or len(t) != len(q):
                raise CliError(f"{filename}: t has shape {t.shape}, q {q.shape} (want N and N x D)")
            if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
                raise CliError(f"{filename}: the times t must be finite and increasing")
            return q, t
    except (PathError, CliError):
        raise
    except Exception as e:
        raise CliError(f"cannot read {filename}: {e}") from None
    raise CliError(f"unknown path file type {ext!r} (use .npy, .msgpack, or .npz with t and q)")


def cmd_request(args) -> int:
    import time

    from pathmod.cli import CliError, repair_report_text, settings_from_args
    from pathmod.codec import to_plain
    from pathmod.path import Path
    from pathmod.space import space_from_description
    from .client import NoServiceError, RemoteError, RepairClient, RequestTimeout, request_from_settings
    settings = settings_from_args(args)  # validates the strategy options exactly as `pathmod repair` does
    fields = {"methods": list(settings.strategies) if args.method else None,
              "params": {k: dict(v) for k, v in settings.params.items()},
              "postprocess": [] if args.no_postprocess else (args.postprocess or None)}
    src, stamps = _read_path(args.input)
    if (args.vmax or args.amax) and not args.timed:
        raise CliError("--vmax/--amax are the timed repair's limits: give --timed OUT too")
    timed = {"vmax": args.vmax, "amax": args.amax} if args.timed else None
    try:
        req = request_from_settings(args.scene, src, fields, seed=args.seed, time_budget=args.time_budget,
                                    query=args.query, request_id=args.request_id, timed=timed, timestamps=stamps)
    except ValueError as e:
        raise CliError(str(e)) from None
    conf = _zenoh_conf(args, default_connect=(DEFAULT_ROUTER,))
    from .client import IdentityError
    t0 = time.perf_counter()
    with _open(conf) as session:
        try:
            # under `pathmod secure` the identity is the config's certificate's: the name the router lets it send as
            with RepairClient(session, args.prefix, discovery_timeout=args.discovery_timeout, config=conf) as client:
                reply = client.submit(req, timeout=args.timeout)
        except NoServiceError as e:
            raise CliError(str(e)) from None
        except RemoteError as e:
            raise CliError(f"repair service error {e}") from None
        except (RequestTimeout, IdentityError) as e:
            raise CliError(str(e)) from None
    rtt = time.perf_counter() - t0
    space = space_from_description(reply.path.space)
    out = Path(reply.path.states, space, reply.path.metadata)
    out.save(args.output)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(to_plain({**reply.summary.to_plain(), "service": reply.service, "timings": reply.timings}), f,
                      indent=1)
    from pathmod.cli import sweep_caveat
    from pathmod.scenes import parse_reference
    try:  # a reference that turned self pairs off says so on the verdict's line, as `repair` does
        off = parse_reference(args.scene)[2].get("self_collision") is False
    except ValueError:
        off = False
    print(repair_report_text(reply.summary, caveat=(" (self-collision not checked)" if off else "")
                             + sweep_caveat(reply.path.metadata)))
    t = reply.timings
    print(f"served by {reply.service}: repair {t.get('repair', 0) * 1000:.1f} ms, in service "
          f"{t.get('service', 0) * 1000:.1f} ms, command total {rtt * 1000:.1f} ms")
    print(f"wrote {args.output}")
    if not args.timed:
        return 0 if reply.accepted else 1
    traj = reply.trajectory
    if traj is None:
        raise CliError(f"{reply.service} sent no timed repair (a service older than the protocol's 'timed' field?)")
    from pathmod import trajectory as tj
    m = traj.metadata
    print(tj.summary_text(traj, m.get("valid"), int(m.get("states_checked", 0)), m.get("resolution")))
    root, ext = os.path.splitext(args.timed)
    outs = [args.timed] if ext.lower() in (".npz", ".msgpack") else [root + ".npz", root + ".msgpack"]
    for out in outs:
        traj.save(out)
    print("wrote " + ", ".join(outs))
    return 0 if reply.accepted and m.get("valid") and m.get("within_limits") else 1


def _add_request(p) -> None:
    from pathmod.cli import method_args
    p.add_argument("scene", help="scene name known to the service (built-ins, or its --scene-dir), or a scene "
                   "reference NAME?agent=A,B&joints=J1,J2&keyframe=K&self_collision=off (docs/protocol.md)")
    p.add_argument("input", help="path file (.npy or .msgpack), or a recording with its times (.npz with t and q, "
                   "whose timing --timed keeps)")
    p.add_argument("-o", "--output", required=True, help="where to write the repaired path (.npy or .msgpack)")
    p.add_argument("--timed", metavar="OUT", help="also ask for the timed repair and write it: OUT.npz or OUT.msgpack "
                   "(t, q, qd, qdd, as `pathmod retime`); without a suffix, both")
    p.add_argument("--vmax", type=float, nargs="+", help="the timed repair's velocity limit: one value or one per joint "
                   "(SE(3): linear angular); default: the service's model, else built-in")
    p.add_argument("--amax", type=float, nargs="+", help="the timed repair's acceleration limit, as --vmax")
    p.add_argument("--query", choices=("scene", "path"), default="scene",
                   help="repair toward the scene's start/goal (default) or keep the path's own ends")
    p.add_argument("--json", metavar="FILE", help="also write the full reply as JSON")
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help="key expression prefix")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for an answer, retries included")
    p.add_argument("--discovery-timeout", type=float, default=1.0, help="seconds to look for live services")
    p.add_argument("--request-id", help="idempotency key (default: random); a retry with it gets the same answer")
    method_args(p)
    add_zenoh_args(p)


# --- services ----------------------------------------------------------------------------
def cmd_services(args) -> int:
    from pathmod.cli import CliError
    from .client import IdentityError, RepairClient
    conf = _zenoh_conf(args, default_connect=(DEFAULT_ROUTER,))
    with _open(conf) as session:
        try:
            client = RepairClient(session, args.prefix, discovery_timeout=args.discovery_timeout, config=conf)
        except IdentityError as e:
            raise CliError(str(e)) from None
        with client:
            live = client.services()
            status = {s.service: s for s in client.status(timeout=args.discovery_timeout)}
    if args.json:
        print(json.dumps([dict(status[s].__dict__) if s in status else {"service": s} for s in live]))
        return 0 if live else 1
    if not live:
        print(f"no repair service reachable under {args.prefix!r}")
        return 1
    print(f"{'service':<20}{'state':>10}{'workers':>9}{'busy':>6}{'queue':>9}{'served':>8}{'failed':>8}"
          f"{'busy rej':>10}{'median ms':>11}{'reconnects':>12}")
    for sid in live:
        s = status.get(sid)
        if s is None:
            print(f"{sid:<20}{'(no status)':>10}")
            continue
        med = "-" if s.median_latency is None else f"{s.median_latency * 1000:.1f}"
        print(f"{sid:<20}{s.state:>10}{s.workers:>9}{s.busy_workers:>6}{f'{s.queue_depth}/{s.queue_limit}':>9}"
              f"{s.served:>8}{s.failed:>8}{s.rejected_busy:>10}{med:>11}{s.reconnects:>12}")
    return 0


def _add_services(p) -> None:
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help="key expression prefix")
    p.add_argument("--discovery-timeout", type=float, default=1.0, help="seconds to wait for answers")
    p.add_argument("--json", action="store_true", help="print JSON")
    add_zenoh_args(p)


def _renamed(fn, old: str, new: str):
    """``fn`` under its old name: says the new one on stderr, then runs."""
    def run(args) -> int:
        import sys
        print(f"pathmod: note: `pathmod {old}` is now `pathmod {new}` (the old name goes in the next release)",
              file=sys.stderr)
        return fn(args)
    return run


def _add_remote(sub) -> None:
    remote = sub.add_parser("remote", help="use the repair services on the network (repair, list)")
    rs = remote.add_subparsers(dest="remote", metavar="ACTION", required=True)
    p = rs.add_parser("repair", help="repair a path on a repair service over zenoh (prints what `repair` prints)")
    _add_request(p)
    p.set_defaults(fn=cmd_request)
    p = rs.add_parser("list", help="list the live repair services and their status")
    _add_services(p)
    p.set_defaults(fn=cmd_services)
    # the old names, for one release
    p = sub.add_parser("request", help="old name of `remote repair`")
    _add_request(p)
    p.set_defaults(fn=_renamed(cmd_request, "request", "remote repair"))
    p = sub.add_parser("services", help="old name of `remote list`")
    _add_services(p)
    p.set_defaults(fn=_renamed(cmd_services, "services", "remote list"))


# --- router ------------------------------------------------------------------------------
def cmd_router(args) -> int:
    from .router import run_router
    from .net.zenoh_config import apply_caps
    conf = _zenoh_conf(args, default_mode="router", default_listen=(DEFAULT_ROUTER,))
    apply_caps(conf)  # message size, sessions, device-message sizes, history-query rate
    return run_router(conf)


def _add_router(sub) -> None:
    p = sub.add_parser("router", help=f"run a zenoh router in this process (default listen {DEFAULT_ROUTER})")
    add_zenoh_args(p)
    p.set_defaults(fn=cmd_router)


def register(sub, serve_sub) -> None:
    """Add this package's commands to the ``pathmod`` CLI; zenoh is imported only when one runs
    (and ``serve repair``'s settings only when the parser is built for ``serve``)."""
    from pathmod.cli import builds
    if builds(sub, "serve"):
        _add_serve_repair(serve_sub)
    _add_remote(sub)
    _add_router(sub)
    from .secure import register as register_secure  # cryptography is imported only when it runs
    register_secure(sub)
