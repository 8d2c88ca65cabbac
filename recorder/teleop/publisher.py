"""The teleop publisher: devices -> samples on ``<prefix>/teleop/<device>/state``.

Per device it declares a liveliness token (``<prefix>/alive/teleop/<device>``), publishes its
info (``.../info``, also a queryable), the episode events (``.../events``, for observers; the authoritative copy
rides in the sequenced samples) and keeps a history of its last samples behind a queryable
(``.../history?from=A;to=B``): a recorder that missed sequence numbers fetches them there, which
is how a brief link loss or a recorder restart loses nothing. Samples are put with congestion
control BLOCK (zenoh's default DROP silently drops under load).

Several devices can share one process and one loop (the benchmark runs eight this way): each
tick reads every device once and publishes its sample.

Collision feedback (on by default, ``feedback=False`` turns it off): each sample goes through the
scene's :class:`pathmod.feedback.Feedback` in this loop (a haptic loop cannot wait for the
network), the device feels the result (``Device.feel``: the scripted operator's hand is pushed
back, the keyboard shows contact, the SpaceMouse moves from the proxy), the proxy rides in the
sample beside the raw configuration, and the whole result is published on ``.../feedback``
for viewers and remote devices (congestion control DROP: a viewer must never slow the loop).
"""

from __future__ import annotations

import bisect
import collections
import os
import threading
import time

from services.net.keys import DEFAULT_PREFIX, Keys, check_id
from services.net.protocol import ErrorReply, encode

from services.net import capture as messages
from .tick_encoding import TickEncoder

HISTORY_BATCH = 500  # samples per history reply
#: history queries a device answers per second (a burst of twice that); beyond it the reply is
#: ``busy``: a recorder asks a few per gap, a viewer's flood is cut here (and at the router:
#: services/zenoh_config.HISTORY_QUERIES_HZ per link)
HISTORY_QUERIES_PER_S = 20.0
#: samples one history query returns at most (30 s at 1 kHz); a recorder asks again for the rest
MAX_HISTORY_QUERY = 30_000


def _seq_of(item) -> int:
    return item[0]


class TokenBucket:
    """``take()`` is True at most ``rate`` times a second on average, ``burst`` at once."""

    def __init__(self, rate: float, burst: float):
        self.rate, self.burst, self.tokens, self.t = rate, burst, burst, time.monotonic()
        self._lock = threading.Lock()

    def take(self) -> bool:
        with self._lock:
            now = time.monotonic()
            self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
            self.t = now
            if self.tokens >= 1.0:
                self.tokens -= 1.0
                return True
            return False


