"""``pathmod bench faults``: a router restart, a 10 s partition, floods and a full disk, timed.

(About 770 lines: one scenario function per fault, each shared with tests/test_faults.py, and
the table that runs them; splitting them would split what a test and its benchmark share.)

The scenarios, each a function tests/test_faults.py runs once and asserts on, and the benchmark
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
- **what an operator gets under load** (issue 23): a scripted operator's 3 s episode alone (the
  median of three runs), then while another session, in a process of its own
  (benchmarks/support/flood_proc.py), holds 1,000 started episodes open (:func:`flood_episodes`), sends 200
  short episodes during its last 0.3 s (:func:`finisher_backlog`), sends 400 history queries to
  its device (:func:`history_load`), or holds 1,000 open in a recorder child limited to 256
  descriptors (:func:`descriptor_flood`), and with the store's tmpfs full from 0.5 s before its
  stop for 10 s (:func:`disk_full_at_end`): seconds from its stop to the episode finalised,
  samples not stored, ``repair_ready_ms``, each against the issue's targets (:func:`done_when`).
  Under the four floods the recorder is a ``pathmod serve recorder`` child behind a ``pathmod
  router`` process, as deployed (the operator's device is a thread of this process);
  and a repair request on a one-worker service while another identity has 16 requests out that
  each take their whole budget (:func:`repair_monopoly`).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time

from benchmarks.support.faults import (NetnsError, NetnsLink, TcpRelay, device_command, fill_to_the_last_byte,
                                       samples_sent, start_router)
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


# --- floods and a full disk (issue 23): what a legitimate operator gets meanwhile ---------------
# Each flood runs in a process of its own (benchmarks/support/flood_proc.py) with its own zenoh
# session, and the recorder in a `pathmod serve recorder` child behind a `pathmod router`
# process, as deployed: an attacker is another process (another machine), and in this process
# the flood's sending shared one GIL with the recorder and the operator's device. What is left
# here is the operator's device (a teleop thread, as `pathmod teleop` runs it) and the polling of
# the store. (The full-disk row keeps an in-process recorder: it reads the recorder's memory.)
ALONES = 3  # alone runs per row; the row's "alone" is their median (one noisy run once decided it)


class _InProcess:
    """The operator's episode as an in-process recorder sees it (``rec.done``)."""

    def __init__(self, rec):
        self.rec = rec
        self.live_repair = rec.s.live_repair

    def finalised(self, device: str):
        return next((e for e in list(self.rec.done.values()) if e.get("device") == device), None)

    def repaired(self, ep: dict):
        e = self.rec.done.get(ep["episode"], ep)
        return e if "repair_ready_ms" in e or "live_error" in e else None


class _Store:
    """The operator's episode as the store's ``summary.json`` files say (a recorder child). Its
    folder is found once, then only its summary is read: listing a store of 1,000 flood
    episodes every 5 ms took this process 0.12 of a core (0.6 ms a poll) just when the worker
    repaired the operator's tail (a summary is written once finalised, not while recording)."""
    live_repair = True

    def __init__(self, store: str):
        self.store = store
        self._dirs: dict = {}  # device -> its episode's folder

    def _read(self, device: str):
        d = self._dirs.get(device)
        if d is None:
            d = next((e for e in os.listdir(self.store) if e.startswith(device + "-")), None)
            if d is None:
                return None
            self._dirs[device] = d
        try:
            with open(os.path.join(self.store, d, "summary.json")) as f:
                return json.load(f)
        except (OSError, ValueError):  # not written yet, or being replaced
            return None

    def finalised(self, device: str):
        s = self._read(device)
        return s if s and s.get("status") in ("complete", "interrupted") else None

    def repaired(self, ep: dict):
        s = self.finalised(ep["device"])
        return s if s and ("repair_ready_ms" in s or "live_error" in s) else None


