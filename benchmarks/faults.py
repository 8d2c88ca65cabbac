"""``pathmod bench faults``: a router restart and a 10 s partition, timed, with samples lost.

Two scenarios, each a function tests/test_faults.py runs once and asserts on, and the benchmark
runs over a few rounds (router restarts: ``--seeds``, at most 5; partitions: at most 2; ``--quick``: 1)

- **router restart** (:func:`router_restart`): a ``pathmod router`` process killed with SIGKILL
  and started again on the same port, while the recorder, a repair service and a device (each a
  zenoh client session of it, in this process) run; ``streaming`` rounds with the scripted
  device publishing at 1 kHz throughout. Measured per session: from the moment the router's port
  accepts connections again to the session's zenoh link regained (services/net/link_watch.py); and
  the episode's samples lost (the device's history covers the gap).
- **partition** (:func:`partition_episode`): a device process (``pathmod teleop``, scripted, 1
  kHz) cut off from the router for ``hold`` seconds mid-episode: a veth link set down between
  network namespaces (``netns``: a blackhole), or a userspace TCP relay that holds the bytes and
  then forwards them (``relay-resume``) or resets the connection (``relay-drop``). Measured: from
  the heal to the recorder hearing the device again, whether zenoh's lease expired (the router
  closed the device's transport), and the samples published that the episode lacks.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import statistics
import subprocess
import tempfile
import threading
import time

from benchmarks.support.faults import NetnsError, NetnsLink, TcpRelay, device_command, samples_sent, start_router
from services.net.procs import ROOT, child_env, free_port, wait_until

from benchmarks.recorder import stored_counts

from benchmarks.support import common_args

KINDS = ("netns", "relay-resume", "relay-drop")


def _wait(pred, timeout: float, what: str):
    v = wait_until(pred, timeout, 0.005)
    if not v:
        raise TimeoutError(f"timed out waiting for {what}")
    return v


def _summary(rec, store: str, device: str, timeout: float = 120.0) -> dict:
    ep = _wait(lambda: [e for e in list(rec.done.values()) if e.get("device") == device] or None, timeout,
               f"{device}'s episode to finish")[0]
    with open(os.path.join(store, ep["episode"], "summary.json")) as f:
        s = json.load(f)
    from recorder.finalize import load_episode
    seqs = load_episode(os.path.join(store, ep["episode"], "episode.rec"))["seqs"]
    # what is on disk: the episode file's sequence numbers, each once, from 0
    s["on_disk"] = len(seqs) if list(seqs) == list(range(len(seqs))) else -1
    return s


def _silent_device(proc, link, links, rec) -> str:
    """What a device not heard again after a partition was doing (a failure's message)."""
    parts = [f"router: {links.lost} links lost, {links.reconnects} regained; recorder: {dict(rec.counters)}"]
    if proc.poll() is None:
        parts.append("the device process is alive")
        if link:
            r = subprocess.run(["ip", "netns", "exec", link.ns, "ss", "-tnoi"], capture_output=True, text=True)
            parts.append(f"its sockets: {r.stdout.strip()}")
        proc.kill()
    out, err = proc.communicate(timeout=30)
    parts.append(f"device exit {proc.returncode}; stdout: {out[-1000:]!r}; stderr: {err[-3000:]!r}")
    return "\n".join(parts)


def partition_episode(store: str, kind: str = "netns", hold: float = 10.0, before: float = 2.0,
                      after: float = 4.0, resume_timeout: float = 5.0, refuse: float = 0.0) -> dict:
    """One device episode with a ``hold``-second partition ``before`` s in (see the module doc);
    ``refuse``: with ``relay-drop``, the router stays unreachable that many seconds after the
    reset (each new connection closed at once). Raises NetnsError where ``kind`` is ``netns`` and
    namespaces are not permitted."""
    import zenoh
    from services.net.link_watch import LinkWatch
    from services.net.zenoh_config import make_config
    from recorder.service import Recorder, RecorderSettings
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    link = NetnsLink() if kind == "netns" else None
    relay = None
    port = free_port()
    listen = [f"tcp/127.0.0.1:{port}"] + ([f"tcp/{link.host}:{port}"] if link else [])
    device = f"part-{kind}-{os.getpid()}-{time.monotonic_ns() % 10**6}"
    proc = None
    try:
        with zenoh.open(make_config("router", listen=listen, multicast=False)) as router:
            # the router's transports: the device's link opened again means the old one was closed
            # (the lease expired, or the relay reset it) mid-run; its close at the end is no reconnect
            links = LinkWatch(router)
            rec = Recorder(router, RecorderSettings(store, publish=False, spacing=None, live_repair=False,
                                                    resume_timeout=resume_timeout)).start()
            try:
                if link:
                    ep = f"tcp/{link.host}:{port}"
                else:
                    relay = TcpRelay(("127.0.0.1", port))
                    ep = f"tcp/127.0.0.1:{relay.port}"
                argv = device_command(ep, device, before + hold + after)
                kw = dict(stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env(), cwd=ROOT)
                proc = link.popen(argv, **kw) if link else subprocess.Popen(argv, **kw)
                _wait(lambda: rec.counters["stored"] >= before * 1000 or proc.poll() is not None, 60,
                      f"{before:g} s of samples from the device")
                if proc.poll() is not None:
                    raise RuntimeError(f"the device exited early: {proc.communicate()[1][-2000:]}")
                reconnects = links.reconnects
                (link.cut if link else relay.hold)()
                t_cut = time.monotonic()
                time.sleep(hold)  # the fault itself: nothing gets through for this long
                if link:
                    link.heal()
                elif kind == "relay-drop":
                    relay.drop(refuse)
                else:
                    relay.release()
                t_heal = time.monotonic()
                # heard again: a live sample, or (the route ended while cut off) its history fetched
                n, m = rec.counters["received"], rec.counters["stored"]
                if not wait_until(lambda: rec.counters["received"] > n or rec.counters["stored"] > m, 60, 0.005):
                    raise TimeoutError("timed out waiting for the device to be heard again: "
                                       + _silent_device(proc, link, links, rec))
                back = time.monotonic() - t_heal
                out, err = proc.communicate(timeout=before + hold + max(0.0, after) + refuse + 120)
                sent = samples_sent(out, device)
                s = _summary(rec, store, device)
                return {"kind": kind, "hold_s": t_heal - t_cut,
                        "sent": sent, "samples": s["samples"], "on_disk": s["on_disk"], "lost": s["lost"],
                        "missing": stored_counts(store, {device: sent})["lost"],
                        "recovered": s["recovered"], "status": s["status"], "back_s": back,
                        "lease_expired": links.reconnects > reconnects, "device_restarts": rec.counters["device_restarts"]}
            finally:
                if proc is not None and proc.poll() is None:
                    proc.kill()
                    proc.wait()
                rec.close()
                links.close()
    finally:
        if relay:
            relay.close()
        if link:
            link.close()


def _reconnect_times(counters: dict, base: dict, t_up: float, timeout: float = 60.0) -> dict:
    """Seconds from ``t_up`` until each counter passes its ``base`` value (polled every 5 ms)."""
    back: dict = {}
    end = t_up + timeout
    while len(back) < len(counters):
        now = time.monotonic()
        if now > end:
            raise TimeoutError(f"no reconnect within {timeout:g} s: {sorted(set(counters) - set(back))}")
        for k, f in counters.items():
            if k not in back and f() > base[k]:
                back[k] = now - t_up
        time.sleep(0.005)
    return back


def router_restart(store: str, rounds: int = 1, streaming: bool = True, down: float = 0.5) -> dict:
    """The router killed and restarted ``rounds`` times while the recorder, a repair service and
    (``streaming``) a 1 kHz device run; per round the seconds from the router listening again to
    each session's link regained; with a device, its episode's summary."""
    import zenoh
    from services.net.link_watch import LinkWatch
    from services.repair_service import RepairService, RepairServiceSettings
    from services.net.zenoh_config import make_config
    from pathmod.scenes import load_scene
    from recorder.devices import make_device
    from recorder.service import Recorder, RecorderSettings
    from recorder.teleop import DeviceChannel, run_loop
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router, _ = start_router([ep])
    conf = make_config("client", connect=[ep], multicast=False)
    out = {"rounds": [], "streaming": streaming}
    try:
        with zenoh.open(conf) as srv, zenoh.open(conf) as rep, zenoh.open(conf) as dev:
            svc = RepairService(RepairServiceSettings(workers=1, log=lambda s: None), rep).start()
            rec = Recorder(srv, RecorderSettings(store, publish=False, spacing=None, live_repair=False,
                                                 resume_timeout=15.0)).start()
            dev_links = LinkWatch(dev)
            t = ch = None
            try:
                from services.net.keys import Keys
                _wait(lambda: list(dev.liveliness().get(Keys().alive("main", "recorder"), timeout=1.0)), 60,
                      "the recorder's token")
                counters = {"repair": lambda: svc.status().reconnects, "recorder": lambda: rec.status()["reconnects"],
                            "device": lambda: dev_links.reconnects}
                if streaming:
                    d = make_device("scripted", load_scene("walls"), seed=2, duration=3.0 + rounds * 4.0).open()
                    ch = DeviceChannel(dev, d, f"restart-{os.getpid()}", feedback=False)
                    t = threading.Thread(target=run_loop, args=([ch], d.rate_hz, None, 3.0), daemon=True)
                    t.start()
                    _wait(lambda: rec.counters["stored"] >= 500, 60, "samples from the device")
                for _ in range(rounds):
                    base = {k: f() for k, f in counters.items()}
                    router.send_signal(signal.SIGKILL)
                    router.wait()
                    time.sleep(down)  # the router is gone this long (plus its start-up)
                    router, t_up = start_router([ep])
                    out["rounds"].append(_reconnect_times(counters, base, t_up))
                    if streaming:
                        time.sleep(1.0)  # the device streams on between restarts
                if streaming:
                    t.join(120)
                    ch.close()
                    s = _summary(rec, store, ch.id)
                    out.update(sent=ch.seq, samples=s["samples"], on_disk=s["on_disk"], lost=s["lost"],
                               missing=stored_counts(store, {ch.id: ch.seq})["lost"],
                               recovered=s["recovered"], status=s["status"])
            finally:
                if ch is not None and t is not None and t.is_alive():
                    t.join(30)
                rec.close()
                svc.close()
                dev_links.close()
    finally:
        router.kill()
        router.wait()
    return out


# --- the benchmark ---------------------------------------------------------------------------
def _p(xs, f):
    return f"{f(xs):.2f}" if xs else "-"


def add_args(p) -> None:
    common_args(p, seeds=5, seconds="how long the partition lasts (default 10)")  # seeds: rounds (at most 5)


def run(args) -> int:
    quick = getattr(args, "quick", False)
    rounds = 1 if quick else max(1, min(getattr(args, "seeds", 3) or 3, 5))
    hold = float(getattr(args, "seconds", None) or 10.0)
    tmp = tempfile.mkdtemp(prefix="pathmod-faults-")
    load0 = os.getloadavg()
    rows = []
    try:
        for streaming in (False, True):
            r = router_restart(os.path.join(tmp, f"restart-{streaming}"), rounds, streaming)
            for who in ("repair", "recorder", "device"):
                xs = [b[who] for b in r["rounds"]]
                rows.append((f"router restart{', device at 1 kHz' if streaming else ', idle'}: {who}", len(xs),
                             _p(xs, statistics.median), _p(xs, max),
                             # sent and in no episode file (the recorder's declared-lost numbers among them)
                             f"{r['missing']}" if streaming and who == "device" else "-", "-"))
        # each kind for `hold` s (zenoh's lease, 10 s, may expire), and one within the lease
        for kind, h in [(k, hold) for k in KINDS] + [("netns", 4.0)]:
            res = []
            label = f"partition {h:g} s, {kind}"
            for i in range(1 if quick else min(rounds, 2)):  # 20 s each: the benchmark stays short
                try:
                    res.append(partition_episode(os.path.join(tmp, f"{kind}-{h}-{i}"), kind, h))
                except NetnsError as e:
                    rows.append((label, 0, "-", "-", "-", f"skipped: {e}"))
                    break
            if res:
                xs = [r["back_s"] for r in res]
                rows.append((label, len(res), _p(xs, statistics.median), _p(xs, max),
                             str(sum(r["missing"] for r in res)),
                             f"{sum(r['lease_expired'] for r in res)}/{len(res)} lease expired; "
                             f"{sum(r['recovered'] for r in res)} from history; "
                             f"{sum(r['status'] == 'complete' for r in res)}/{len(res)} complete"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load1 = os.getloadavg()
    lines = [f"Faults: {os.cpu_count()} cores, load average {load0[0]:.2f} before, {load1[0]:.2f} after",
             "reconnect s: from the router listening again (restart) or the link healed (partition) to the "
             "session's link regained / the recorder hearing the device",
             f"{'fault':<46}{'rounds':>7}{'p50 s':>8}{'max s':>8}{'lost':>6}  notes"]
    lines += [f"{a:<46}{b:>7}{c:>8}{d:>8}{e:>6}  {f}" for a, b, c, d, e, f in rows]
    lines.append("targets (issue #12): reconnect within 5 s of a router restart; 0 samples lost after a restart "
                 "and after a 10 s partition")
    print("\n".join(lines))
    if getattr(args, "json", None):
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "load_before": load0, "load_after": load1}, f, indent=1)
    ok = all(r[4] in ("-", "0") for r in rows) and all(r[3] == "-" or float(r[3]) < 5.0 for r in rows[:6])
    return 0 if ok else 1
