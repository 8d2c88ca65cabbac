"""``pathmod bench recorder``: N scripted devices at 1 kHz into one recorder for T seconds.

Phase 1 (load): samples lost (each device's sequence numbers 0..n-1 that are in no episode
file, counted from the files; duplicates there and the recorder's own counts beside them),
latency from publish to durable write (the sample's publish stamp to the moment its record was
written to the file, as the recorder measures it at each flush; CLOCK_MONOTONIC is shared by
processes on one machine), recorder CPU (from /proc), and the publishers' achieved rate. Phase 2 (crash): the same load, the recorder killed with
SIGKILL half way; samples published before the kill but not in the files (at most the flush
interval's worth plus what was in flight), of them those published 20 ms or more before the kill
(no longer in flight: what the recorder itself had not written), then after a restart and the
history replay.

The devices play their planned motion (``--device-feedback``: each operator simulated tick by
tick against the collision feedback, which one loop cannot do for eight at 1 kHz on a small
machine; the loop-rate row says the rate each device achieved, the load actually offered).
The recorder runs as a subprocess (``pathmod serve recorder``); the router and the devices run in
this process (one loop steps every device each millisecond, as the teleop publisher does).

The floor: this machine's virtual CPUs stall for tens of milliseconds a few times a second
(a Python loop that only sleeps 1 ms sees it), so an absolute p99 says as much about the
machine's moment as about the recorder. During phase 1 a bare subscriber in a third process
(``floor_sink``: the recorder's drain loop, one write per batch, no bookkeeping) takes the same
samples at the same time; its publish -> write latency is the floor any Python recorder on this
bus and machine would see, and the difference is the recorder's own share.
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

import msgpack

from services.procs import ROOT, child_env, free_port, wait_until

from . import episode_file as ef


def _nice_of(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[16])


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def _spawn_recorder(port: int, store: str, flush: float, each_batch: bool = True, nice: int = 0,
                    live: bool = True) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pathmod.cli", "serve", "recorder", "--store", store, "--spacing", "0",
                             "--live-repair" if live else "--no-live-repair",
                             "--no-publish", "--flush-interval", str(flush), "--nice", str(nice),
                             "--write-each-batch" if each_batch else "--no-write-each-batch",
                             "--resume-timeout", "3", "-m", "peer",
                             "-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env())


def floor_sink(port: int, out: str, store: str) -> None:
    """The bare subscriber of the floor measurement (run as ``python -m recorder.bench floor``):
    drain zenoh's queue as the recorder does, append each batch's payloads to one file with one
    write, and histogram publish -> write; on SIGTERM, write the percentiles to ``out`` (JSON)."""
    import numpy as np
    import zenoh
    from services.zenoh_config import loopback_config
    from .latency import LAT_BIN_NS, LAT_BINS, hist_percentile_ms
    from .service import DRAIN_BATCH, IDLE_SLEEP, SAMPLE_QUEUE
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    hist = np.zeros(LAT_BINS, dtype=np.int64)
    fd = os.open(os.path.join(store, "floor.bin"), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    with zenoh.open(loopback_config(port)) as session:
        sub = session.declare_subscriber("pathmod/teleop/*/state", zenoh.handlers.FifoChannel(SAMPLE_QUEUE))
        while not stop.is_set():
            stamps, chunks = [], []
            while len(stamps) < DRAIN_BATCH:
                smp = sub.try_recv()
                if smp is None:
                    break
                raw = smp.payload.to_bytes()
                stamps.append(msgpack.unpackb(raw)["t_mono"])
                chunks.append(raw)
            if not stamps:
                time.sleep(IDLE_SLEEP[0])
                continue
            os.write(fd, b"".join(chunks))
            t = time.monotonic_ns()
            for s in stamps:
                hist[min(LAT_BINS - 1, max(0, (t - s) // LAT_BIN_NS))] += 1
    os.close(fd)
    with open(out, "w") as f:
        json.dump({"samples": int(hist.sum()), **{k: hist_percentile_ms(hist, q) for k, q in
                                                  (("p50", 50), ("p99", 99), ("max", 100))}}, f)


def _spawn_floor(port: int, store: str) -> subprocess.Popen:
    os.makedirs(store, exist_ok=True)
    return subprocess.Popen([sys.executable, "-m", "recorder.bench", "floor", str(port), os.path.join(store, "floor.json"),
                             store], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env(), cwd=ROOT)


OLD = 0.02  # seconds: a sample published this long before the kill has reached the recorder


def _summaries(store):
    out = []
    for d in sorted(os.listdir(store)):
        try:
            with open(os.path.join(store, d, "summary.json")) as f:
                out.append(json.load(f))
        except (OSError, ValueError):
            pass
    return out


def stored_counts(store: str, sent: dict[str, int]) -> dict:
    """What the episode files under ``store`` hold against what each device sent (``sent``:
    device id -> n, the device used sequence numbers 0..n-1), read from the files themselves:
    ``stored`` (distinct numbers in a file), ``lost`` (sent, in no file: never negative),
    ``duplicates`` (sample records beyond the first of their number), ``unexpected`` (numbers
    beyond what the device had sent), each per device (``per_device``) and summed. Every device
    counts against its own n: with feedback, each scripted operator's episode has its own length."""
    seqs: dict[str, set] = {d: set() for d in sent}
    dup = dict.fromkeys(sent, 0)
    for d in sorted(os.listdir(store)) if os.path.isdir(store) else []:
        fn = os.path.join(store, d, "episode.rec")
        if not os.path.isfile(fn):
            continue
        recs = ef.read_records(fn).records
        if not recs or recs[0][0] != ef.HEADER:
            continue
        dev = ef.unpack(recs[0][1])["device"]
        have = seqs.setdefault(dev, set())
        dup.setdefault(dev, 0)
        for kind, payload in recs:
            if kind == ef.SAMPLE:
                seq = msgpack.unpackb(payload)["seq"]
                if seq in have:
                    dup[dev] += 1
                have.add(seq)
    per = {}
    for dev, have in seqs.items():
        n = sent.get(dev, 0)
        inside = sum(1 for q in have if 0 <= q < n)
        per[dev] = {"sent": n, "stored": len(have), "lost": n - inside, "duplicates": dup[dev],
                    "unexpected": len(have) - inside}
    return {**{k: sum(v[k] for v in per.values()) for k in ("sent", "stored", "lost", "duplicates", "unexpected")},
            "per_device": per}


