"""Client side of the repair service: find live services, send a repair, survive a service dying.

Discovery: every repair service holds a liveliness token ``<prefix>/alive/repair/<id>``. The
client asks for them once (``liveliness().get``, bounded by ``discovery_timeout``) and then keeps
the set current with a liveliness subscriber, so choosing a service costs nothing per request.

Spreading: each request goes to the live service this client has the fewest requests
outstanding on (ties in turn), addressed at ``<prefix>/repair/<id>/<identity>``: the service
queues requests fairly per identity (``identity``: under a ``pathmod secure`` config the
operator's name, which the router's ACL requires, read from the config's certificate when the
config is given; else this session's zenoh id).

Failure: a service that vanishes mid-request (its session closes or its process dies) ends the
zenoh query with no reply; the client then sends the same request, with the same request id, to
another live service, until one answers or the caller's deadline passes. ``busy`` and
``shutting_down`` replies are retried the same way (and ``over_quota``: this identity's share of the
service is taken by its own requests), and so is ``unknown_scene`` (services may
serve different scene directories) until every live service has said it. Once every service is
busy or gone the client waits before the next round: as long as the busy reply's
``retry_after`` hint says (the request's turn in the service's line, services/admission.py),
stretched by a little jitter, or, with no hint, an exponential backoff with full jitter; never
past the deadline. Any other error reply is final (``RemoteError``). No service at all raises
``NoServiceError`` at once instead of waiting.
"""

from __future__ import annotations

import collections
import itertools
import random
import threading
import time
import uuid
from dataclasses import dataclass

import numpy as np

from .identity import IdentityError, client_identity  # noqa: F401  (IdentityError: raised by RepairClient)
from .net.keys import DEFAULT_PREFIX, Keys
from .net.protocol import (DEFAULT_LIMITS, RETRYABLE, ErrorReply, PathMessage, ProtocolError, RepairReply, RepairRequest,
                       StatusReply, decode, encode)


class NoServiceError(RuntimeError):
    """No repair service is reachable on the zenoh network."""


class RemoteError(RuntimeError):
    """A service answered with an error reply."""

    def __init__(self, error: ErrorReply):
        super().__init__(f"{error.code}: {error.message}" + (f" (service {error.service})" if error.service else ""))
        self.error = error
        self.code = error.code


class RequestTimeout(TimeoutError):
    pass


def request_from_settings(scene: str, path, settings=None, *, seed=None, time_budget=None, query="scene",
                          request_id=None, path_id=None, timed=None, timestamps=None) -> RepairRequest:
    """A RepairRequest from what ``pathmod.repair.repair`` takes.

    ``settings``: a ``ModifierSettings`` (its strategies, parameters, post-processing, evaluator,
    seed and budget are sent as plain data, so the service repeats the local run exactly; parts
    the request cannot name, a node evaluator, segmenter, segment evaluator or fallback input
    other than the defaults, raise ValueError rather than being dropped), a dict of
    RepairRequest fields (methods, params, postprocess, path_evaluator), or None (the service's
    defaults). ``seed``/``time_budget`` override. ``path``: a Path or an N x D array.

    ``timed``: ask for the timed repair too (the reply's ``trajectory``, a
    ``pathmod.trajectory.Trajectory``): True (the scene's limits) or a dict with ``vmax`` and/or
    ``amax`` (one value or one per joint; SE(3): linear, angular). ``timestamps``: the path's
    times (N seconds, increasing), when it is a recording: the timed repair keeps that timing
    wherever the repair follows it (else it is timed from rest to rest).
    """
    from pathmod.modifier import ModifierSettings
    from pathmod.repair import settings_to_data
    fields: dict = {}
    if isinstance(settings, ModifierSettings):
        data = settings_to_data(settings)
        unsent = {k: data.pop(k) for k in ("node_evaluator", "segmenter", "segment_evaluator", "fallback_input")}
        if unsent != {f: ModifierSettings.__dataclass_fields__[f].default for f in unsent}:
            raise ValueError(f"a repair request cannot carry these settings: {unsent}")
        fields = {"methods": data.pop("strategies"), **data}
    elif isinstance(settings, dict):
        fields = dict(settings)
    elif settings is not None:
        raise TypeError("settings must be a ModifierSettings, a dict or None")
    if seed is not None:
        fields["seed"] = seed
    if time_budget is not None:
        fields["time_budget"] = time_budget
    if timed is not None and timed is not False:
        fields["timed"] = _timed_field(timed)
    if timestamps is not None:
        timestamps = np.asarray(timestamps, dtype=np.float64)
        n = len(path.states) if hasattr(path, "states") else len(path)
        if timestamps.shape != (n,) or not np.all(np.isfinite(timestamps)) or np.any(np.diff(timestamps) <= 0):
            raise ValueError(f"timestamps must be {n} finite, increasing seconds (one per state), got shape "
                             f"{timestamps.shape}")
    if hasattr(path, "states") and hasattr(path, "space"):
        pm = PathMessage.from_path(path, path_id=path_id, scene=scene, timestamps=timestamps)
    else:
        pm = PathMessage(np.asarray(path, dtype=np.float64), path_id=path_id, scene=scene, timestamps=timestamps)
    return RepairRequest(request_id or uuid.uuid4().hex, scene, pm, query=query, **fields)


