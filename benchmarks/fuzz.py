"""``pathmod bench fuzz``: 10^5 fuzz inputs per decoder, then fuzzed payloads to live services.

1. Offline: each decoder of benchmarks/support/fuzz_targets.py runs in a child process of its own under a
   memory limit (``RLIMIT_AS``: its size after start-up plus ``--memory-mb``), so a decoder that
   allocates without bound fails with MemoryError (a crash) instead of taking the machine. Input
   ``i`` is ``generate(target, Random(f"{seed}:{decoder}:{i}"))``, so any input can be made again
   from its index. A per-input alarm (``--time-limit``) stops a decoder stuck in Python code; a
   child stuck in C is killed by the parent when it stops making progress, and counted as a hang.
   Every failing input is written to ``--corpus-out`` (``<decoder>/<sha1>.bin``), ready to become
   a regression file in tests/fuzz_corpus/.
2. Live: a repair service and a recorder run as subprocesses on loopback zenoh; fuzzed repair
   requests go to ``pathmod/repair`` (from several threads, so the queue fills and ``busy`` is
   exercised too), fuzzed samples, device info, repaired paths and control requests to the
   recorder. Counted: replies by kind, ``internal`` replies, missing replies, the recorder's
   ``internal_errors``; then the service must still repair a real path, and the recorder must
   record a real scripted device's episode with every sample.

Targets: 0 crashes, 0 hangs, 0 internal errors; live: 0 internal, 0 missing, lossless after.
"""

from __future__ import annotations

import collections
import json
import mmap
import os
import random
import resource
import select
import struct
import subprocess
import sys
import tempfile
import threading
import time

from services.net.procs import ROOT, child_env, free_port, limit_memory, wait_until
from benchmarks.support import common_args

PREFIX = "pathmod"


# --- offline: one child process per decoder ----------------------------------------------------
def child(name: str, start: int, stop: int, skip: set, seed: int, time_limit: float, memory_mb: float, out: str,
          progress_file: str) -> None:
    """Run inputs ``start..stop-1`` (but ``skip``) of decoder ``name``; print a JSON line of counts
    every 5000 inputs and at the end (the counts so far survive a kill)."""
    from benchmarks.support import fuzz
    from benchmarks.support.fuzz_targets import targets
    t = targets()[name]
    seeds = t.seeds()
    fuzz.install_alarm()
    limit_memory(memory_mb)
    with open(progress_file, "r+b") as f:
        mark = mmap.mmap(f.fileno(), 8)
    counts: collections.Counter = collections.Counter()
    findings = []
    t0 = time.perf_counter()

    def report(done: int, final: bool = False):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps({"done": done, "final": final, "counts": counts, "seconds": time.perf_counter() - t0,
                          "peak_mb": peak, "findings": findings[:50]}), flush=True)

    for i in range(start, stop):
        if i in skip:
            continue
        struct.pack_into("<q", mark, 0, i)  # where a hang in C code was: the parent reads it
        data = fuzz.generate(t, random.Random(f"{seed}:{name}:{i}"), seeds)
        verdict, detail = fuzz.run_one(t, data, time_limit, alarm=True)
        if verdict == "hang":  # a loaded machine can stall any input once: a hang must repeat
            verdict, detail = fuzz.run_one(t, data, time_limit, alarm=True)
        counts[verdict] += 1
        if verdict in fuzz.FAILURES:
            findings.append({"index": i, "verdict": verdict, "detail": detail, "file": save(out, name, data)})
        if (i + 1 - start) % 5000 == 0:
            report(i + 1)
    report(stop, final=True)


def save(out: str, name: str, data: bytes) -> str:
    import hashlib
    d = os.path.join(out, name)
    os.makedirs(d, exist_ok=True)
    f = os.path.join(d, hashlib.sha1(data).hexdigest()[:16] + ".bin")
    with open(f, "wb") as fh:
        fh.write(data)
    return f


