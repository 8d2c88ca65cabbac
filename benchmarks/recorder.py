"""``pathmod bench recorder``: N scripted devices at 1 kHz into one recorder for T seconds.

(About 440 lines: one benchmark's load, crash and before/after phases, the floor's subscriber
and the counting from the episode files, which tests/test_bench_recorder.py checks alone.)

Phase 1 (load): samples lost (each device's sequence numbers 0..n-1 that are in no episode
file, counted from the files; duplicates there and the recorder's own counts beside them),
latency from publish to durable write (the sample's publish stamp to the moment its record was
written to the file, as the recorder measures it at each flush; CLOCK_MONOTONIC is shared by
processes on one machine), recorder CPU (from /proc), and the publishers' achieved rate. Phase 2 (crash): the same load, the recorder killed with
SIGKILL half way; samples published before the kill but not in the files (at most the flush
interval's worth plus what was in flight), of them those published 20 ms or more before the kill
(no longer in flight: what the recorder itself had not written), then after a restart and the
history replay.

Each device is its own ``pathmod teleop`` process (benchmarks.support.operators), with its own zenoh
session, as operators run them; the router runs in this process, the recorder as a subprocess
(``pathmod serve recorder``). The devices play their planned motion and sleep to each tick
(``--no-realtime``). ``--device-realtime`` paces them as ``pathmod teleop`` does by default
(SCHED_FIFO, memory locked, the collector off), less its spin over the last 200 us before each
tick (1.6 of a 2-CPU machine for eight): their ticks then keep time (0.7% late against 18%),
but eight SCHED_FIFO loops on 2 CPUs delay the recorder's and the floor subscriber's receiving
threads (p99 145-174 ms against 12 ms), so the table would measure that instead of the recorder.
``--device-feedback`` simulates each operator tick by tick against the collision feedback,
150-300 us a tick, more than 2 CPUs for eight (the loop-rate row then says the rate the slowest
device achieved, the load actually offered).
What each device had sent by the kill is read from the publish stamps in the
finished files (CLOCK_MONOTONIC, shared by the processes), which the replay completed.

The floor: this machine's virtual CPUs stall for tens of milliseconds a few times a second
(a Python loop that only sleeps 1 ms sees it), so an absolute p99 says as much about the
machine's moment as about the recorder. During phase 1 a bare subscriber in a third process
(``floor_sink``: the recorder's drain loop, one write per batch, no bookkeeping) takes the same
samples at the same time; its publish -> write latency is the floor any Python recorder on this
bus and machine would see, and the difference is the recorder's own share.

``--against REF`` (a git ref or a checkout's folder): after this code's run, the same load phase
into a recorder running REF's code, then into this code's again, and a table of the three
(lost, latency, floor, CPU): before/after in one run, on the same machine's moment.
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

from services.net.procs import ROOT, child_env, free_port, wait_until

from recorder import episode_file as ef
from benchmarks.support import common_args


def _nice_of(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[16])


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def recorder_env(code: str | None = None) -> dict:
    """The recorder process's environment: this checkout's code, or ``code`` (a folder holding
    other code: ``--against``) first on PYTHONPATH."""
    env = child_env()
    if code is not None:
        env["PYTHONPATH"] = code + os.pathsep + env["PYTHONPATH"]
    return env


def _spawn_recorder(port: int, store: str, flush: float, each_batch: bool = True, nice: int = 0,
                    live: bool = True, code: str | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pathmod.cli", "serve", "recorder", "--store", store, "--spacing", "0",
                             "--live-repair" if live else "--no-live-repair",
                             "--no-publish", "--flush-interval", str(flush), "--nice", str(nice),
                             "--write-each-batch" if each_batch else "--no-write-each-batch",
                             "--resume-timeout", "3", "-m", "peer",
                             "-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=recorder_env(code))


def floor_sink(port: int, out: str, store: str) -> None:
    """The bare subscriber of the floor measurement (run as ``python -m benchmarks.recorder floor``):
    drain zenoh's queue as the recorder does, append each batch's payloads to one file with one
    write, and histogram publish -> write; on SIGTERM, write the percentiles to ``out`` (JSON)."""
    import numpy as np
    import zenoh
    from services.net.zenoh_config import loopback_config
    from recorder.service.latency import LAT_BIN_NS, LAT_BINS, hist_percentile_ms
    from recorder.service import DRAIN_BATCH, IDLE_SLEEP, SAMPLE_QUEUE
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
    return subprocess.Popen([sys.executable, "-m", "benchmarks.recorder", "floor", str(port), os.path.join(store, "floor.json"),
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


def read_store(store: str) -> tuple[dict, dict]:
    """The sample records of the episode files under ``store``: per device id, ``{seq: publish
    stamp (t_mono, ns)}`` of the first record of each number, and how many records repeated one."""
    stamps: dict[str, dict] = {}
    dup: dict[str, int] = {}
    for d in sorted(os.listdir(store)) if os.path.isdir(store) else []:
        fn = os.path.join(store, d, "episode.rec")
        if not os.path.isfile(fn):
            continue
        recs = ef.read_records(fn).records
        if not recs or recs[0][0] != ef.HEADER:
            continue
        dev = ef.unpack(recs[0][1])["device"]
        have = stamps.setdefault(dev, {})
        dup.setdefault(dev, 0)
        for kind, payload in recs:
            if kind == ef.SAMPLE:
                m = msgpack.unpackb(payload)
                if m["seq"] in have:
                    dup[dev] += 1
                else:
                    have[m["seq"]] = m["t_mono"]
    return stamps, dup


def stored_counts(store: str, sent: dict[str, int], read: tuple[dict, dict] | None = None) -> dict:
    """What the episode files under ``store`` hold against what each device sent (``sent``:
    device id -> n, the device used sequence numbers 0..n-1), read from the files themselves
    (or from ``read``, what :func:`read_store` returned earlier): ``stored`` (distinct numbers
    in a file), ``lost`` (sent, in no file: never negative), ``duplicates`` (sample records
    beyond the first of their number), ``unexpected`` (numbers beyond what the device had sent),
    each per device (``per_device``) and summed. Every device counts against its own n: with
    feedback, each scripted operator's episode has its own length."""
    stamps, dup = read if read is not None else read_store(store)
    per = {}
    for dev in sorted(set(sent) | set(stamps)):
        have, n = stamps.get(dev, {}), sent.get(dev, 0)
        inside = sum(1 for q in have if 0 <= q < n)
        per[dev] = {"sent": n, "stored": len(have), "lost": n - inside, "duplicates": dup.get(dev, 0),
                    "unexpected": len(have) - inside}
    return {**{k: sum(v[k] for v in per.values()) for k in ("sent", "stored", "lost", "duplicates", "unexpected")},
            "per_device": per}