def _timed_field(timed) -> dict:
    """The request's ``timed`` map from True or {"vmax": ..., "amax": ...} (checked here, so a
    bad limit is a ValueError before anything is sent)."""
    if timed is True:
        return {}
    if not isinstance(timed, dict) or set(timed) - {"vmax", "amax"}:
        raise ValueError(f"timed must be True or a dict of vmax and amax, got {timed!r}")
    out = {}
    for k, v in timed.items():
        if v is None:
            continue
        vals = [float(x) for x in np.atleast_1d(np.asarray(v, dtype=np.float64))]
        if not 0 < len(vals) <= 64 or not all(np.isfinite(x) and x > 0 for x in vals):
            raise ValueError(f"timed {k} must be 1 to 64 positive numbers, got {v!r}")
        out[k] = vals
    return out


def publish_path(session, msg: PathMessage, prefix: str = DEFAULT_PREFIX) -> str:
    """Publish a recorded path on ``<prefix>/paths/<msg.path_id>`` (what the recorder does; a
    repair service with auto-repair answers on ``<prefix>/repaired/<id>``). Blocking congestion
    control: a path is never silently dropped. Returns the key."""
    import zenoh
    if not msg.path_id:
        raise ValueError("a published path needs a path_id")
    key = Keys(prefix).paths(msg.path_id)
    session.put(key, encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)
    return key


@dataclass(frozen=True)
class RetryPolicy:
    """How long to wait once every service is busy or gone. With no hint from the service: a
    random wait in [0, min(cap, base * 2**round)] seconds (exponential backoff, full jitter). With
    a ``retry_after`` hint: the hint times 1 + U(0, hint_jitter) (late by a little rather than
    early: early means one more busy reply). ``use_hints``: False ignores the hints (what
    ``pathmod bench burst`` compares against). ``seed``: the jitter's random stream."""

    base: float = 0.05
    cap: float = 2.0
    hint_jitter: float = 0.2
    use_hints: bool = True
    seed: int | None = None