def _operator(watch, session, device_id: str, seconds: float, during=None) -> dict:
    """A scripted operator (walls, 1 kHz, no feedback) on ``session``; ``during(t0)`` runs in this
    thread while it records (a fault). Its episode: samples stored of those sent, lost, status,
    seconds from its stop to the episode finalised (polled every 5 ms) and ``repair_ready_ms``."""
    from pathmod.scenes import load_scene
    from recorder.devices import make_device
    from recorder.teleop import teleop
    if not isinstance(watch, (_InProcess, _Store)):
        watch = _InProcess(watch)
    box: dict = {}
    t = threading.Thread(target=lambda: box.update(teleop(session, make_device(
        "scripted", load_scene("walls"), seed=1, duration=seconds), device_id, linger=0.5, feedback=False)),
        daemon=True)
    t0 = time.monotonic()
    t.start()
    if during is not None:
        during(t0)
    ep = _wait(lambda: watch.finalised(device_id), 300 + seconds, f"{device_id}'s episode")
    t_done = time.time()
    t.join(120)
    if watch.live_repair:
        ep = _wait(lambda: watch.repaired(ep), 60, f"{device_id}'s live repair")
    t_stop = ep["t_start_wall_ns"] / 1e9 + ep["duration_s"]
    return {"sent": box.get("samples", 0), "samples": ep["samples"], "lost": ep["lost"], "status": ep["status"],
            "late_ticks": box.get("late_ticks"),
            "finalised_s": t_done - t_stop, "repair_ready_ms": ep.get("repair_ready_ms"),
            "phases_ms": (ep.get("live_repair") or {}).get("phases_ms"),
            "finish_cpu_ms": (ep.get("live_repair") or {}).get("finish_cpu_ms")}


def _recorder_net(store: str, **settings):
    """A router session with a recorder on it, and two client sessions (the operator's, another's)."""
    import contextlib

    import zenoh
    from services.net.keys import Keys
    from services.net.zenoh_config import make_config
    from recorder.service import Recorder, RecorderSettings

    @contextlib.contextmanager
    def net():
        port = free_port()
        ep = f"tcp/127.0.0.1:{port}"
        with zenoh.open(make_config("router", listen=[ep])) as router, \
                zenoh.open(make_config("client", connect=[ep])) as dev, \
                zenoh.open(make_config("client", connect=[ep])) as other:
            rec = Recorder(router, RecorderSettings(store, publish=False, **settings)).start()
            try:
                _wait(lambda: list(dev.liveliness().get(Keys().alive("main", "recorder"), timeout=1.0)), 60,
                      "the recorder's token")
                yield rec, dev, other
            finally:
                rec.close()
    return net()