def published_by(read: tuple[dict, dict], t_ns: int) -> dict[str, int]:
    """Per device, how many samples it had stamped for publishing by ``t_ns`` (CLOCK_MONOTONIC,
    shared by the processes of one machine), from the stamps the files hold: one more than the
    highest number stamped by then (a device numbers its samples in the order it stamps them)."""
    return {dev: 1 + max((q for q, t in have.items() if t <= t_ns), default=-1) for dev, have in read[0].items()}


def _operators(n, seconds, rate, feedback=False, realtime=False):
    """``n`` scripted operators, each its own ``pathmod teleop`` process (benchmarks.support.operators).
    Without feedback (the default) each plays its planned motion, simulated when it opens, and
    sleeps to each tick; ``realtime``: paced as teleop paces by default, without the spin (the
    module docstring says why both are off by default)."""
    from benchmarks.support.operators import OperatorRun
    return [OperatorRun("walls" if i % 2 == 0 else "hook_rigid", f"bench-{i}",
                        options=(("seed", i), ("duration", seconds), ("rate_hz", rate)), feedback=feedback,
                        realtime=realtime, spin_us=0, linger=3.0, history=max(60.0, seconds)) for i in range(n)]


def _phase(session, port, store, n, seconds, rate, flush, kill_at=None, each_batch=True, floor=False, nice=0,
           live=True, feedback=False, realtime=False, code=None):
    from services.net.keys import Keys
    from recorder.client import status
    from benchmarks.support.operators import run_operators
    rec = _spawn_recorder(port, store, flush, each_batch, nice, live, code)
    sink = _spawn_floor(port, store + "-floor") if floor else None
    res = {}
    try:
        if not wait_until(lambda: list(session.liveliness().get("pathmod/alive/recorder/main", timeout=1.0)), 60):
            raise RuntimeError("the recorder did not start")
        if sink is not None:
            time.sleep(1.0)  # its subscription must be known before the first sample
        runs = _operators(n, seconds, rate, feedback, realtime)
        res["recorder_nice"] = _nice_of(rec.pid)
        ops, failed = [], []

        def operate():
            try:
                ops.extend(run_operators(runs, port, store + "-operators", timeout=2 * seconds + 180))
            except BaseException as e:  # raised again below, in this thread
                failed.append(e)
        th = threading.Thread(target=operate, daemon=True)
        th.start()
        # the load starts once every device's loop is up (its token is declared just before)
        alive = Keys().alive_all("teleop")
        if not wait_until(lambda: failed or len(list(session.liveliness().get(alive, timeout=1.0))) >= n, 120):
            raise RuntimeError("the operators did not all start")
        cpu0, t0 = _cpu_seconds(rec.pid), time.monotonic()
        if kill_at is not None and not failed:
            time.sleep(kill_at)
            kill_ns = time.monotonic_ns()
            os.kill(rec.pid, signal.SIGKILL)
            rec.wait()
            at_kill = read_store(store)  # what was on disk when the recorder died
            rec = _spawn_recorder(port, store, flush, each_batch, nice, live, code)
        th.join()
        if failed:
            raise failed[0]
        if sink is not None:
            sink.terminate()
            sink.wait(20)
            with open(os.path.join(store + "-floor", "floor.json")) as f:
                res["floor_ms"] = json.load(f)
        res["load_seconds"] = time.monotonic() - t0
        res["cpu_seconds"] = _cpu_seconds(rec.pid) - (cpu0 if kill_at is None else 0.0)
        sent = {o["device"]: o["samples"] for o in ops}
        res["published"] = sum(sent.values())
        res["operators"] = ops
        res["publisher"] = {"ticks": sum(o["ticks"] for o in ops), "late_ticks": sum(o["late_ticks"] for o in ops),
                            "rate_hz": min(o["rate_hz"] for o in ops), "rate_hz_max": max(o["rate_hz"] for o in ops),
                            "seconds": max(o["seconds"] for o in ops), "paced": ops[0].get("realtime", "plain sleeps")}
        done = wait_until(lambda: (lambda s: s if len(s) >= n else None)(_summaries(store)), 120, 0.2) or _summaries(store)
        res["episodes"] = len(done)
        res["interrupted"] = sum(1 for s in done if s.get("interrupted"))
        # the recorder's own accounts: numbers it declared lost (GAP records) and ones it
        # received twice (counted, never stored)
        res["declared_lost"] = sum(s.get("lost", 0) for s in done)
        res["duplicates_received"] = sum(s.get("duplicates", 0) for s in done)
        final = read_store(store)
        res["counts"] = stored_counts(store, sent, final)
        if kill_at is not None:
            # what each device had stamped by the kill (and OLD s before it: no longer in
            # flight), from the stamps of the finished files, which the replay completed
            published = published_by(final, kill_ns)
            res["published_at_kill"] = sum(published.values())
            res["on_disk_after_kill"] = stored_counts(store, published, at_kill)["stored"]
            res["old_not_on_disk"] = stored_counts(store, published_by(final, kill_ns - int(OLD * 1e9)), at_kill)["lost"]
        else:
            st = status(session)
            res["latency_ms"] = {k: st[f"latency_{k}_ms"] for k in ("p50", "p99", "max")}
            res["bus_latency_ms"] = {k: st[f"bus_latency_{k}_ms"] for k in ("p50", "p99")}
            res["recorder_cpu_fraction"] = res["cpu_seconds"] / res["load_seconds"]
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


