"""``pathmod bench recorder``: N scripted devices at 1 kHz into one recorder for T seconds.

Phase 1 (load): samples lost, latency from publish to durable write (the sample's publish
stamp to the moment its record was written to the file, as the recorder measures it at each
flush; CLOCK_MONOTONIC is shared by processes on one machine), recorder CPU (from /proc), and
the publishers' achieved rate. Phase 2 (crash): the same load, the recorder killed with
SIGKILL half way; samples published before the kill but not in the files (at most the flush
interval's worth plus what was in flight), then after a restart and the history replay.

The recorder runs as a subprocess (``pathmod serve recorder``); the router and the devices run in
this process (one loop steps every device each millisecond, as the teleop publisher does).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

from services.procs import wait_until

from . import episode_file as ef


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def _spawn_recorder(port: int, store: str, flush: float) -> subprocess.Popen:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "pathmod.cli", "serve", "recorder", "--store", store, "--spacing", "0",
                             "--no-publish", "--flush-interval", str(flush), "--resume-timeout", "3", "-m", "peer",
                             "-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)




def _summaries(store):
    out = []
    for d in sorted(os.listdir(store)):
        try:
            with open(os.path.join(store, d, "summary.json")) as f:
                out.append(json.load(f))
        except (OSError, ValueError):
            pass
    return out


def _disk_samples(store) -> dict:
    out = {}
    for d in os.listdir(store):
        fn = os.path.join(store, d, "episode.rec")
        if os.path.isfile(fn):
            recs = ef.read_records(fn).records
            dev = ef.unpack(recs[0][1])["device"] if recs and recs[0][0] == ef.HEADER else d
            out[dev] = sum(1 for k, _ in recs if k == ef.SAMPLE)
    return out


def _devices(session, n, seconds, rate):
    from pathmod.scenes import load_scene
    from .devices import make_device
    from .teleop import DeviceChannel
    chans = []
    for i in range(n):
        scene = load_scene("walls" if i % 2 == 0 else "hook_rigid")
        d = make_device("scripted", scene, seed=i, duration=seconds, rate_hz=rate).open()
        chans.append(DeviceChannel(session, d, f"bench-{i}", history_seconds=max(60.0, seconds)))
    return chans


def _phase(session, port, store, n, seconds, rate, flush, kill_at=None):
    from .client import status
    from .teleop import run_loop
    rec = _spawn_recorder(port, store, flush)
    res = {}
    try:
        if not wait_until(lambda: list(session.liveliness().get("pathmod/recorder/main/alive", timeout=1.0)), 60):
            raise RuntimeError("the recorder did not start")
        chans = _devices(session, n, seconds, rate)
        cpu0, t0 = _cpu_seconds(rec.pid), time.monotonic()
        stats = {}
        th = threading.Thread(target=lambda: stats.update(run_loop(chans, rate, linger=3.0)), daemon=True)
        th.start()
        if kill_at is not None:
            time.sleep(kill_at)
            res["published_at_kill"] = sum(c.seq for c in chans)
            os.kill(rec.pid, signal.SIGKILL)
            rec.wait()
            res["on_disk_after_kill"] = sum(_disk_samples(store).values())
            rec = _spawn_recorder(port, store, flush)
        th.join()
        res["load_seconds"] = time.monotonic() - t0
        res["cpu_seconds"] = _cpu_seconds(rec.pid) - (cpu0 if kill_at is None else 0.0)
        res["published"] = sum(c.seq for c in chans)
        res["expected_per_device"] = chans[0].seq
        res["publisher"] = stats
        done = wait_until(lambda: (lambda s: s if len(s) >= n else None)(_summaries(store)), 120, 0.2) or _summaries(store)
        res["stored"] = sum(s.get("samples", 0) for s in done)
        res["lost_in_gaps"] = sum(s.get("lost", 0) for s in done)
        res["episodes"] = len(done)
        res["interrupted"] = sum(1 for s in done if s.get("interrupted"))
        if kill_at is None:
            st = status(session)
            res["latency_ms"] = {k: st[f"latency_{k}_ms"] for k in ("p50", "p99", "max")}
            res["bus_latency_ms"] = {k: st[f"bus_latency_{k}_ms"] for k in ("p50", "p99")}
            res["recorder_cpu_fraction"] = res["cpu_seconds"] / res["load_seconds"]
        for c in chans:
            c.close()
    finally:
        if rec.poll() is None:
            rec.send_signal(signal.SIGINT)
            try:
                rec.wait(20)
            except subprocess.TimeoutExpired:
                rec.kill()
    return res


def run(args) -> int:
    import zenoh
    from services.zenoh_config import loopback_config
    n, seconds, rate = args.devices, args.seconds, args.rate
    if args.quick:
        n, seconds = min(n, 4), min(seconds, 5.0)
    flush = 0.005
    tmp = tempfile.mkdtemp(prefix="pathmod-bench-recorder-")
    import socket
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    out = {"devices": n, "seconds": seconds, "rate_hz": rate, "flush_interval_s": flush}
    try:
        with zenoh.open(loopback_config(port, listen=True, mode="router")) as session:
            load = _phase(session, port, os.path.join(tmp, "load"), n, seconds, rate, flush)
            out["load"] = load
            crash = None
            if not args.no_kill:
                cs = min(seconds, 10.0)
                crash = _phase(session, port, os.path.join(tmp, "crash"), n, cs, rate, flush, kill_at=cs / 2)
                out["crash"] = crash
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    exp = load["expected_per_device"] * n
    lost = exp - load["stored"]
    lat = load["latency_ms"]
    pub = load["publisher"]
    rows = [("samples published", f"{load['published']}", ""),
            ("samples stored", f"{load['stored']}", ""),
            ("samples lost", f"{lost}", "0"),
            ("publish -> durable write p50", f"{lat['p50']:.1f} ms", ""),
            ("publish -> durable write p99", f"{lat['p99']:.1f} ms", "< 20 ms"),
            ("publish -> durable write max", f"{lat['max']:.1f} ms", ""),
            ("  of which publish -> recorder dequeue", f"p50 {load['bus_latency_ms']['p50']:.1f} ms, p99 {load['bus_latency_ms']['p99']:.1f} ms", ""),
            ("recorder CPU", f"{100 * load['recorder_cpu_fraction']:.0f}% of one core", "reported"),
            ("publisher loop rate", f"{pub.get('rate_hz', 0):.1f} Hz ({pub.get('late_ticks', 0)} late ticks)", f"{rate:g} Hz")]
    if crash:
        per = crash["published_at_kill"] - crash["on_disk_after_kill"]
        cexp = crash["expected_per_device"] * n
        rows += [("kill -9 under load: published before kill", f"{crash['published_at_kill']}", ""),
                 ("  on disk right after the kill", f"{crash['on_disk_after_kill']}", ""),
                 ("  lost before replay", f"{per} ({per / n / rate * 1000:.1f} ms per device)", f"<= flush ({flush * 1000:g} ms) + in flight"),
                 ("  lost after restart + history replay", f"{cexp - crash['stored']}", "0"),
                 ("  episodes marked interrupted", f"{crash['interrupted']} of {crash['episodes']}", f"{n}")]
        out["crash_lost_before_replay"] = per
        out["crash_lost_after_replay"] = cexp - crash["stored"]
    out["lost"] = lost
    load1 = os.getloadavg()[0]
    out["load_average_after"] = load1
    print(f"recorder benchmark: {n} scripted devices x {rate:g} Hz for {seconds:g} s into one recorder"
          f" (flush interval {flush * 1000:g} ms); machine: {os.cpu_count()} cores, load average {load1:.1f} at the end")
    w = max(len(r[0]) for r in rows) + 2
    print(f"{'':<{w}}{'measured':<36}target")
    for a, b, c in rows:
        print(f"{a:<{w}}{b:<36}{c}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0 if lost == 0 else 1
