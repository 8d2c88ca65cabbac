"""``pathmod demo``: the whole capture-and-repair loop on this machine, in one command.

It starts, on loopback, a zenoh router (in this process), the recorder service
(``pathmod serve recorder``) and the repair service (``pathmod serve repair``) as subprocesses,
then two scripted haptic operators per scene (``pathmod teleop --device scripted``, subprocesses,
one per scene at a time):

- *with collision feedback*: the operator feels the proxy's spring, but as a person does, after
  a reaction delay (``--reaction-ms``, default 40): the hand (the raw device stream) overshoots
  into the obstacles before the force pushes it back, while the proxy stays out of them;
- *without feedback* (``--no-feedback``): the same operator's raw stream cuts through obstacle
  edges badly, and only the repair can fix it.

Each operator records one episode; the recorder repairs it live while it records (the proxy
stream, or the raw one without feedback: recorder.service.live) and has the repaired path ready
``repair_ready_ms`` after the stop; it then finalises the episode and publishes it; the repair
service repairs it too; the recorder stores that result. The demo prints, per episode, the
paper's table (colliding nodes and invalid edges among it) for the raw, proxy, live repaired and
service-repaired paths, with ``repair_ready_ms`` beside it, and writes
``<scene>[.nofeedback].recorded.npy`` (raw), ``.proxy.npy``, ``.live_repaired.npy``,
``.repaired.npy`` (the service's) and ``.png`` (recorder.plot) into ``--out``, shuts everything
down and exits non-zero if any step failed. A repair that is not accepted counts as a failed
step: the point of the product is that every recorded path comes back valid.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

from services.net.procs import child_env, free_port, stop_process, wait_until

PREFIX = "pathmod"


class DemoError(RuntimeError):
    pass


def _spawn(args: list[str], log: str) -> subprocess.Popen:
    f = open(log, "w")
    return subprocess.Popen([sys.executable, "-m", "pathmod.cli", *args], stdout=f, stderr=subprocess.STDOUT,
                            env=child_env(), start_new_session=True)


def _wait(pred, timeout: float, what: str, step: float = 0.05):
    v = wait_until(pred, timeout, step)
    if not v:
        raise DemoError(f"timed out after {timeout:g} s waiting for {what}")
    return v


def run_demo(args) -> int:
    import zenoh
    from pathmod.cli import metrics_table
    from pathmod.metrics import evaluate
    from pathmod.scenes import load_scene
    from services.net.zenoh_config import loopback_config
    from services.net.keys import Keys
    from .client import ControlError, control
    from .plot import plot_paths

    from pathmod.cli import CliError
    try:
        import matplotlib  # noqa: F401  (the pictures; checked before anything starts)
    except ImportError:
        raise CliError("pathmod demo draws with matplotlib: pip install 'pathmod[plot]'") from None
    out = args.out or time.strftime("demo-%Y%m%d-%H%M%S")
    os.makedirs(out, exist_ok=True)
    logs = os.path.join(out, "logs")
    os.makedirs(logs, exist_ok=True)
    store = os.path.join(out, "recordings")
    scenes = [s for s in args.scenes.split(",") if s]
    for s in scenes:
        load_scene(s)  # unknown scenes fail here, before anything starts
    old = set(os.listdir(store)) if os.path.isdir(store) else set()  # an --out used before
    port = args.port or free_port()
    ep = f"tcp/127.0.0.1:{port}"
    zargs = ["-m", "peer", "-e", ep, "--no-multicast-scouting"]
    procs: dict[str, subprocess.Popen] = {}
    failures: list[str] = []
    t0 = time.monotonic()
    rows: list[dict] = []
    load0 = os.getloadavg()[0]
    print(f"demo: output in {os.path.abspath(out)}; router on {ep}", flush=True)
    try:
        with zenoh.open(loopback_config(port, listen=True, mode="router")) as session:
            procs["recorder"] = _spawn(["serve", "recorder", "--store", store, *zargs], os.path.join(logs, "recorder.log"))
            procs["repair"] = _spawn(["serve", "repair", "--workers", str(args.workers), "--auto-seed", str(args.seed),
                                      *zargs], os.path.join(logs, "repair.log"))
            alive = lambda key: list(session.liveliness().get(key, timeout=1.0))  # noqa: E731
            _wait(lambda: alive(Keys(PREFIX).alive("main", "recorder")) or _dead(procs), 30, "the recorder")
            _check(procs)
            probe = session.declare_publisher(Keys(PREFIX).paths("probe"))
            _wait(lambda: probe.matching_status.matching or _dead(procs), 30, "the repair service to subscribe")
            probe.undeclare()
            _check(procs)
            # (scene, feedback on, device id, file stem)
            runs = [(s, fb, f"demo-{s.replace('_', '-')}{'' if fb else '-nofeedback'}", s if fb else f"{s}.nofeedback")
                    for s in scenes for fb in ((True,) if args.no_second else (True, False))]
            print(f"demo: services up in {time.monotonic() - t0:.1f} s; recording "
                  f"{', '.join(scenes)} ({args.duration:g} s each at 1 kHz, repaired live): with collision feedback "
                  f"(the operator reacts {args.reaction_ms:g} ms late, so its hand overshoots into obstacles)"
                  + ("" if args.no_second else ", and again without feedback"), flush=True)
            # in two waves, one operator per scene at a time: four real-time device loops at once
            # on a 2-core machine starved the recorder (episodes finalised minutes late); and
            # without the spin (--spin-us 0), which on a shared machine takes a core's fifth each
            for wave in (True, False):
                for s, fb, dev, _ in runs:
                    if fb != wave:
                        continue
                    extra = ["--reaction-ms", str(args.reaction_ms)] if fb else ["--no-feedback"]
                    procs[f"teleop-{dev}"] = _spawn(["teleop", "--device", "scripted", "--scene", s, "--device-id",
                                                     dev, "--seed", str(args.seed), "--duration", str(args.duration),
                                                     "--spin-us", "0", *extra, *zargs],
                                                    os.path.join(logs, f"teleop-{dev}.log"))
                for s, fb, dev, _ in runs:
                    if fb != wave:
                        continue
                    p = procs[f"teleop-{dev}"]
                    try:
                        rc = p.wait(args.duration + 60)
                    except subprocess.TimeoutExpired:
                        rc = None
                    if rc != 0:
                        failures.append(f"teleop {dev} exited with {rc} (see {logs})")

            def episodes():
                try:
                    lst = control(session, "list")["episodes"]
                except ControlError:
                    return None
                got = {e.get("device"): e for e in lst
                       if e.get("device", "").startswith("demo-") and e.get("episode") not in old}
                done = all(d in got and got[d].get("repaired") and _live_done(got[d]) for _, _, d, _ in runs)
                return got if done else None
            try:
                eps = _wait(episodes, 90, "the repaired paths", step=0.2)
            except DemoError as e:
                failures.append(str(e))
                eps = {}
            for s, fb, dev, stem in runs:
                e = eps.get(dev)
                if not e:
                    failures.append(f"no repaired episode for {dev}")
                    continue
                failed, row = _show(load_scene(s), s, stem, fb, args.reaction_ms, os.path.join(store, e["episode"]),
                                    e, out, metrics_table, evaluate, plot_paths)
                failures += failed
                rows.append(row)
    except DemoError as e:
        failures.append(str(e))
    finally:
        for name, p in procs.items():
            rc = stop_process(p)
            if name in ("recorder", "repair") and rc not in (0, -signal.SIGINT, 130):
                failures.append(f"{name} exited with {rc} (see {logs})")
    took = time.monotonic() - t0
    # what this run measured, for a README or a benchmark table to quote (the first command's
    # timing in README.md comes from one: benchmarks/results/first-command.json)
    with open(os.path.join(out, "demo.json"), "w") as f:
        json.dump({"date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "seconds": round(took, 1),
                   "load_start": round(load0, 2), "load_end": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
                   "duration": args.duration, "reaction_ms": args.reaction_ms, "seed": args.seed,
                   "episodes": rows, "failures": failures}, f, indent=1)
    print(f"\ndemo: wrote {', '.join(sorted(f for f in os.listdir(out) if f.endswith(('.npy', '.png'))))}"
          f", demo.json in {out} ({took:.1f} s)")
    for f in failures:
        print(f"demo: FAILED: {f}", file=sys.stderr)
    return 1 if failures else 0


def _live_done(e: dict) -> bool:
    """The episode's live repair has answered (its path, or an error in its summary)."""
    return "repair_ready_ms" in e or "live_repaired" in e or e.get("live_error") is not None