class _Deployed:
    """A ``pathmod router`` process, a ``pathmod serve recorder`` child of it (``nofile``: its
    RLIMIT_NOFILE) storing in ``store``, and the operator's client session (``dev``) here."""

    def __init__(self, store: str, nofile: int | None = None):
        import zenoh
        from services.net.keys import Keys
        from services.net.zenoh_config import make_config
        self.store, self.nofile = store, nofile
        os.makedirs(store, exist_ok=True)
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.router, _ = start_router([self.ep])
        self.child = None
        try:
            self.dev = zenoh.open(make_config("client", connect=[self.ep]))
            self.child = subprocess.Popen([sys.executable, "-m", "pathmod.cli", "serve", "recorder", "--store", store,
                                           "--no-publish", "-e", self.ep], stdout=subprocess.DEVNULL,
                                          stderr=subprocess.PIPE, text=True, env=child_env(), cwd=ROOT,
                                          preexec_fn=self._limit if nofile else None)
            _wait(lambda: list(self.dev.liveliness().get(Keys().alive("main", "recorder"), timeout=1.0)), 120,
                  "the recorder's token")
        except BaseException:
            self.close()
            raise
        self.watch = _Store(store)
        self.err = ""

    def _limit(self):
        import resource
        resource.setrlimit(resource.RLIMIT_NOFILE, (self.nofile, self.nofile))

    def status(self):
        from services.net import capture as messages
        from services.net.keys import Keys
        for r in self.dev.get(Keys().recorder("main", "status"), timeout=5.0):
            if r.ok is not None:
                return messages.unpack(r.ok.payload.to_bytes(), "status", messages.MAX_PATH_BYTES)
        return None

    def operator(self, device_id: str, seconds: float, during=None) -> dict:
        return _operator(self.watch, self.dev, device_id, seconds, during)

    def alone(self, tag: str, seconds: float, n: int = ALONES) -> dict:
        """A warm-up episode (the live worker's first loads its scene), then ``n`` alone; the
        median run by ``repair_ready_ms`` (``runs``: all ``n``)."""
        self.operator(f"warm-{tag}-{os.getpid()}", 0.5)
        runs = [self.operator(f"{tag}-alone{i}-{os.getpid()}", seconds) for i in range(n)]
        by = sorted(runs, key=lambda r: r["repair_ready_ms"] or 0.0)
        return {**by[(len(by) - 1) // 2], "repair_ready_ms": statistics.median(r["repair_ready_ms"] or 0.0 for r in runs),
                "runs": runs}

    def flood(self, kind: str, **args):
        from benchmarks.support.flood_proc import Flood
        return Flood(self.ep, kind, **args)

    def close(self) -> None:
        if self.child is not None:
            self.child.send_signal(signal.SIGINT)
            try:
                _, self.err = self.child.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                self.child.kill()
                _, self.err = self.child.communicate()
        if getattr(self, "dev", None) is not None:
            self.dev.close()
        self.router.kill()
        self.router.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _open_episodes(st: dict | None) -> int:
    return sum(1 for e in (st or {}).get("episodes_active", []) if e.get("status") == "recording")


def _held_flood(net: _Deployed, n: int, prefix: str) -> dict:
    """``n`` started episodes from a flood process, each under a fresh attachment, held open;
    the recorder's status once it has received them all (and what it holds)."""
    base = (net.status() or {}).get("received", 0)
    fl = net.flood("start", n=n, prefix=f"{prefix}-{os.getpid()}")
    try:
        fl.go()
        fl.wait_sent()
        _wait(lambda: (net.status() or {}).get("received", 0) >= base + n, 120, "the flood")
        wait_until(lambda: _open_episodes(net.status()) >= n, 10, 0.05)  # the last few may still be being handled
        fl.end()
    finally:
        fl.close()
    return net.status()


def flood_episodes(store: str, n: int = 1000, seconds: float = 3.0, alones: int = ALONES) -> dict:
    """An operator's episode alone (the median of ``alones``), then with ``n`` started episodes
    from another process's session (each under a fresh attachment, as the flood of issue 23)
    held open in the recorder."""
    with _Deployed(store) as net:
        idle = net.alone("idle", seconds, alones)
        held = _open_episodes(_held_flood(net, n, "flood"))
        flooded = net.operator(f"flooded-{os.getpid()}", seconds)
    return {"idle": idle, "flood": flooded, "held": held}


def finisher_backlog(store: str, n: int = 200, seconds: float = 3.0, alones: int = ALONES) -> dict:
    """An operator's episode alone (the median of ``alones``), then one during whose last 0.3 s
    another process's device sends ``n`` short episodes (a start and a stop each) for the
    finisher to finalise (issue 23: behind one FIFO finisher another operator's episode was
    finalised 19 min after its stop); ``done_before``: how many of those were finalised when
    the last was sent."""
    d = f"backlog-{os.getpid()}"

    def finalised():  # the backlog's episodes with a summary (written once finalised), cheaply:
        # this runs at the operator's stop, beside the worker's repair of its tail
        return sum(os.path.exists(os.path.join(store, e, "summary.json")) for e in os.listdir(store)
                   if e.startswith(d + "-"))
    with _Deployed(store) as net:
        idle = net.alone("backlog", seconds, alones)
        marks: dict = {}
        fl = net.flood("backlog", n=n, device=d)
        try:
            def backlog(t0):  # sent just before the operator's stop: its episode queues behind them
                time.sleep(max(0.0, t0 + seconds - 0.3 - time.monotonic()))
                fl.go()
                fl.wait_sent()
                marks["done_at_stop"] = finalised()
            backlogged = net.operator(f"behind-{os.getpid()}", seconds, during=backlog)
            fl.end()
        finally:
            fl.close()
        ok = _wait(lambda: finalised() >= n or None, 300, "the backlog finalised")
    return {"idle": idle, "backlog": backlogged, "n": n, "done_before": marks["done_at_stop"], "backlog_done": bool(ok)}


def history_load(store: str, queries: int = 400, seconds: float = 3.0, alones: int = ALONES) -> dict:
    """An operator's episode alone (the median of ``alones``), then one while another process's
    session sends ``queries`` history queries for its whole history to its device, spread over
    its first 2 s (at most 60% of it; issue 23: 400 made a device send 2.07 GB in 20 s, its late
    ticks 8 -> 260), through a ``pathmod router`` (its per-link query limit applies). Returns
    both episodes (``late_ticks``: the device's loop), the history bytes and replies the querier
    got, and how many were ``busy`` (the device's own rate limit)."""
    d = f"hq-{os.getpid()}"
    spread = min(2.0, 0.6 * seconds)
    with _Deployed(store) as net:
        idle = net.alone("hq", seconds, alones)
        fl = net.flood("history", queries=queries, device=d, spread=spread)
        try:
            def load(t0):
                time.sleep(max(0.0, t0 + 0.2 - time.monotonic()))
                fl.go()
            loaded = net.operator(d, seconds, during=load)
            got = fl.end()
        finally:
            fl.close()
    return {"idle": idle, "load": loaded, **got}


def descriptor_flood(store: str, n: int = 1000, nofile: int = 256, seconds: float = 3.0,
                     alones: int = ALONES) -> dict:
    """A ``pathmod serve recorder`` child whose RLIMIT_NOFILE is ``nofile``: an operator's
    episode alone (the median of ``alones``), then ``n`` started episodes from another process's
    session (each under a fresh attachment: n streams, n open episodes), then an operator's
    episode (issue 23: at ~993 of 1,000 the recorder hit EMFILE, zenoh panicked and status
    stopped answering; a real episode was not stored). Returns whether the child answered
    status after the flood and after the operator, its counters, and the operator's episodes
    (polled from the store's summaries)."""
    with _Deployed(store, nofile) as net:
        idle = net.alone("nofile", seconds, alones)
        after_flood = _held_flood(net, n, "nofile")
        fds = len(os.listdir(f"/proc/{net.child.pid}/fd"))
        op = net.operator(f"nofile-op-{os.getpid()}", seconds)
        after = net.status()
    return {"n": n, "nofile": nofile, "answered_after_flood": after_flood is not None, "answered_after": after is not None,
            "open_episodes": _open_episodes(after_flood), "descriptors": fds,
            "too_many_files": (after or {}).get("too_many_files"),
            "internal_errors": (after or {}).get("internal_errors"), "panicked": "panicked" in net.err,
            "idle": idle, "op": op, "exit": net.child.returncode}


def disk_full_at_end(base: str, seconds: float = 3.0, full_for: float = 10.0) -> dict:
    """The store on a 6 MB tmpfs, filled to the last byte 0.5 s before the operator's stop and
    freed ``full_for`` s later (issue 23's target: 0 lost); ``held``: samples the recorder held in
    memory meanwhile. Raises OSError where a tmpfs cannot be mounted."""
    disk = os.path.join(base, "disk")
    os.makedirs(disk, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", disk], capture_output=True, text=True)
    if r.returncode:
        raise OSError(f"cannot mount a tmpfs: {r.stderr.strip() or r.returncode}")
    filler = os.path.join(disk, "filler")
    marks: dict = {}

    def fault(t0):
        time.sleep(max(0.0, t0 + seconds - 0.5 - time.monotonic()))
        fill_to_the_last_byte(filler)
        time.sleep(full_for)
        marks["held"] = rec.status()["store"].get("held_samples", 0)
        os.unlink(filler)
    try:
        with _recorder_net(os.path.join(disk, "store"), live_repair=False) as (rec, dev, _):
            out = _operator(rec, dev, f"full-{os.getpid()}", seconds, during=fault)
            out.update(marks, disk_full=rec.counters["disk_full"], internal=rec.counters["internal_errors"])
    finally:
        subprocess.run(["umount", "-l", disk], capture_output=True)
    return out


def _memory_mb(pid) -> tuple | None:
    """(resident, proportional) megabytes of process ``pid``: RSS counts the pages it shares
    with the fork server and the other workers in full, PSS its share of them."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            kb = dict(line.split()[:2] for line in f if line.startswith(("Rss:", "Pss:")))
        return int(kb["Rss:"]) / 1024, int(kb["Pss:"]) / 1024
    except (OSError, KeyError, ValueError, TypeError):
        return None


def repair_monopoly(n: int = 16, budget: float = 2.0, asks: int = 3) -> dict:
    """One worker (and the service's default spare); identity ``flood`` sends ``n`` requests at
    once that each take their whole ``budget`` (benchmarks/support/budget_strategy.py), then
    ``victim`` ``asks`` ordinary repairs one after another. Returns the victim's seconds to each
    answer alone and under the flood (and their medians), the flood's ``over_quota`` replies,
    what the flood's repairs got (their own seconds, not counting the seconds paused for the
    victim) and the processes' memory (before the fair queue the victim waited behind all ``n``;
    before the spare, behind the one running)."""
    import zenoh
    from pathmod.scenes import load_scene
    from services.client import RepairClient, RequestTimeout
    from services.net.zenoh_config import loopback_config
    from services.repair_service import RepairService, RepairServiceSettings
    port = free_port()
    path = load_scene("narrow").original_path()
    cfg = RepairServiceSettings(service_id="bench-monopoly", workers=1, plugins=("benchmarks.support.budget_strategy",),
                                log=lambda m: None)
    with zenoh.open(loopback_config(port, listen=True)) as ss, zenoh.open(loopback_config(port)) as cs:
        with RepairService(cfg, ss) as svc, RepairClient(cs, identity="flood") as flood, \
                RepairClient(cs, identity="victim") as victim:
            _wait(lambda: victim.services(refresh=True) == ["bench-monopoly"], 60, "the service")

            def ask():
                t = time.monotonic()
                victim.repair("narrow", path, timeout=n * budget + 120, seed=1, time_budget=5)
                return time.monotonic() - t
            ask()  # the worker loads the scene
            # and the spare then loads it too (it readies itself with the workers' scenes while idle)
            _wait(lambda: all("narrow" in h.scenes for h in svc._spares.handles), 60, "the spare")
            alone = [ask() for _ in range(asks)]
            mem = {"worker": _memory_mb(svc._handles[0].proc.pid),
                   "spare": _memory_mb(svc._spares.handles[0].proc.pid) if svc._spares.handles else None}
            served = []

            def one(i):
                try:
                    r = flood.repair("narrow", path, {"methods": ["bench-use-budget"], "postprocess": []},
                                     timeout=n * budget + 60, seed=i, time_budget=budget)
                    served.append((r.timings.get("repair", 0.0), r.timings.get("paused", 0.0)))
                except RequestTimeout:
                    pass
            threads = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(n)]
            for t in threads:
                t.start()
            _wait(lambda: svc.busy_workers == 1 and svc._queue.qsize() >= 1, 60, "the flood")
            under = [ask() for _ in range(asks)]
            quota = svc.rejected_quota
            for t in threads:
                t.join(n * budget + 120)
            preempted = svc._spares.preempted
    return {"alone_s": statistics.median(alone), "flooded_s": statistics.median(under), "alone": alone,
            "flooded": under, "over_quota": quota, "flood_served": len(served), "n": n, "budget": budget,
            "flood_repair_s": sorted(r for r, _ in served), "paused_s": sum(p for _, p in served),
            "preempted": preempted, "memory_mb": mem}


def _monopoly_rows(m: dict) -> list:
    """The alone and flooded rows of :func:`repair_monopoly`; the 2x target on the medians."""
    x = m["flooded_s"] / m["alone_s"] if m["alone_s"] else float("nan")
    rs = m["flood_repair_s"]
    ran = f"{rs[0]:.2f}-{rs[-1]:.2f} s" if rs else "-"
    mem = "; ".join(f"{k} {v[0]:.0f} MB resident, {v[1]:.0f} MB proportional" for k, v in m["memory_mb"].items() if v)
    return [("repair request alone (1 worker)", len(m["alone"]), f"{m['alone_s']:.2f}", f"{max(m['alone']):.2f}", "-",
             mem or "-"),
            (f"repair request, another identity sends {m['n']} x {m['budget']:g} s", len(m["flooded"]),
             f"{m['flooded_s']:.2f}", f"{max(m['flooded']):.2f}", "-",
             f"p50 {x:.1f}x alone's (2x: {'met' if x <= 2 else 'NOT met'}); the flood's running request was paused "
             f"{m['preempted']} time(s), {m['paused_s']:.2f} s in all, not charged: its repairs ran {ran} of their "
             f"{m['budget']:g} s budgets; {m['over_quota']} over_quota replies to the flood; "
             f"{m['flood_served']}/{m['n']} of it served in the end")]


# --- the benchmark ---------------------------------------------------------------------------
def _p(xs, f):
    return f"{f(xs):.2f}" if xs else "-"


def done_when(r: dict, idle: dict | None) -> tuple[str, bool]:
    """Issue 23's "Done when" for one operator episode under a flood: at least 99% of its samples
    stored, finalised within 2 s of its stop, ``repair_ready_ms`` within 2x of ``idle``'s (the
    same operator alone); the line that says so, and whether all held."""
    frac = r["samples"] / r["sent"] if r["sent"] else 0.0
    ok_s, ok_f = frac >= 0.99, r["finalised_s"] <= 2.0
    parts = [f"{100 * frac:.1f}% stored ({'met' if ok_s else 'NOT met'})",
             f"finalised {r['finalised_s']:.2f} s after stop ({'met' if ok_f else 'NOT met'})"]
    ok_r = True
    if idle is not None:
        a, b = r.get("repair_ready_ms"), idle.get("repair_ready_ms")
        ok_r = bool(a and b and a <= 2 * b)
        parts.append(f"repair_ready_ms {a or 0:.0f} = {a / b if a and b else float('nan'):.1f}x alone's {b or 0:.0f} "
                     f"({'met' if ok_r else 'NOT met'})")
    return "; ".join(parts), ok_s and ok_f and ok_r


def _alone_note(idle: dict) -> str:
    """What a row's "alone" is: the median of its alone runs, in the same recorder."""
    runs = idle.get("runs") or [idle]
    ms = ", ".join(f"{x['repair_ready_ms'] or 0:.0f}" for x in runs)
    return f"alone: median of {len(runs)} runs in the same recorder before the flood ({ms} ms)"