def offline(name: str, n: int, seed: int, time_limit: float, memory_mb: float, out: str) -> dict:
    """All ``n`` inputs of one decoder; a child that stops making progress (stuck in C code) or
    dies is replaced, and resumes after the input it was on, which is counted and saved."""
    from benchmarks.support import fuzz
    from benchmarks.support.fuzz_targets import targets
    total: collections.Counter = collections.Counter()
    findings, seconds, peak, start, skip = [], 0.0, 0.0, 0, set()
    stall = max(30.0, 10 * time_limit)
    fd, progress = tempfile.mkstemp(prefix="pathmod-fuzz-progress-")
    os.write(fd, b"\0" * 8)
    os.close(fd)
    try:
        while start < n:
            proc = subprocess.Popen([sys.executable, "-m", "benchmarks.fuzz", "child", name, str(start), str(n),
                                     ",".join(map(str, sorted(skip))), str(seed), str(time_limit), str(memory_mb), out,
                                     progress], cwd=ROOT, env=child_env(), stdout=subprocess.PIPE,
                                    stderr=subprocess.DEVNULL)
            latest, last, seen = None, -1, time.monotonic()
            while True:
                if select.select([proc.stdout], [], [], 1.0)[0]:
                    line = proc.stdout.readline()
                    if not line:
                        break  # the child died
                    latest = json.loads(line)
                    if latest["final"]:
                        break
                    continue
                with open(progress, "rb") as f:
                    at = struct.unpack("<q", f.read(8))[0]
                if at != last:
                    last, seen = at, time.monotonic()
                elif time.monotonic() - seen > stall:
                    break
            if latest is not None:
                total.update(latest["counts"])
                findings += latest["findings"]
                seconds += latest["seconds"]
                peak = max(peak, latest["peak_mb"])
            if latest is not None and latest["final"]:
                proc.wait()
                break
            proc.kill()  # stuck in C, or dead (a segfault, the memory limit hit in native code)
            proc.wait()
            with open(progress, "rb") as f:
                at = struct.unpack("<q", f.read(8))[0]
            t = targets()[name]
            data = fuzz.generate(t, random.Random(f"{seed}:{name}:{at}"), t.seeds())
            verdict = "hang" if proc.returncode == -9 else "crash"
            total[verdict] += 1
            findings.append({"index": at, "verdict": verdict, "detail": f"child process exit {proc.returncode}",
                             "file": save(out, name, data)})
            skip.add(at)
            start = latest["done"] if latest is not None else start
    finally:
        os.unlink(progress)
    return {"decoder": name, "inputs": sum(total.values()), "ok": total["ok"], "rejected": total["rejected"],
            "crashes": total["crash"], "hangs": total["hang"], "internal": total["internal"],
            "per_second": sum(total.values()) / seconds if seconds else 0.0, "peak_mb": peak, "findings": findings}


# --- live: fuzzed payloads to a real repair service and recorder ------------------------------
def _payloads(name: str, n: int, seed: int):
    from benchmarks.support import fuzz
    from benchmarks.support.fuzz_targets import targets
    t = targets()[name]
    seeds = t.seeds()
    for i in range(n):
        yield i, fuzz.generate(t, random.Random(f"{seed}:live-{name}:{i}"), seeds)


def _fresh_request_id(data: bytes, i: int) -> bytes:
    """Half the fuzzed requests get an id of their own, so they are judged rather than answered
    from the cache or as a ``conflict`` with the seed's id."""
    import msgpack
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:
        return data
    if isinstance(m, dict) and isinstance(m.get("request_id"), str) and i % 2:
        m["request_id"] = f"fuzz-{i}"
        try:
            return msgpack.packb(m, use_bin_type=True)
        except (ValueError, TypeError, OverflowError):
            return data
    return data


#: live replies that are findings: a bug (internal), a lost query, a worker that died on its input
LIVE_FAILURES = ("internal", "missing", "undecodable", "worker_crashed")


