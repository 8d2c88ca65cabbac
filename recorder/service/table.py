"""The stream table: one :class:`Stream` per device, bound to the device session that announced it.

A stream holds what the recorder knows of a device's sequence (the last number, what is missing,
the requests out for it) and its open and closing episodes. Only the bound session's messages
act on a stream; another session takes the device id over once the bound one has been silent
``rebind_after`` seconds (a device that restarted has a new session). The table is bounded: per
session (``MAX_PER_SOURCE``), per user in secure mode, and in all (``MAX_DEVICES``); a full table
makes room by forgetting idle streams or ending silent recordings (interrupted, never discarded).
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field
from typing import Callable

from .episodes import Episode
from .gaps import Gaps

MAX_DEVICES = 1000  # streams tracked at once (each keeps a small ring of recent samples)
#: streams one source (one device session's token) may hold at once: a flood from one session
#: fills its own share, not the table (the benchmark's eight devices per process each have a token)
MAX_PER_SOURCE = 64
#: a full table ends the recording of a device with no liveliness token (a real DeviceChannel
#: declares one before its first sample) once it has been silent this long, to make room
EVICT_SILENT = 0.5
#: device ids whose token the recorder holds as alive (a flood of tokens must not grow it forever)
MAX_TOKENS = 10 * MAX_DEVICES


@dataclass(eq=False, slots=True)
class GapRequest:
    """Sequence numbers ``lo..hi`` (inclusive) to fetch from a device's history. Compared by
    identity: the writer finds the request a history reply answers by the object itself."""

    lo: int
    hi: int
    attempts: int = 0  # history queries sent so far
    due: float = 0.0  # time.monotonic() at which to send the next one
    in_flight: bool = False  # a query is out and its replies not finished
    #: when the gap was seen: it is asked for only once the intake has been empty since (GapRecovery.due)
    opened: float = field(default_factory=time.monotonic)


@dataclass
class Stream:
    device: str
    run: int | None = None
    info: dict | None = None
    max_seq: int = -1
    missing: Gaps = field(default_factory=Gaps)  # ranges, never one entry per number
    # declared lost, and a late sample may still fill them (its episode open or closing) ...
    lost: Gaps = field(default_factory=Gaps)
    sealed: Gaps = field(default_factory=Gaps)  # ... or no longer: its episode was finalised
    requests: list[GapRequest] = field(default_factory=list)
    # the last samples outside any episode, (seq, raw): a start event recovered late claims them
    idle: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2048))
    episode: Episode | None = None
    closing: list = field(default_factory=list)
    alive: bool = True
    last_rx: float = 0.0
    dim: int = 7  # configuration size of the device's space (set with info)
    pre_info: list | None = None  # [lo, hi]: sequence numbers seen (and not stored) before the info
    source: bytes | None = None  # the token of the device session this stream is bound to
    src_rx: float = 0.0  # time.monotonic() of the last message from that source
    foreign: int = 0  # messages from other sources, ignored
    closed: bool = False  # the bound session said it is done (its closing heartbeat)
    gone_at: float = 0.0  # time.monotonic() its liveliness token went (a resume's grace counts from it)

    def use_info(self, info: dict) -> None:
        self.info = info
        sp = info["space"]
        self.dim = len(sp.get("low", ())) if sp.get("type") == "joints" else 7

    def episode_for(self, seq: int) -> Episode | None:
        """The open or closing episode that holds ``seq``."""
        for ep in [self.episode, *self.closing]:
            if ep is not None and ep.holds(seq):
                return ep
        return None


class StreamTable:
    """The streams (``streams``: device -> Stream, owned here), whose session each is bound to,
    and the liveliness tokens seen (``tokens``). Given: ``settings`` (identity, rebind_after,
    device_expiry, episode_idle_expiry), ``tally`` (counters, errors), and
    the callback ``interrupt(stream)``, which ends a stream's recording (the episode book's).
    Runs on the writer thread."""

    def __init__(self, settings, streams: dict, tally, interrupt: Callable):
        self.s, self.streams, self.tally, self.counters = settings, streams, tally, tally.counters
        self.interrupt = interrupt
        self.per_source = collections.Counter()  # source token -> streams bound to it
        self.per_owner = collections.Counter()  # user (identity "owner") -> streams of its NAME.* ids
        self.tokens: set[str] = set()  # device ids whose liveliness token is alive

    def owner(self, device: str) -> str | None:
        """The user a device id belongs to when the router enforces NAME.<...> (secure mode)."""
        return device.split(".", 1)[0] if self.s.identity == "owner" and "." in device else None

    def get(self, dev: str, src: bytes | None = None) -> Stream:
        """The stream of ``dev``, made (bound to ``src``; None: the first source heard, for an
        episode recovered from the store) if new; ValueError when the table has no room."""
        st = self.streams.get(dev)
        if st is None:
            if self.per_source[src] >= MAX_PER_SOURCE:
                raise ValueError(f"too many devices ({MAX_PER_SOURCE}) from one session; not tracking {dev!r}")
            owner = self.owner(dev)
            if owner is not None and self.per_owner[owner] >= MAX_PER_SOURCE:
                # one user's 1,000 NAME.* ids filled the table and locked another out (issue 23)
                raise ValueError(f"too many devices ({MAX_PER_SOURCE}) of user {owner!r}; not tracking {dev!r}")
            if len(self.streams) >= MAX_DEVICES and not self._evict_idle():
                raise ValueError(f"too many devices ({MAX_DEVICES}) recording; not tracking {dev!r}")
            st = self.streams[dev] = Stream(dev, source=src, src_rx=time.monotonic())
            self.per_source[src] += 1
            if owner is not None:
                self.per_owner[owner] += 1
        return st

    def from_source(self, st: Stream, src: bytes, live: bool = True) -> bool:
        """Whether a message from ``src`` may act on ``st``. Only the bound session's messages
        do; another session takes the device id over only once the bound one has been silent
        for ``rebind_after`` seconds (a device that restarted has a new session). The rest are
        counted (``foreign``) and ignored, so a forged newer ``run`` or far sequence number
        never ends an episode or displaces real samples."""
        now = time.monotonic()
        if src == st.source:
            st.src_rx = now
            st.closed = False
            return True
        if st.source is None or (live and now - st.src_rx > self.s.rebind_after):
            st.closed = False
            self.per_source[st.source] -= 1
            self.per_source[src] += 1
            self.counters["rebinds"] += st.source is not None
            st.source, st.src_rx = src, now
            return True
        st.foreign += 1
        self.counters["foreign"] += 1
        if st.foreign == 1 or st.foreign % 1000 == 0:
            self.tally.errors.append(f"{st.foreign} message(s) for {st.device} from a session other than the one "
                                     "it is bound to: ignored")
        return False

    def token(self, dev: str, alive: bool) -> None:
        if not alive:
            self.tokens.discard(dev)
        elif len(self.tokens) < MAX_TOKENS:
            self.tokens.add(dev)

    def _evict_idle(self) -> bool:
        """Make room in a full table: drop the longest-silent stream with nothing to record; else
        end the recording (interrupted: stored and finalised, never discarded) of the longest-
        silent device that holds no liveliness token and has been silent ``EVICT_SILENT`` s,
        which no real device is (a flood of started episodes under fresh device ids), or that
        has been silent ``device_expiry`` s, token or not."""
        idle = [st for st in self.streams.values() if st.episode is None and not st.closing]
        if idle:
            self._drop(min(idle, key=lambda st: st.last_rx))
            return True
        now = time.monotonic()
        # a real device sends every tick: one silent this long with its token up is hung (or
        # a flood that declared tokens too)
        orphans = sorted((st for st in self.streams.values() if st.episode is not None and (
            now - st.last_rx > self.s.device_expiry or st.device not in self.tokens and now - st.last_rx > EVICT_SILENT)),
            key=lambda st: st.last_rx)
        for st in orphans[:8]:  # one whose episode finishes at once (nothing missing) frees its place
            self.interrupt(st)
            self.counters["evicted_episodes"] += 1
            if st.closing:
                continue
            self._drop(st)
            if self.counters["evicted_episodes"] == 1 or self.counters["evicted_episodes"] % 1000 == 0:
                self.tally.errors.append(f"table full: ended {self.counters['evicted_episodes']} silent recording(s) "
                                         "(no liveliness token, or silent for device_expiry) to make room")
            return True
        return False

    def _drop(self, st: Stream) -> None:
        del self.streams[st.device]
        self.per_source[st.source] -= 1
        if self.per_source[st.source] <= 0:
            del self.per_source[st.source]
        owner = self.owner(st.device)
        if owner is not None:
            self.per_owner[owner] -= 1
            if self.per_owner[owner] <= 0:
                del self.per_owner[owner]
        self.counters["expired"] += 1

    def expire_idle(self, now: float) -> None:
        """Forget devices silent for ``device_expiry`` seconds with nothing open, and end the
        episodes of devices silent ``episode_idle_expiry`` seconds (on the tick): a started
        episode nobody sends to is a descriptor, memory and a table place held for nothing (a
        flood's never-ending starts). Ended interrupted: stored and finalised, never discarded."""
        for st in list(self.streams.values()):
            if (st.episode is not None and not st.requests and st.episode.resume_deadline is None
                    and now - max(st.last_rx, st.episode.opened) > self.s.episode_idle_expiry):
                # from the start at most: a control start before the device's first sample
                # (only its info heard: last_rx 0) ended the new episode on the next tick
                self.interrupt(st)
                self.counters["idle_episodes_ended"] += 1
        for st in list(self.streams.values()):
            if (st.episode is None and not st.closing and not st.requests
                    and now - max(st.last_rx, st.src_rx) > self.s.device_expiry):
                self._drop(st)