class DeviceChannel:
    """One device's publisher, token, history and queryables on a session. ``_send`` and
    ``_announce`` are the two places a sample and the opening info reach the wire: the tests'
    lossy channel overrides them (tests/_lossy.py)."""

    def __init__(self, session, device, device_id: str, prefix: str = DEFAULT_PREFIX,
                 history_seconds: float = 60.0, feedback: bool = True):
        import zenoh
        self.device, self.id, self.prefix = device, check_id(device_id, "device id"), prefix
        self.session = session
        self.feedback = None
        if feedback:
            from pathmod.feedback import Feedback
            self.feedback = Feedback(device.scene)
        self.run = time.time_ns()  # identifies this publisher's sequence (a restart begins a new one)
        # rides as the zenoh attachment of everything this device sends: the recorder binds the
        # stream to it and ignores messages for this device id without it (docs/security.md)
        self.token = os.urandom(16)
        self.seq = 0
        self.info = messages.device_info(device_id, device.scene.ref, device.scene.space.describe(),
                                         device.rate_hz, device.kind, device.operator,
                                         **{k: v for k, v in device.info().items() if k not in ("kind", "rate_hz", "operator")},
                                         run=self.run, pid=os.getpid(), feedback=self.feedback is not None)
        # the sample's and the feedback's msgpack layout, made once (recorder/teleop/tick_encoding.py)
        self._encoder = TickEncoder(self.id, self.run, device.scene.space.dim, proxy=self.feedback is not None)
        self._history = collections.deque(maxlen=max(1, int(history_seconds * device.rate_hz)))
        self._bucket = TokenBucket(HISTORY_QUERIES_PER_S, 2 * HISTORY_QUERIES_PER_S)
        self.published = 0
        k = lambda leaf: Keys(prefix).teleop(device_id, leaf)  # noqa: E731
        self._pub = session.declare_publisher(k("state"), congestion_control=zenoh.CongestionControl.BLOCK)
        self._events = session.declare_publisher(k("events"), congestion_control=zenoh.CongestionControl.BLOCK)
        self._info_pub = session.declare_publisher(k("info"))
        self._feedback_pub = session.declare_publisher(k("feedback")) if self.feedback else None
        self._token = session.liveliness().declare_token(Keys(prefix).alive(device_id, "teleop"))
        # a recorder's token has been seen: at the route's end the device waits for one only if it
        # has lost it (run_loop), not when none was ever there
        self.heard_once = False
        self._recorders = session.liveliness().declare_subscriber(Keys(prefix).alive_all("recorder"),
                                                                  self._on_recorder, history=True)
        # the info answered with the last sequence number published, as the heartbeat carries it
        self._qinfo = session.declare_queryable(
            k("info"), lambda q: q.reply(q.key_expr, messages.pack({"type": "info", **self.info, "seq": self.seq - 1}),
                             attachment=self.token))
        self._qhist = session.declare_queryable(k("history"), self._serve_history)
        self._announce()
        self._last_info = time.monotonic()

    def _on_recorder(self, sample) -> None:
        import zenoh
        if sample.kind == zenoh.SampleKind.PUT:
            self.heard_once = True

    def _announce(self) -> None:
        self._info_pub.put(messages.pack({"type": "info", **self.info}), attachment=self.token)

    def _send(self, seq: int, raw: bytes) -> None:
        """Keep ``raw`` in the history, then put it: history first, so a recorder that sees a gap
        can always fetch what preceded it."""
        self._history.append((seq, raw))  # no lock: one append is atomic, and readers copy (below)
        self._pub.put(raw, attachment=self.token)
        self.published += 1

    def _serve_history(self, query) -> None:
        try:
            lo = int(query.parameters.get("from", "0"))
            hi = int(query.parameters.get("to", str(2 ** 62)))
        except ValueError:
            query.reply(query.key_expr, encode(ErrorReply("invalid_field", "history takes integer from= and to=",
                                                          None, self.id)))
            return
        if not self._bucket.take():
            query.reply(query.key_expr, encode(ErrorReply(
                "busy", f"more than {HISTORY_QUERIES_PER_S:g} history queries a second; try again", None, self.id)))
            return
        # the device's loop never waits for this: the deque is copied in one C call (no lock; the
        # loop's appends are atomic) and searched here. It held a lock while a Python loop scanned
        # 60,000 samples, and 400 viewer queries took its late ticks from 8 to 260 (issue 23)
        snap = list(self._history)
        a = bisect.bisect_left(snap, lo, key=_seq_of)
        b = bisect.bisect_right(snap, hi, lo=a, key=_seq_of)
        found = [raw for _, raw in snap[a:min(b, a + MAX_HISTORY_QUERY)]]
        del snap
        for i in range(0, len(found), HISTORY_BATCH):
            query.reply(query.key_expr, messages.pack({"type": "history", "device": self.id,
                                                       "samples": found[i:i + HISTORY_BATCH]}), attachment=self.token)
        if not found:
            query.reply(query.key_expr, messages.pack({"type": "history", "device": self.id, "samples": []}),
                        attachment=self.token)

    def step(self) -> bool:
        """Read the device once and publish its sample; False once the device is done."""
        cmd = self.device.read()
        events = cmd.events
        if events:
            events = list(events)
            for e in events:
                if e["event"] == "start":
                    e["info"] = self.info
        now_m, now_w = time.monotonic_ns(), time.time_ns()
        felt = self._feel(cmd.q)
        enc = self._encoder
        proxy = None if self.feedback is None else felt.proxy if felt is not None else self.feedback.proxy
        raw = enc.sample(self.seq, now_m, now_w, cmd.q, cmd.buttons, events, proxy)
        # both encoded before either put: the second put finds zenoh's sender awake (a put that
        # has to wake it costs ~20 us, one right after it ~2 us)
        fb = None if felt is None else enc.feedback(self.seq, now_m, felt)
        self._send(self.seq, raw)
        if fb is not None:
            self._feedback_pub.put(fb)
        for e in events:
            self._events.put(messages.pack({"type": "event", "device": self.id, "seq": self.seq, **e}))
        self.seq += 1
        if time.monotonic() - self._last_info > 1.0:
            self._heartbeat()
        return not cmd.done

    def _feel(self, q):
        """This sample's feedback, handed to the device (None when feedback is off, or for a
        sample the feedback cannot take: it keeps the previous proxy)."""
        if self.feedback is None:
            return None
        try:
            r = self.feedback.step(q)
        except ValueError:
            return None
        self.device.feel(r)
        return r

    def _heartbeat(self) -> None:
        # the info doubles as a heartbeat: its "seq" (last one sent) reveals a lost tail
        self._info_pub.put(messages.pack({"type": "info", **self.info, "seq": self.seq - 1}), attachment=self.token)
        self._last_info = time.monotonic()

    def close(self) -> None:
        # the last heartbeat also releases the recorder's binding of this device id to this
        # session, so a restarted device (a new session) is taken at once
        self._info_pub.put(messages.pack({"type": "info", **self.info, "closed": True,
                                         **({"seq": self.seq - 1} if self.seq else {})}),
                           attachment=self.token)
        for e in (self._recorders, self._qhist, self._qinfo, self._token, self._info_pub, self._events, self._pub,
                  self._feedback_pub):
            if e is None:
                continue
            try:
                e.undeclare()
            except Exception:
                pass