class RepairClient:
    """Send repairs to whichever repair services are alive. Thread safe; close() when done.

    ``identity``/``config``: whose requests these are (``client_identity``): under ``pathmod
    secure`` pass the identity's config (``config="sec/alice.json5"``), and the name is its
    certificate's.

    ``stats``: ``sent`` (first tries), ``retried`` (queries re-sent after a vanish, busy or unknown
    scene) and ``retries`` (a histogram: answered requests by how many times they were re-sent).
    """

    def __init__(self, session, prefix: str = DEFAULT_PREFIX, discovery_timeout: float = 1.0,
                 limits=DEFAULT_LIMITS, retry: RetryPolicy = RetryPolicy(), identity: str | None = None,
                 config=None):
        self.session, self.keys, self.limits = session, Keys(prefix), limits
        # see client_identity: identity, else config's certificate, else the zenoh id (open mode)
        self.identity = client_identity(session, identity, config)
        self.discovery_timeout = discovery_timeout
        self.retry = retry
        self._rng = random.Random(retry.seed)
        self._lock = threading.Lock()
        self._live: set[str] = set()
        self._outstanding: dict[str, int] = {}
        self._turn = itertools.count()
        self._discovered = False
        self._appeared = threading.Event()  # set by the first liveliness PUT
        self.stats = {"sent": 0, "retried": 0, "retries": collections.Counter()}
        self._sub = session.liveliness().declare_subscriber(self.keys.alive_all(), self._on_alive, history=True)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- discovery -------------------------------------------------------------------------
    def _on_alive(self, sample) -> None:
        import zenoh
        sid = Keys.chunk(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live.add(sid)
                self._appeared.set()
            else:
                self._live.discard(sid)

    def services(self, refresh: bool = False) -> list[str]:
        """Ids of the live repair services (asks the network on first use or ``refresh``)."""
        if refresh or not self._discovered:
            t0 = time.monotonic()
            found = set()
            for r in self.session.liveliness().get(self.keys.alive_all(), timeout=self.discovery_timeout):
                if r.ok is not None:
                    found.add(Keys.chunk(r.ok.key_expr))
            with self._lock:
                # the answer is the network's view now: it also drops services whose goodbye
                # (a liveliness delete) has not reached the subscriber yet
                self._live = found | (self._live if not self._discovered else set())
                first, self._discovered = not self._discovered, True
            if first and not found:
                # a session that has just opened may hear of tokens a moment after its first
                # query (declarations travel asynchronously): wait for one, within the budget
                self._appeared.wait(max(0.0, self.discovery_timeout - (time.monotonic() - t0)))
        with self._lock:
            return sorted(self._live)

    def status(self, timeout: float = 2.0) -> list[StatusReply]:
        """The status of every repair service that answers within ``timeout``."""
        import zenoh
        out = []
        for r in self.session.get(self.keys.status_all(), timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
            if r.ok is not None:
                try:
                    out.append(decode(r.ok.payload.to_bytes(), self.limits, expect="status"))
                except ProtocolError:
                    pass
        return sorted(out, key=lambda s: s.service)

    def _pick(self, avoid: set[str]) -> str | None:
        """The live service (not in ``avoid``) with the fewest of our requests outstanding."""
        cands = [s for s in self.services() if s not in avoid]
        if not cands:
            return None
        turn = next(self._turn)
        with self._lock:
            return min(cands, key=lambda s: (self._outstanding.get(s, 0), (cands.index(s) - turn) % len(cands)))

    # --- requests --------------------------------------------------------------------------
    def repair(self, scene: str, path, settings=None, *, timeout: float = 60.0, **kw) -> RepairReply:
        """Repair ``path`` in the service-side scene ``scene``; see ``request_from_settings`` for
        ``settings`` and the keywords (``timed=True`` or ``timed={"vmax": ..., "amax": ...}``:
        the reply's ``trajectory`` is the timed repair; ``timestamps``: the recording's times it
        keeps). Raises NoServiceError, RemoteError or RequestTimeout."""
        return self.submit(request_from_settings(scene, path, settings, **kw), timeout=timeout)

    def submit(self, request: RepairRequest, timeout: float = 60.0) -> RepairReply:
        import zenoh
        payload = encode(request)
        deadline = time.monotonic() + timeout
        avoid: set[str] = set()  # skipped until the next round: vanished or busy
        no_scene: dict[str, ErrorReply] = {}  # services that do not know the scene (for good)
        come_back: dict[str, float] = {}  # busy service -> when its hint says this request's turn comes
        tried: set[str] = set()
        last: str | None = None  # the last refusal or silence, for the timeout's message
        sends = rounds = 0
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise RequestTimeout(f"no repair reply within {timeout:g} s (request {request.request_id}; "
                                     f"tried {', '.join(sorted(tried)) or 'no service'}"
                                     + (f"; last: {last}" if last else "") + ")")
            sid = self._pick(avoid | set(no_scene))
            if sid is None:
                if not tried:  # never found one: say so now rather than wait out the deadline
                    raise NoServiceError(f"no repair service reachable (no liveliness token under "
                                         f"{self.keys.alive_all()!r}; is `pathmod serve repair` running and "
                                         f"connected to the same zenoh network?)")
                live = set(self.services())
                if no_scene and live <= set(no_scene):  # every live service said the scene is unknown
                    raise RemoteError(no_scene[sorted(no_scene)[0]])
                # every service we know is busy or vanished: wait, look again, try them all
                # (until the deadline: a restarted service comes back with a new token)
                time.sleep(min(self._round_wait(come_back, live, rounds), max(0.0, deadline - time.monotonic())))
                rounds += 1
                self.services(refresh=True)
                avoid.clear()
                come_back.clear()
                continue
            with self._lock:
                self._outstanding[sid] = self._outstanding.get(sid, 0) + 1
                self.stats["retried" if sends else "sent"] += 1
                tried.add(sid)
            sends += 1
            try:
                # target ALL: every queryable on the service's key gets it, so another session's
                # queryable there (nearer, or declared first) cannot take the query from the real
                # service, whose answer _answer picks out; zenoh's BEST_MATCHING sends it to one
                replies = self.session.get(self.keys.repair_by(sid, self.identity), payload=payload, timeout=remaining,
                                           target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                                           congestion_control=zenoh.CongestionControl.BLOCK)
                reply = self._answer(replies, sid, request.request_id)
            finally:
                with self._lock:
                    self._outstanding[sid] -= 1
            if reply is None:  # the service vanished (or the deadline passed): try another
                avoid.add(sid)
                continue
            if reply.ok is None:
                err = reply.err.payload.to_bytes()
                if err == b"Timeout":  # zenoh's own: the deadline passed with the service still at it
                    last = f"{sid} accepted the request and had not answered when the time was up"
                    continue
                raise RemoteError(ErrorReply("internal", f"zenoh error reply: {err!r}", request.request_id, sid))
            try:
                msg = decode(reply.ok.payload.to_bytes(), self.limits, expect=("repair_reply", "error"))
            except ProtocolError as e:
                raise RemoteError(ErrorReply("internal", f"malformed reply from {sid}: {e}", request.request_id,
                                             sid)) from None
            if isinstance(msg, RepairReply):
                with self._lock:
                    self.stats["retries"][sends - 1] += 1
                return msg
            if msg.code == "unknown_scene":  # another service may serve other scenes
                no_scene[sid] = msg
                continue
            if msg.code in RETRYABLE:
                last = f"{msg.code} from {sid}: {msg.message}"
                avoid.add(sid)
                if msg.retry_after is not None and self.retry.use_hints:
                    come_back[sid] = time.monotonic() + msg.retry_after * (1 + self._rng.random() * self.retry.hint_jitter)
                continue
            raise RemoteError(msg)

    def _answer(self, replies, sid: str, rid: str):
        """The first reply that is the asked service's answer to this request: it names ``sid``
        (a service this client discovered by its token) and echoes ``rid``. Others (another
        queryable on the service's key) are counted in ``stats["ignored"]`` and skipped; under
        a secure config the router's ACL already lets only the repair identity answer."""
        for reply in replies:
            if reply.ok is None:
                return reply
            try:
                m = decode(reply.ok.payload.to_bytes(), self.limits, expect=("repair_reply", "error"))
            except ProtocolError:
                return reply  # reported as malformed by the caller
            if m.service == sid and m.request_id in (rid, None):
                return reply
            with self._lock:
                self.stats["ignored"] = self.stats.get("ignored", 0) + 1
        return None

    def _round_wait(self, come_back: dict, live: set, rounds: int) -> float:
        """Seconds to wait before the next round: until the first live service's hinted time, or
        an exponential backoff with full jitter when no service gave a hint."""
        hinted = [t for s, t in come_back.items() if s in live]
        if hinted:
            return max(0.0, min(hinted) - time.monotonic())
        r = self.retry
        return self._rng.uniform(0.0, min(r.cap, r.base * 2 ** rounds))