def _show(scene, s: str, stem: str, feedback: bool, reaction_ms: float, d: str, e: dict, out: str, metrics_table,
          evaluate, plot_paths) -> tuple[list[str], dict]:
    """Print one episode's table and repair_ready_ms, write its arrays and picture: the failures,
    and the episode's figures (for demo.json)."""
    failures = []
    raw = _load(os.path.join(d, "recorded.msgpack"), scene)
    proxy_file = os.path.join(d, "proxy.msgpack")
    proxy = _load(proxy_file, scene) if os.path.exists(proxy_file) else None
    live_file = os.path.join(d, "live_repaired.msgpack")
    live = _load(live_file, scene) if os.path.exists(live_file) else None
    rep = _load(os.path.join(d, "repaired.msgpack"), scene)
    with open(os.path.join(d, "summary.json")) as f:
        summ = json.load(f)
    checker = scene.checker()
    a, b = raw.states[0], raw.states[-1]
    paths = {"raw": raw, "proxy": proxy, "live repair": live, "service repair": rep}
    table = {k: evaluate(p, checker, a, b) for k, p in paths.items() if p is not None}
    raw.save(os.path.join(out, f"{stem}.recorded.npy"))
    rep.save(os.path.join(out, f"{stem}.repaired.npy"))
    if proxy is not None:
        proxy.save(os.path.join(out, f"{stem}.proxy.npy"))
    elif feedback:
        failures.append(f"{stem}: no proxy stream (was collision feedback off?)")
    if live is not None:
        live.save(os.path.join(out, f"{stem}.live_repaired.npy"))
    else:
        failures.append(f"{stem}: no live repaired path ({(summ.get('live_repair') or {}).get('error', 'no result')})")
    drawn = {k: p.states for k, p in paths.items() if p is not None}
    meta = raw.metadata
    how = (f"collision feedback on, the operator reacting {reaction_ms:g} ms late" if feedback else
           "collision feedback off")
    plot_paths(scene, drawn, os.path.join(out, f"{stem}.png"),
               f"{s}: a scripted haptic operator, {how}; its path repaired live and by the repair service",
               {k: ~checker.valid_batch(q) for k, q in drawn.items()}, table,
               times=None if proxy is None else {"proxy": np.arange(len(proxy.states)) / meta["rate_nominal_hz"]})
    print(f"\n== {s} ({how}): episode {e['episode']}")
    print(f"   {meta['samples']} samples at {meta['rate_achieved_hz']:.0f} Hz (nominal "
          f"{meta['rate_nominal_hz']:.0f}), {meta['lost']} lost, resampled to {meta['nodes']} nodes"
          f" (spacing {meta['resampled_spacing']})")
    lines = metrics_table(table).split("\n")
    info = summ.get("live_repair") or {}
    ready = summ.get("repair_ready_ms")
    side = [f"repair_ready_ms  {ready:.1f}" if ready is not None else "repair_ready_ms  -",
            "  (stop -> live repaired path published)",
            f"live finish_ms   {info.get('finish_ms', float('nan')):.1f}",
            f"live repair      {'accepted' if info.get('accepted') else 'not accepted'}, "
            f"{'strict-valid' if info.get('strict_valid') else 'not strict-valid'}, {info.get('stretches', 0)} stretches"]
    width = max(len(x) for x in lines)
    for k, line in enumerate(lines):
        print(f"{line:<{width}}   {side[k] if k < len(side) else ''}".rstrip())
    acc = rep.metadata.get("accepted")
    print(f"   repair {'accepted' if acc else 'not accepted' if acc is not None else 'done'}; picture {stem}.png")
    if not acc:
        failures.append(f"{stem}: the repaired path was not accepted")
    if live is not None and not info.get("accepted"):
        failures.append(f"{stem}: the live repaired path was not accepted")
    row = {"episode": e["episode"], "scene": s, "feedback": feedback, "samples": meta["samples"], "lost": meta["lost"],
           "repair_ready_ms": ready, "paths": {k: {"length": round(m.length, 4), "nodes": m.nodes,
                                                   "colliding_nodes": m.colliding_nodes,
                                                   "invalid_edges": m.invalid_edges} for k, m in table.items()}}
    return failures, row


def _load(filename, scene):
    from pathmod.path import load_path
    return load_path(filename, scene.space)


def _dead(procs) -> bool:
    return any(p.poll() is not None for p in procs.values())


def _check(procs) -> None:
    for name, p in procs.items():
        if p.poll() is not None:
            raise DemoError(f"{name} exited early with {p.returncode}")