def _finish_note(r: dict, idle: dict) -> str:
    """The live worker's finish() of the operator's tail, wall and CPU, flooded and alone: the
    wall time it did not spend on a core is the machine's (recorder.service.live)."""
    def one(x):
        w, c = (x.get("phases_ms") or {}).get("finish"), x.get("finish_cpu_ms")
        return f"{w:.0f} ms ({c:.0f} CPU)" if w is not None and c is not None else None
    a, b = one(r), one(idle)
    return f"finish() {a}, alone {b}" if a and b else ""


def _op_row(label: str, r: dict, idle: dict | None, note: str) -> tuple:
    line, _ = done_when(r, idle)
    rr = f"; repair_ready_ms {r['repair_ready_ms'] or 0:.0f}" if idle is None else ""
    if idle is not None:
        note = "; ".join(x for x in (note, _alone_note(idle), _finish_note(r, idle)) if x)
    return (label, 1, f"{r['finalised_s']:.2f}", f"{r['finalised_s']:.2f}", str(r["sent"] - r["samples"]),
            f"{r['samples']}/{r['sent']} stored, {r['status']}{rr}; {line}" + (f"; {note}" if note else ""))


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
        # what a legitimate operator's 3 s episode gets under each (issue 23): seconds from its stop
        # to its episode finalised, samples sent and not stored, and the three targets
        n = 200 if quick else 1000
        f = flood_episodes(os.path.join(tmp, "flood"), n)
        rows.append(_op_row("operator alone", f["idle"], None, _alone_note(f["idle"])))
        rows.append(_op_row(f"operator, {n} started episodes held", f["flood"], f["idle"], f"{f['held']} episodes open"))
        b = finisher_backlog(os.path.join(tmp, "backlog"), 50 if quick else 200)
        rows.append(_op_row(f"operator, {b['n']} short episodes of another", b["backlog"], b["idle"],
                            f"{b['done_before']}/{b['n']} of the backlog finalised when its last was sent"))
        h = history_load(os.path.join(tmp, "history"), 100 if quick else 400)
        rows.append(_op_row(f"operator, {h['asked']} history queries to it", h["load"], h["idle"],
                            f"device late ticks {h['load']['late_ticks']} (alone {h['idle']['late_ticks']}); "
                            f"it sent {h['bytes'] / 1e6:.1f} MB in {h['replies']} replies, {h['busy']} of them 'busy'; "
                            f"{h['with_data']} queries got samples, {h['asked'] - h.get('answered', 0)} no reply "
                            f"(pathmod router: 50 a second per link)"))
        try:
            x = descriptor_flood(os.path.join(tmp, "nofile"), 300 if quick else 1000)
            rows.append(_op_row(f"operator, {x['n']} episodes open, RLIMIT_NOFILE {x['nofile']}", x["op"], x["idle"],
                                f"recorder answered status after the flood: {x['answered_after_flood']}, after the "
                                f"operator: {x['answered_after']}; {x['open_episodes']} open on {x['descriptors']} "
                                f"descriptors; {x['too_many_files']} EMFILE, {x['internal_errors']} internal errors"
                                + ("; zenoh PANICKED" if x["panicked"] else "")))
        except OSError as e:  # RLIMIT_NOFILE not settable, no /proc
            rows.append((f"operator, descriptor exhaustion", 0, "-", "-", "-", f"skipped: {e}"))
        rows += _monopoly_rows(repair_monopoly(8 if quick else 16))
        label = "operator, disk full 10 s from 0.5 s before stop"
        try:
            r = disk_full_at_end(os.path.join(tmp, "disk"))
            lost = r["sent"] - r["samples"]
            rows.append((label, 1, f"{r['finalised_s']:.2f}", f"{r['finalised_s']:.2f}", str(lost),
                         f"{r['samples']}/{r['sent']} stored, {r['status']} (0 lost: {'met' if lost == 0 else 'NOT met'}); "
                         f"finalised {r['finalised_s'] - 9.5:.2f} s after the space returned; {r['held']} samples "
                         f"held in memory; {r['internal']} internal errors"))
        except OSError as e:
            rows.append((label, 0, "-", "-", "-", f"skipped: {e}"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load1 = os.getloadavg()
    lines = [f"Faults: {os.cpu_count()} cores, load average {load0[0]:.2f} before, {load1[0]:.2f} after",
             "reconnect s: from the router listening again (restart) or the link healed (partition) to the "
             "session's link regained / the recorder hearing the device",
             f"{'fault':<46}{'rounds':>7}{'p50 s':>8}{'max s':>8}{'lost':>6}  notes"]
    lines += [f"{a:<46}{b:>7}{c:>8}{d:>8}{e:>6}  {f}" for a, b, c, d, e, f in rows]
    lines.append("targets (issue #12): reconnect within 5 s of a router restart; 0 samples lost after a restart "
                 "and after a 10 s partition; (issue 23) under a flood >= 99% of the operator's samples stored, its "
                 "episode finalised within 2 s of its stop and repair_ready_ms within 2x alone; 0 lost to a disk "
                 "full 10 s")
    print("\n".join(lines))
    if getattr(args, "json", None):
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "load_before": load0, "load_after": load1}, f, indent=1)
    ok = (all(r[4] in ("-", "0") for r in rows) and all(r[3] == "-" or float(r[3]) < 5.0 for r in rows[:6])
          and not any("NOT met" in r[5] for r in rows))
    return 0 if ok else 1
