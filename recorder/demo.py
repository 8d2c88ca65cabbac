"""``pathmod demo``: the whole capture-and-repair loop on this machine, in one command.

It starts, on loopback, a zenoh router (in this process), the recorder service
(``pathmod serve recorder``) and the repair service (``pathmod serve repair``) as subprocesses,
then one scripted haptic operator per scene (``pathmod teleop --device scripted``, subprocesses,
concurrently), with collision feedback on (the operator feels the proxy's spring and slides along
obstacles). Each operator records one episode; the recorder repairs its proxy stream live while
it records (recorder.live) and has the repaired path ready ``repair_ready_ms`` after the stop;
it then finalises the episode and publishes it; the repair service repairs it too; the recorder
stores that result. The demo prints the paper's table for each scene (raw, proxy, live repaired,
repaired by the service) with ``repair_ready_ms`` beside it, writes ``<scene>.recorded.npy``
(raw), ``<scene>.proxy.npy``, ``<scene>.live_repaired.npy``, ``<scene>.repaired.npy`` (the
service's) and ``<scene>.png`` (raw, proxy and live repaired paths) into ``--out``, shuts
everything down and exits non-zero if any step failed. A repair that is not accepted counts as
a failed step: the point of the product is that every recorded path comes back valid.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from services.procs import child_env, free_port, stop_process, wait_until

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
    from services.zenoh_config import loopback_config
    from services.keys import Keys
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
            print(f"demo: services up in {time.monotonic() - t0:.1f} s; recording "
                  f"{', '.join(scenes)} ({args.duration:g} s each at 1 kHz, collision feedback on, "
                  "repaired live)", flush=True)
            for s in scenes:
                procs[f"teleop-{s}"] = _spawn(["teleop", "--device", "scripted", "--scene", s, "--device-id",
                                               f"demo-{s.replace('_', '-')}", "--seed", str(args.seed),
                                               "--duration", str(args.duration), *zargs],
                                              os.path.join(logs, f"teleop-{s}.log"))
            for s in scenes:
                p = procs[f"teleop-{s}"]
                try:
                    rc = p.wait(args.duration + 60)
                except subprocess.TimeoutExpired:
                    rc = None
                if rc != 0:
                    failures.append(f"teleop {s} exited with {rc} (see {logs})")

            def episodes():
                try:
                    lst = control(session, "list")["episodes"]
                except ControlError:
                    return None
                got = {e.get("scene"): e for e in lst
                       if e.get("device", "").startswith("demo-") and e.get("episode") not in old}
                return got if all(s in got and got[s].get("repaired") and _live_done(got[s]) for s in scenes) else None
            try:
                eps = _wait(episodes, 90, "the repaired paths", step=0.2)
            except DemoError as e:
                failures.append(str(e))
                eps = {}
            for s in scenes:
                e = eps.get(s)
                if not e:
                    failures.append(f"no repaired episode for {s}")
                    continue
                failures += _show(load_scene(s), s, os.path.join(store, e["episode"]), e, out, metrics_table, evaluate,
                                  plot_paths)
    except DemoError as e:
        failures.append(str(e))
    finally:
        for name, p in procs.items():
            rc = stop_process(p)
            if name in ("recorder", "repair") and rc not in (0, -signal.SIGINT, 130):
                failures.append(f"{name} exited with {rc} (see {logs})")
    print(f"\ndemo: wrote {', '.join(sorted(f for f in os.listdir(out) if f.endswith(('.npy', '.png'))))}"
          f" in {out} ({time.monotonic() - t0:.1f} s)")
    for f in failures:
        print(f"demo: FAILED: {f}", file=sys.stderr)
    return 1 if failures else 0


def _live_done(e: dict) -> bool:
    """The episode's live repair has answered (its path, or an error in its summary)."""
    return "repair_ready_ms" in e or "live_repaired" in e or e.get("live_error") is not None


def _show(scene, s: str, d: str, e: dict, out: str, metrics_table, evaluate, plot_paths) -> list[str]:
    """Print one scene's table and repair_ready_ms, write its arrays and picture: the failures."""
    import json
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
    paths = {"raw": raw, "proxy": proxy, "live repaired": live, "repaired": rep}
    table = {k: evaluate(p, checker, a, b) for k, p in paths.items() if p is not None}
    raw.save(os.path.join(out, f"{s}.recorded.npy"))
    rep.save(os.path.join(out, f"{s}.repaired.npy"))
    drawn = {"raw": raw.states}
    if proxy is not None:
        proxy.save(os.path.join(out, f"{s}.proxy.npy"))
        drawn["proxy"] = proxy.states
    else:
        failures.append(f"{s}: no proxy stream (was collision feedback off?)")
    if live is not None:
        live.save(os.path.join(out, f"{s}.live_repaired.npy"))
        drawn["repaired"] = live.states
    else:
        failures.append(f"{s}: no live repaired path ({(summ.get('live_repair') or {}).get('error', 'no result')})")
        drawn["repaired"] = rep.states
    plot_paths(scene, drawn, os.path.join(out, f"{s}.png"),
               f"{s}: a scripted operator with collision feedback, repaired live",
               {k: ~checker.valid_batch(q) for k, q in drawn.items()})
    meta = raw.metadata
    print(f"\n== {s}: episode {e['episode']}")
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
    print(f"   repair {'accepted' if acc else 'not accepted' if acc is not None else 'done'}")
    if not acc:
        failures.append(f"{s}: the repaired path was not accepted")
    if live is not None and not info.get("accepted"):
        failures.append(f"{s}: the live repaired path was not accepted")
    return failures


def _load(filename, scene):
    from pathmod.path import load_path
    return load_path(filename, scene.space)


def _dead(procs) -> bool:
    return any(p.poll() is not None for p in procs.values())


def _check(procs) -> None:
    for name, p in procs.items():
        if p.poll() is not None:
            raise DemoError(f"{name} exited early with {p.returncode}")