class RecorderWatch:
    """Tells the operator, within about a second, what the device cannot see from its own loop:
    that no recorder is subscribed to its samples (they go nowhere: a recorder not started, or
    on another zenoh network), and what a recorder's status says of its store (a full disk).
    One thread, off the device's loop; each state is said once when it begins and when it ends."""

    PERIOD = 0.25  # how often the publisher's matching status is read
    UNMATCHED_S = 1.0  # unmatched this long (a new session's routes take a moment) before it is said

    def __init__(self, session, channel: "DeviceChannel", warn=None, status_every: float = 1.0):
        import sys
        self.session, self.ch, self.status_every = session, channel, status_every
        self.warn = warn or (lambda m: print(m, file=sys.stderr, flush=True))
        self.said: list[str] = []  # everything said, in order (teleop's stats["warnings"])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="teleop-watch", daemon=True)

    def start(self) -> "RecorderWatch":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)

    def _say(self, msg: str) -> None:
        self.said.append(msg)
        self.warn(msg)

    def _run(self) -> None:
        key = Keys(self.ch.prefix).teleop(self.ch.id, "state")
        unmatched_since, warned, next_status, store = time.monotonic(), False, 0.0, {}
        while not self._stop.wait(self.PERIOD):
            now = time.monotonic()
            try:
                matched = self.ch._pub.matching_status.matching
            except Exception:  # the session is closing
                return
            if matched:
                unmatched_since = now
                if warned:
                    self._say(f"{self.ch.id}: a recorder is subscribed to {key} again")
                    warned = False
            elif not warned and now - unmatched_since >= self.UNMATCHED_S:
                self._say(f"{self.ch.id}: no recorder is subscribed to {key}: these samples are NOT recorded "
                          "(is `pathmod serve recorder` running, connected to the same router?)")
                warned = True
            if matched and now >= next_status:
                next_status = now + self.status_every
                store = self._check_store(store)

    def _check_store(self, said: dict) -> dict:
        """Each recorder's store state from its status (``store.state``); said when it changes."""
        try:
            replies = list(self.session.get(Keys(self.ch.prefix, patterns=True).recorder("*", "status"), timeout=1.0))
        except Exception:
            return said
        now = dict(said)
        for r in replies:
            if r.ok is None:
                continue
            try:
                m = messages.unpack(r.ok.payload.to_bytes(), "status", messages.MAX_PATH_BYTES)
                rid, st = str(m.get("recorder")), m.get("store") or {}
            except (messages.ProtocolError, AttributeError):
                continue
            state = st.get("state", "ok") if isinstance(st, dict) else "ok"
            if state != said.get(rid, "ok"):
                if state == "disk_full":
                    self._say(f"{self.ch.id}: recorder {rid}: disk full: samples are held in its memory "
                              f"({st.get('held_samples', '?')} so far) and written when space returns")
                elif state == "ok":
                    self._say(f"{self.ch.id}: recorder {rid}: store writable again")
                else:
                    self._say(f"{self.ch.id}: recorder {rid}: store {state}")
            now[rid] = state
        return now


def _answered(channels, timeout: float = 0.5) -> bool:
    """A recorder answers a status query through each channel's session (zenoh's matching status
    is no help: while a link cut off by a blackhole is being closed, up to ~12 s, the publisher
    still reports its subscriber). Channels that never saw a recorder's token have nobody to wait for."""
    import zenoh
    for c in channels:
        try:  # DROP: a query stuck behind a dead link must not hold this loop (or the link) up
            if getattr(c, "heard_once", False) and not any(r.ok is not None for r in c.session.get(
                    Keys(c.prefix, patterns=True).recorder("*", "status"), timeout=timeout,
                    congestion_control=zenoh.CongestionControl.DROP)):
                return False
        except Exception:  # the session is closing: nobody is going to hear it now
            pass
    return True