def fuzz_repair(session, n: int, seed: int = 1, threads: int = 4, timeout: float = 30.0,
                found: list | None = None) -> collections.Counter:
    """Send ``n`` fuzzed requests to ``<prefix>/repair``; count the replies by kind (``reply`` or
    the error code), ``missing`` (no reply in ``timeout``) and ``undecodable`` replies. Payloads
    whose reply is in ``LIVE_FAILURES`` are appended to ``found`` as (kind, payload, message)."""
    import zenoh
    from services.net.keys import Keys
    from services.net.protocol import ErrorReply, Limits, ProtocolError, decode
    key = Keys(PREFIX).repair
    counts: collections.Counter = collections.Counter()
    lock = threading.Lock()
    work = iter(list(_payloads("request", n, seed)))

    def sender():
        while True:
            with lock:
                item = next(work, None)
            if item is None:
                return
            i, data = item
            data = _fresh_request_id(data, i)
            kind, msg = "missing", ""
            for r in session.get(key, payload=data, timeout=timeout, congestion_control=zenoh.CongestionControl.BLOCK):
                try:
                    m = decode(r.ok.payload.to_bytes(), Limits(max_bytes=1 << 26))
                    kind, msg = (m.code, m.message) if isinstance(m, ErrorReply) else ("reply", "")
                except (ProtocolError, AttributeError):
                    kind = "undecodable"
                break
            with lock:
                counts[kind] += 1
                if kind in LIVE_FAILURES and found is not None:
                    found.append((kind, data, msg))

    ts = [threading.Thread(target=sender, daemon=True) for _ in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    return counts


def fuzz_recorder(session, n: int, seed: int = 1, recorder_id: str = "main", timeout: float = 10.0) -> collections.Counter:
    """``n`` fuzzed payloads, a quarter each: samples and device info for device ``op7`` (the
    seeds' device), repaired paths for a few episode ids, control requests (which must be
    answered). Counts what was sent, and control replies by ok/err (an error message)/missing."""
    import msgpack
    import zenoh
    from services.net.keys import Keys
    keys = Keys(PREFIX)
    counts: collections.Counter = collections.Counter()
    block = zenoh.CongestionControl.BLOCK
    per = max(1, n // 4)
    for _, data in _payloads("sample", per, seed):
        session.put(keys.teleop("op7", "state"), data, congestion_control=block)
        counts["sample"] += 1
    for _, data in _payloads("info", per, seed):
        session.put(keys.teleop("op7", "info"), data, congestion_control=block)
        counts["info"] += 1
    for i, data in _payloads("repaired", per, seed):
        session.put(keys.repaired(("op7-1", "fuzz", "op7")[i % 3]), data, congestion_control=block)
        counts["repaired"] += 1
    ctl = keys.recorder(recorder_id, "control")
    for _, data in _payloads("control", n - 3 * per, seed):
        replies = list(session.get(ctl, payload=data, timeout=timeout))
        kind = "missing" if not replies else "zenoh-err" if replies[0].ok is None else \
            "err" if msgpack.unpackb(replies[0].ok.payload.to_bytes()).get("type") == "error" else "ok"
        counts["control " + kind] += 1
    return counts


def real_episode(session, store: str, device_id: str = "fuzz-real", timeout: float = 60.0) -> dict:
    """A scripted operator's 1 s episode; what the recorder stored of it (``lossless``: every
    sample the device published, none lost)."""
    from pathmod.scenes import load_scene
    from recorder.devices import make_device
    from recorder.teleop import teleop
    stats = teleop(session, make_device("scripted", load_scene("walls"), seed=1, duration=1.0), device_id, linger=0.5)

    def stored():
        for d in os.listdir(store):
            try:
                with open(os.path.join(store, d, "summary.json")) as f:
                    s = json.load(f)
            except (OSError, ValueError):
                continue
            if s.get("device") == device_id and s.get("status") in ("complete", "interrupted"):
                return s
    s = wait_until(stored, timeout) or {}
    return {"sent": stats["samples"], "stored": s.get("samples"), "lost": s.get("lost"), "status": s.get("status"),
            "lossless": s.get("samples") == stats["samples"] and s.get("lost") == 0}


def live(n: int, seed: int, corpus: str) -> dict:
    import zenoh
    from pathmod.repair import make_settings
    from pathmod.scenes import load_scene
    from recorder.client import status, wait_for_recorder
    from services.client import RepairClient
    from services.net.zenoh_config import loopback_config
    port = free_port()
    store = tempfile.mkdtemp(prefix="pathmod-fuzz-store-")
    ep = ["-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"]
    cmd = [sys.executable, "-m", "pathmod.cli", "serve"]
    out = {}
    with zenoh.open(loopback_config(port, listen=True, mode="router")) as session:
        procs = [subprocess.Popen(cmd + ["repair", "--id", "fuzz-repair", "--workers", "1", "--no-auto-repair",
                                         "--default-time-budget", "1", "--max-time-budget", "2", *ep],
                                  cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
                 subprocess.Popen(cmd + ["recorder", "--store", store, "--no-publish", *ep],
                                  cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
        try:
            with RepairClient(session, discovery_timeout=0.5) as client:
                if not wait_until(lambda: "fuzz-repair" in client.services(refresh=True), 60):
                    raise RuntimeError("the repair service did not come up")
                if not wait_for_recorder(session, timeout=60):
                    raise RuntimeError("the recorder did not come up")
                t0 = time.perf_counter()
                found: list = []
                out["repair"] = dict(fuzz_repair(session, n, seed, found=found))
                out["repair_findings"] = [{"kind": k, "message": m, "file": save(corpus, "live-request", d)}
                                          for k, d, m in found]
                out["repair_seconds"] = time.perf_counter() - t0
                scene = load_scene("narrow")
                r = client.repair("narrow", scene.original_path(), make_settings(seed=1, time_budget=2), timeout=60)
                out["repair_after"] = {"served": r.service == "fuzz-repair", "accepted": bool(r.accepted)}
            t0 = time.perf_counter()
            out["recorder"] = dict(fuzz_recorder(session, n, seed))
            out["recorder_seconds"] = time.perf_counter() - t0
            out["recorder_after"] = real_episode(session, store)
            st = status(session)
            out["recorder_counters"] = {k: st.get(k) for k in ("received", "rejected", "bad_control", "internal_errors")}
            out["recorder_errors"] = [e for e in st.get("errors", []) if "Error" in e or "Exception" in e]
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
    return out


# --- the command ---------------------------------------------------------------------------------
def run(args) -> int:
    from benchmarks.support.fuzz_targets import targets
    quick = getattr(args, "quick", False)
    n = args.inputs or (2000 if quick else 100_000)
    names = [d for spec in (args.decoder or []) for d in spec.split(",")] or list(targets())
    unknown = set(names) - set(targets())
    if unknown:
        from pathmod.cli import CliError
        raise CliError(f"unknown decoder(s) {', '.join(sorted(unknown))} (choose from {', '.join(targets())})")
    out = args.corpus_out or tempfile.mkdtemp(prefix="pathmod-fuzz-found-")
    print(f"fuzzing {len(names)} decoders x {n} inputs (seed {args.fuzz_seed}, {args.time_limit:g} s per input, "
          f"{args.memory_mb:g} MB above start-up); failing inputs go to {out}; load {os.getloadavg()[0]:.1f}")
    print(f"{'decoder':<14}{'inputs':>9}{'ok':>8}{'rejected':>10}{'crashes':>9}{'hangs':>7}{'internal':>10}"
          f"{'inputs/s':>10}{'peak MB':>9}")
    rows = []
    for name in names:
        r = offline(name, n, args.fuzz_seed, args.time_limit, args.memory_mb, out)
        rows.append(r)
        print(f"{name:<14}{r['inputs']:>9}{r['ok']:>8}{r['rejected']:>10}{r['crashes']:>9}{r['hangs']:>7}"
              f"{r['internal']:>10}{r['per_second']:>10.0f}{r['peak_mb']:>9.0f}", flush=True)
        for f in r["findings"][:5]:
            print(f"    {f['verdict']} at input {f['index']}: {f['detail'][:150]} ({f['file']})")
    result = {"offline": rows, "seed": args.fuzz_seed, "inputs": n, "load": os.getloadavg()[0]}
    failed = sum(r["crashes"] + r["hangs"] + r["internal"] for r in rows)
    live_n = args.live if args.live is not None else (200 if quick else 20_000)
    if live_n:
        lv = live(live_n, args.fuzz_seed, out)
        result["live"] = lv
        rep, rec = lv["repair"], lv["recorder"]
        print(f"\nlive repair service: {sum(rep.values())} fuzzed requests in {lv['repair_seconds']:.0f} s: "
              + ", ".join(f"{k} {v}" for k, v in sorted(rep.items(), key=lambda kv: -kv[1])))
        print(f"  internal {rep.get('internal', 0)}, missing {rep.get('missing', 0)}; a real repair afterwards: "
              f"{'served' if lv['repair_after']['served'] else 'NOT served'}")
        for f in lv["repair_findings"][:10]:
            print(f"    {f['kind']}: {f['message'][:150]} ({f['file']})")
        print(f"live recorder: {sum(rec.values())} fuzzed payloads in {lv['recorder_seconds']:.0f} s: "
              + ", ".join(f"{k} {v}" for k, v in rec.items()))
        c, a = lv["recorder_counters"], lv["recorder_after"]
        print(f"  recorder counters {c}; a real episode afterwards: {a['stored']}/{a['sent']} samples stored, "
              f"lost {a['lost']}: {'lossless' if a['lossless'] else 'NOT lossless'}")
        for e in lv["recorder_errors"][:10]:
            print(f"    {e[:200]}")
        failed += sum(rep.get(k, 0) for k in LIVE_FAILURES)
        failed += rec.get("control missing", 0) + (c.get("internal_errors") or 0)
        failed += (not lv["repair_after"]["served"]) + (not a["lossless"])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    print(f"\n{'FAILED: ' + str(failed) + ' finding(s)' if failed else 'no findings'}")
    return 1 if failed else 0


def add_args(p) -> None:
    common_args(p)
    p.add_argument("--inputs", type=int, help="inputs per decoder (default 100000; --quick 2000)")
    p.add_argument("--decoder", action="append", metavar="NAME", help="only these decoders (repeat or comma-separate)")
    p.add_argument("--seed", "--fuzz-seed", dest="fuzz_seed", type=int, default=1,
                   help="seed of the inputs (input i is the same for a seed)")
    p.add_argument("--time-limit", type=float, default=1.0, help="seconds per input before it is a hang")
    p.add_argument("--memory-mb", type=float, default=1024, help="megabytes a decoder's process may grow by")
    p.add_argument("--live", type=int, help="payloads to the live services (default 20000; --quick 200; 0: none)")
    p.add_argument("--corpus-out", metavar="DIR", help="where failing inputs are written (default: a temp dir)")


if __name__ == "__main__" and sys.argv[1:2] == ["child"]:
    a = sys.argv[2:]
    child(a[0], int(a[1]), int(a[2]), {int(x) for x in a[3].split(",") if x}, int(a[4]), float(a[5]), float(a[6]), a[7],
          a[8])