def add_args(p) -> None:
    import argparse
    common_args(p, seconds="the run's length (default 60)", against=True)
    p.add_argument("--devices", type=int, default=8, help="scripted devices")
    p.add_argument("--recorder-live-repair", action=argparse.BooleanOptionalAction, default=True,
                   help="the recorder's --live-repair (default: on)")
    p.add_argument("--rate", type=float, default=1000.0, help="rate per device (Hz)")
    p.add_argument("--device-feedback", action=argparse.BooleanOptionalAction, default=False,
                   help="the scripted devices run the collision feedback (default: off, their planned motion: eight "
                        "operators simulated against the feedback at 1 kHz, 150-300 us a tick each, need more than 2 CPUs)")
    p.add_argument("--device-realtime", action=argparse.BooleanOptionalAction, default=False,
                   help="pace each device process as `pathmod teleop` does by default, SCHED_FIFO where permitted, but "
                        "sleeping to each tick (teleop's 200 us spin would be 1.6 of 2 CPUs for eight); default: off, "
                        "plain sleeps: eight SCHED_FIFO loops on 2 CPUs delay the recorder's and the floor's receiving "
                        "threads (p99 145-174 ms against 12 ms), so the table would measure them instead of the recorder")
    p.add_argument("--no-kill", action="store_true", help="skip the kill -9 phase")
    p.add_argument("--flush-interval", type=float, default=0.005, help="the recorder's --flush-interval")
    p.add_argument("--no-floor", action="store_true", help="skip the bare-subscriber floor measurement")
    p.add_argument("--recorder-nice", type=int, default=-10, help="the recorder's --nice (default -10; 0 for normal priority)")
    p.add_argument("--write-each-batch", action=argparse.BooleanOptionalAction, default=True,
                   help="the recorder's --write-each-batch")