def run_loop(channels: list[DeviceChannel], rate_hz: float, stop: threading.Event | None = None,
             linger: float = 1.0, on_tick=None, stats: dict | None = None, realtime=None,
             reconnect_wait: float = 30.0) -> dict:
    """Step every channel at ``rate_hz`` (absolute deadlines, so the average rate holds even when
    one tick is late) until all devices are done or ``stop`` is set; then keep serving history for
    ``linger`` seconds while a recorder answers, and up to ``reconnect_wait`` seconds more while
    none does (the link to the router is down at the route's end: once zenoh reconnects, the
    recorder fetches the tail from this history; a device that exited instead lost it, issue 23;
    ``stats["waited_s"]`` says how long it waited). Returns the achieved rate and how many ticks ran late; ``stats`` (a dict)
    gets the same numbers even when an exception (Ctrl-C) ends the loop. ``realtime`` (a
    ``pathmod.realtime.RealtimeSettings``): pace the loop as a haptic loop (real-time priority,
    pinned, memory locked, no collector pauses, sleep then spin to each tick; ``stats["realtime"]``
    says what was granted); None: plain sleeps."""
    from contextlib import nullcontext

    from pathmod.realtime import RealtimeLoop
    stop = stop or threading.Event()
    stats = {} if stats is None else stats
    period = 1.0 / rate_hz
    ticks, late = 0, 0
    active = list(channels)
    pacer = RealtimeLoop(period, realtime) if realtime is not None else nullcontext()
    t0 = time.perf_counter()
    try:
        with pacer:
            if realtime is not None:
                stats["realtime"] = pacer.describe()
                t0 = pacer.t0 = time.perf_counter()  # entering (a full collection, locking memory) takes a while
            while active and not stop.is_set():
                active = [c for c in active if c.step()]
                ticks += 1
                if on_tick:
                    on_tick(ticks)
                deadline = t0 + ticks * period
                delay = deadline - time.perf_counter()
                if delay < -period:
                    late += 1
                elif realtime is not None:
                    pacer.wait(deadline)
                elif delay > 0:
                    time.sleep(delay)
    finally:
        elapsed = time.perf_counter() - t0
        stats.update(ticks=ticks, seconds=elapsed, rate_hz=ticks / elapsed if elapsed > 0 else 0.0, late_ticks=late)
    for c in channels:
        c._heartbeat()  # reveals a lost tail while the history is still served
    t_end = time.monotonic()
    served, give_up, last, heard, ask = 0.0, t_end + linger + max(0.0, reconnect_wait), t_end, True, 0.0
    while served < linger and time.monotonic() < give_up and not stop.is_set():
        time.sleep(0.02)
        now = time.monotonic()
        if now >= ask:  # only time a recorder can hear the device counts: unheard, the tail waits here
            heard, ask = _answered(channels), time.monotonic() + 0.5
        served += (now - last) if heard else 0.0
        last = time.monotonic()
        # and again each second: one put while the link was down is gone, and a recorder that hears
        # the device again only now (a partition healed after the route ended) must learn the tail
        for c in channels:
            if time.monotonic() - c._last_info > 1.0:
                c._heartbeat()
    stats["waited_s"] = max(0.0, time.monotonic() - t_end - served)
    return stats


def teleop(session, device, device_id: str, prefix: str = DEFAULT_PREFIX, stop=None, linger: float = 1.0,
           history_seconds: float = 60.0, stats: dict | None = None, feedback: bool = True, realtime=None,
           channel: type | None = None, warn=None, reconnect_wait: float = 30.0) -> dict:
    """Open ``device``, publish it until it is done (or ``stop``), close everything. Returns (and
    fills in ``stats``, also when interrupted) the loop's numbers, ``samples`` and ``published``,
    and ``warnings``: what :class:`RecorderWatch` told the operator (``warn``: how; default
    stderr). ``feedback``: run the collision feedback (the module docstring); ``realtime``: see
    run_loop (and ``reconnect_wait``); ``channel``: the DeviceChannel class to publish with (a test's lossy one)."""
    stats = {} if stats is None else stats
    with device:
        ch = (channel or DeviceChannel)(session, device, device_id, prefix, history_seconds, feedback)
        watch = RecorderWatch(session, ch, warn).start()
        try:
            run_loop([ch], device.rate_hz, stop, linger, stats=stats, realtime=realtime, reconnect_wait=reconnect_wait)
        finally:
            watch.close()
            ch.close()
            stats.update(device=device_id, samples=ch.seq, published=ch.published, warnings=list(watch.said))
    return stats