def _devices(session, n, seconds, rate, feedback=False):
    """``n`` scripted operators. Without feedback (the default) each plays its planned motion,
    simulated when it opens, so one loop can step eight at 1 kHz; with it each operator is
    simulated tick by tick against the feedback, which costs this loop more than a millisecond
    per tick for eight of them (the achieved rate row says what was offered)."""
    from pathmod.scenes import load_scene
    from .devices import make_device
    from .teleop import DeviceChannel
    chans = []
    for i in range(n):
        scene = load_scene("walls" if i % 2 == 0 else "hook_rigid")
        d = make_device("scripted", scene, seed=i, duration=seconds, rate_hz=rate).open()
        chans.append(DeviceChannel(session, d, f"bench-{i}", history_seconds=max(60.0, seconds), feedback=feedback))
    return chans


def _phase(session, port, store, n, seconds, rate, flush, kill_at=None, each_batch=True, floor=False, nice=0,
           live=True, feedback=False):
    from .client import status
    from .teleop import run_loop
    rec = _spawn_recorder(port, store, flush, each_batch, nice, live)
    sink = _spawn_floor(port, store + "-floor") if floor else None
    res = {}
    try:
        if not wait_until(lambda: list(session.liveliness().get("pathmod/alive/recorder/main", timeout=1.0)), 60):
            raise RuntimeError("the recorder did not start")
        if sink is not None:
            time.sleep(1.0)  # its subscription must be known before the first sample
        chans = _devices(session, n, seconds, rate, feedback)
        res["recorder_nice"] = _nice_of(rec.pid)
        cpu0, t0 = _cpu_seconds(rec.pid), time.monotonic()
        stats = {}
        th = threading.Thread(target=lambda: stats.update(run_loop(chans, rate, linger=3.0)), daemon=True)
        th.start()
        if kill_at is not None:
            time.sleep(max(0.0, kill_at - OLD))
            old = {c.id: c.seq for c in chans}  # published OLD s before the kill: no longer in flight
            time.sleep(OLD)
            at_kill = {c.id: c.seq for c in chans}
            os.kill(rec.pid, signal.SIGKILL)
            rec.wait()
            res["published_at_kill"] = sum(at_kill.values())
            res["on_disk_after_kill"] = stored_counts(store, at_kill)["stored"]
            res["old_not_on_disk"] = stored_counts(store, old)["lost"]  # of those, the numbers in no file
            rec = _spawn_recorder(port, store, flush, each_batch, nice, live)
        th.join()
        if sink is not None:
            sink.terminate()
            sink.wait(20)
            with open(os.path.join(store + "-floor", "floor.json")) as f:
                res["floor_ms"] = json.load(f)
        res["load_seconds"] = time.monotonic() - t0
        res["cpu_seconds"] = _cpu_seconds(rec.pid) - (cpu0 if kill_at is None else 0.0)
        sent = {c.id: c.seq for c in chans}
        res["published"] = sum(sent.values())
        res["publisher"] = stats
        done = wait_until(lambda: (lambda s: s if len(s) >= n else None)(_summaries(store)), 120, 0.2) or _summaries(store)
        res["episodes"] = len(done)
        res["interrupted"] = sum(1 for s in done if s.get("interrupted"))
        # the recorder's own accounts: numbers it declared lost (GAP records) and ones it
        # received twice (counted, never stored)
        res["declared_lost"] = sum(s.get("lost", 0) for s in done)
        res["duplicates_received"] = sum(s.get("duplicates", 0) for s in done)
        res["counts"] = stored_counts(store, sent)
        if kill_at is None:
            st = status(session)
            res["latency_ms"] = {k: st[f"latency_{k}_ms"] for k in ("p50", "p99", "max")}
            res["bus_latency_ms"] = {k: st[f"bus_latency_{k}_ms"] for k in ("p50", "p99")}
            res["recorder_cpu_fraction"] = res["cpu_seconds"] / res["load_seconds"]
        for c in chans:
            c.close()
    finally:
        if sink is not None and sink.poll() is None:
            sink.kill()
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
    n, seconds, rate = args.devices, args.seconds or 60.0, args.rate  # --seconds: pathmod's bench option
    if args.quick:
        n, seconds = min(n, 4), min(seconds, 5.0)
    flush = getattr(args, "flush_interval", 0.005)
    each_batch = getattr(args, "write_each_batch", True)
    floor = not getattr(args, "no_floor", False)
    nice = getattr(args, "recorder_nice", -10)
    live = getattr(args, "recorder_live_repair", True)
    feedback = getattr(args, "device_feedback", False)
    tmp = tempfile.mkdtemp(prefix="pathmod-bench-recorder-")
    port = free_port()
    out = {"devices": n, "seconds": seconds, "rate_hz": rate, "flush_interval_s": flush, "write_each_batch": each_batch,
           "recorder_nice_asked": nice, "live_repair": live, "device_feedback": feedback}
    try:
        with zenoh.open(loopback_config(port, listen=True, mode="router")) as session:
            load = _phase(session, port, os.path.join(tmp, "load"), n, seconds, rate, flush, each_batch=each_batch,
                          floor=floor, nice=nice, live=live, feedback=feedback)
            out["load"] = load
            crash = None
            if not args.no_kill:
                cs = min(seconds, 10.0)
                crash = _phase(session, port, os.path.join(tmp, "crash"), n, cs, rate, flush, kill_at=cs / 2,
                               each_batch=each_batch, nice=nice, live=live, feedback=feedback)
                out["crash"] = crash
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    cnt = load["counts"]
    lost = cnt["lost"]
    lat = load["latency_ms"]
    pub = load["publisher"]
    ticks, late = pub.get("ticks", 0), pub.get("late_ticks", 0)
    offered = pub.get("rate_hz", 0.0)
    rows = [("samples sent (sequence numbers, all devices)", f"{cnt['sent']}", ""),
            ("samples stored (distinct, in the episode files)", f"{cnt['stored']}", ""),
            ("samples lost (sent, in no episode file)", f"{lost}", "0"),
            ("  declared lost by the recorder (GAP records)", f"{load['declared_lost']}", f"{lost} (the same)"),
            ("duplicates in the episode files", f"{cnt['duplicates']}", "0"),
            ("duplicates received (recorder, not stored)", f"{load['duplicates_received']}", "reported"),
            ("publish -> durable write p50", f"{lat['p50']:.1f} ms", ""),
            ("publish -> durable write p99", f"{lat['p99']:.1f} ms", "< 20 ms"),
            ("publish -> durable write max", f"{lat['max']:.1f} ms", ""),
            ("  of which publish -> recorder dequeue", f"p50 {load['bus_latency_ms']['p50']:.1f} ms, p99 {load['bus_latency_ms']['p99']:.1f} ms", ""),
            *([("floor: bare subscriber, same samples, same time", f"p50 {fl['p50']:.1f} ms, p99 {fl['p99']:.1f} ms, "
                f"max {fl['max']:.1f} ms", "(the machine's share)"),
               ("recorder p99 - floor p99", f"{lat['p99'] - fl['p99']:.1f} ms", "(the recorder's share)")]
              if (fl := load.get("floor_ms")) and fl.get("p99") is not None else []),
            ("recorder CPU", f"{100 * load['recorder_cpu_fraction']:.0f}% of one core", "reported"),
            # the loop's achieved tick rate is the rate each device published at: below the
            # target, the recorder was offered less load than the heading says
            ("publisher loop rate (each device)", f"{offered:.1f} Hz", f"{rate:g} Hz"),
            ("  ticks started > 1 period behind schedule", f"{late} of {ticks}", "reported")]
    if crash:
        cc = crash["counts"]
        per = crash["published_at_kill"] - crash["on_disk_after_kill"]
        crate = crash["publisher"].get("rate_hz") or rate
        rows += [("kill -9 under load: published before kill", f"{crash['published_at_kill']}", ""),
                 ("  on disk right after the kill", f"{crash['on_disk_after_kill']}", ""),
                 ("  lost before replay", f"{per} ({per / n / crate * 1000:.1f} ms per device)", f"<= flush ({flush * 1000:g} ms) + in flight"),
                 (f"  of them published >= {OLD * 1000:g} ms before the kill", f"{crash['old_not_on_disk']}",
                  f"0 (the recorder's own buffer: <= {flush * 1000:g} ms)"),
                 ("  lost after restart + history replay", f"{cc['lost']}", "0"),
                 ("  duplicates in the episode files", f"{cc['duplicates']}", "0"),
                 ("  episodes marked interrupted", f"{crash['interrupted']} of {crash['episodes']}", f"{n}")]
        out["crash_lost_before_replay"] = per
        out["crash_lost_after_replay"] = cc["lost"]
    out["lost"] = lost
    load1 = os.getloadavg()[0]
    out["load_average_after"] = load1
    print(f"recorder benchmark: {n} scripted devices (feedback {'on' if feedback else 'off'}) x {rate:g} Hz for "
          f"{seconds:g} s into one recorder (flush interval {flush * 1000:g} ms, write each batch {'on' if each_batch else 'off'}, recorder at nice "
          f"{load['recorder_nice']}{'' if load['recorder_nice'] == nice else f', asked {nice}'}); machine: {os.cpu_count()} cores, load average {load1:.1f} at the end")
    w = max(len(r[0]) for r in rows) + 2
    print(f"{'':<{w}}{'measured':<36}target")
    for a, b, c in rows:
        print(f"{a:<{w}}{b:<36}{c}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    ok = lost == 0 and cnt["duplicates"] == 0 and (not crash or crash["counts"]["lost"] == crash["counts"]["duplicates"] == 0)
    return 0 if ok else 1


if __name__ == "__main__":  # python -m recorder.bench floor PORT OUT STORE (the floor measurement's subscriber)
    if len(sys.argv) == 5 and sys.argv[1] == "floor":
        floor_sink(int(sys.argv[2]), sys.argv[3], sys.argv[4])
    else:
        sys.exit("usage: python -m recorder.bench floor PORT OUT.json STORE_DIR (run by `pathmod bench recorder`)")