def run(args) -> int:
    import zenoh
    from services.net.zenoh_config import loopback_config
    n, seconds, rate = args.devices, args.seconds or 60.0, args.rate  # --seconds: pathmod's bench option
    if args.quick:
        n, seconds = min(n, 4), min(seconds, 5.0)
    flush = getattr(args, "flush_interval", 0.005)
    each_batch = getattr(args, "write_each_batch", True)
    floor = not getattr(args, "no_floor", False)
    nice = getattr(args, "recorder_nice", -10)
    live = getattr(args, "recorder_live_repair", True)
    feedback = getattr(args, "device_feedback", False)
    realtime = getattr(args, "device_realtime", False)
    tmp = tempfile.mkdtemp(prefix="pathmod-bench-recorder-")
    port = free_port()
    out = {"devices": n, "seconds": seconds, "rate_hz": rate, "flush_interval_s": flush, "write_each_batch": each_batch,
           "recorder_nice_asked": nice, "live_repair": live, "device_feedback": feedback,
           "device_realtime": realtime, "load_average_start": os.getloadavg()[0]}
    try:
        with zenoh.open(loopback_config(port, listen=True, mode="router")) as session:
            load = _phase(session, port, os.path.join(tmp, "load"), n, seconds, rate, flush, each_batch=each_batch,
                          floor=floor, nice=nice, live=live, feedback=feedback, realtime=realtime)
            out["load"] = load
            crash = None
            if not args.no_kill:
                cs = min(seconds, 10.0)
                crash = _phase(session, port, os.path.join(tmp, "crash"), n, cs, rate, flush, kill_at=cs / 2,
                               each_batch=each_batch, nice=nice, live=live, feedback=feedback, realtime=realtime)
                out["crash"] = crash
            if getattr(args, "against", None):
                # the same load once more, the recorder from REF (the devices, the bus and the
                # floor as they are), then this code's again: before/after in one run, each side
                # measured once before and once after the other
                from benchmarks.support.checkout import checkout
                with checkout(args.against) as code:
                    out["against"] = {"ref": args.against, "load": _phase(
                        session, port, os.path.join(tmp, "against"), n, seconds, rate, flush, each_batch=each_batch,
                        floor=floor, nice=nice, live=live, feedback=feedback, realtime=realtime, code=code)}
                out["load_again"] = _phase(session, port, os.path.join(tmp, "again"), n, seconds, rate, flush,
                                           each_batch=each_batch, floor=floor, nice=nice, live=live, feedback=feedback,
                                           realtime=realtime)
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
            ("publisher loop rate (slowest device)", f"{offered:.1f} Hz", f"{rate:g} Hz"),
            ("  ticks started > 1 period behind schedule", f"{late} of {ticks}", "reported"),
            ("  paced as", pub.get("paced") or "plain sleeps", "")]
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
    print(f"recorder benchmark: {n} scripted devices, each its own `pathmod teleop` process (feedback "
          f"{'on' if feedback else 'off'}, {'realtime pacing, no spin' if realtime else 'plain sleeps'}) x {rate:g} Hz for "
          f"{seconds:g} s into one recorder (flush interval {flush * 1000:g} ms, write each batch {'on' if each_batch else 'off'}, recorder at nice "
          f"{load['recorder_nice']}{'' if load['recorder_nice'] == nice else f', asked {nice}'}); machine: {os.cpu_count()} cores, load average {out['load_average_start']:.1f} at the start, {load1:.1f} at the end")
    w = max(len(r[0]) for r in rows) + 2
    print(f"{'':<{w}}{'measured':<36}target")
    for a, b, c in rows:
        print(f"{a:<{w}}{b:<36}{c}")
    if "against" in out:
        print(f"\nbefore/after, the same load into each recorder in turn (this code, {out['against']['ref']}, this "
              "code again):")
        print(f"{'code':<22}{'lost':>6}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'floor p99':>11}{'p99-floor':>11}{'CPU':>6}")
        for name, ph in (("this code", load), (out["against"]["ref"][:21], out["against"]["load"]),
                         ("this code, again", out["load_again"])):
            fl = (ph.get("floor_ms") or {}).get("p99")
            lt = ph["latency_ms"]
            floor_cols = ("", "") if fl is None else (f"{fl:.1f}", f"{lt['p99'] - fl:.1f}")
            print(f"{name:<22}{ph['counts']['lost']:>6}{lt['p50']:>9.1f}{lt['p99']:>9.1f}{lt['max']:>9.1f}"
                  f"{floor_cols[0]:>11}{floor_cols[1]:>11}{100 * ph['recorder_cpu_fraction']:>5.0f}%")
        lost += out["against"]["load"]["counts"]["lost"] + out["load_again"]["counts"]["lost"]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    ok = lost == 0 and cnt["duplicates"] == 0 and (not crash or crash["counts"]["lost"] == crash["counts"]["duplicates"] == 0)
    return 0 if ok else 1


if __name__ == "__main__":  # python -m benchmarks.recorder floor PORT OUT STORE (the floor measurement's subscriber)
    if len(sys.argv) == 5 and sys.argv[1] == "floor":
        floor_sink(int(sys.argv[2]), sys.argv[3], sys.argv[4])
    else:
        sys.exit("usage: python -m benchmarks.recorder floor PORT OUT.json STORE_DIR (run by `pathmod bench recorder`)")
