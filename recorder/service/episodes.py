"""Episodes: one device's recording from start to stop, its file, and recovery after a crash.

An episode is started by the device's ``start`` event or a control ``start``, ended by ``stop``
(or interrupted: the device restarted or vanished), thrown away by ``discard``. Its samples go to
an append-only ``episode.rec`` (see episode_file); once stopped and nothing within it is still
being fetched, the file gets a footer and is closed, and the episode is handed on to be
finalised into a path (the ``finalise`` callback: recorder.service.publishing). After a crash (or
a stop while recording) the next start finds the files without a footer, truncates them to their
last good record and resumes them.

:class:`EpisodeBook` runs on the writer thread (recovery: before it starts). What it is given
and may touch is in its constructor; it never sees the zenoh session.
"""

from __future__ import annotations

import collections
import os
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .. import episode_file as ef
from ..episode_file import read_summary, write_summary
from ..finalize import load_episode
from .fair import identity_of
from .gaps import SeqSet

MAX_STARTS = 100_000  # episode starts remembered against replays (device, run, first seq)
MAX_LOST_RANGES = 4096  # declared-lost ranges a stream remembers for a late sample (the highest)


@dataclass
class Episode:
    id: str
    device: str
    dir: str
    writer: ef.EpisodeWriter
    info: dict
    s0: int
    s1: int | None = None
    received: SeqSet | None = None

    def __post_init__(self):
        if self.received is None:
            self.received = SeqSet(self.s0)
    paused: bool = False
    interrupted: bool = False
    status: str = "recording"  # recording | paused | closing | finalizing | done | discarded | interrupted
    duplicates: int = 0
    out_of_order: int = 0
    recovered: int = 0
    lost: int = 0
    marks: int = 0
    resume_deadline: float | None = None
    t_first: int | None = None  # device stamps (ns) of the earliest and latest stored samples
    t_last: int | None = None
    t_stop_ns: int | None = None  # CLOCK_MONOTONIC of the stop: the stop sample's stamp, or when a control stop came
    t_stopped_ns: int | None = None  # when the recorder handled the stop (repair_ready_ms's phases)
    identity: str = ""  # whose it is, for the finisher's fair queue (recorder.service.fair.identity_of)
    dropped: list = field(default_factory=list)  # [lo, hi] runs not kept while the disk was full
    opened: float = field(default_factory=time.monotonic)  # an idle episode's silence counts from here at most

    def holds(self, seq: int) -> bool:
        return seq >= self.s0 and (self.s1 is None or seq <= self.s1)

    def brief(self) -> dict:
        return {"episode": self.id, "device": self.device, "status": "paused" if self.paused else self.status,
                "samples": len(self.received), "s0": self.s0, "s1": self.s1, "lost": self.lost,
                "duplicates": self.duplicates, "out_of_order": self.out_of_order, "recovered": self.recovered,
                "interrupted": self.interrupted, "scene": self.info.get("scene"),
                "rate_nominal_hz": self.info.get("rate_hz"), "rate_achieved_hz": self.rate()}

    def rate(self) -> float | None:
        """A live estimate (pauses count as time; the finished path's metadata excludes them)."""
        if self.t_first is None or self.t_last is None or self.t_last <= self.t_first:
            return None
        return (len(self.received) - 1) / ((self.t_last - self.t_first) / 1e9)


@dataclass
class Catalogue:
    """The episodes past recording. The book (writer thread) lists discarded and recovered ones
    in ``done``; the publisher (finisher threads) adds each it finalises and removes it from
    ``finalising``; control and status read both."""

    done: dict[str, dict] = field(default_factory=dict)  # finalised: id -> its summary
    finalising: dict[str, dict] = field(default_factory=dict)  # id -> brief, until its summary is written


class EpisodeBook:
    """Opening, events, stopping, discarding and closing episodes; resuming them after a crash.

    Given: ``settings`` (store, flush_interval, fsync, recorder_id, identity, resume_timeout,
    recovery_retries), ``files`` (the episode files' descriptor pool), ``streams`` (device ->
    Stream: read; a Stream's ``episode``, ``closing``, ``missing``, ``requests`` written as its
    episodes open and close), ``catalogue`` (``done`` written for discarded and recovered
    episodes), ``tally``, ``store`` (the store's health: read, told of a failed write), ``live``
    (the live repairs: fed, closed, dropped), and two callbacks: ``finalise(dir, brief,
    identity)`` once a stopped episode's file is closed, ``publish_live(episode)`` once its
    live repair has its last sample. Owns: the files waiting for space (``unwritten``) and the
    starts seen lately (``starts``, against replays)."""

    def __init__(self, settings, files: ef.FilePool, streams: dict, catalogue: Catalogue, tally, store, live,
                 finalise: Callable[[str, dict, str], None], publish_live: Callable[[Episode], None]):
        self.s, self.files, self.streams, self.catalogue = settings, files, streams, catalogue
        self.tally, self.counters, self.store, self.live = tally, tally.counters, store, live
        self.finalise, self.publish_live = finalise, publish_live
        self.unwritten: list[Episode] = []  # stopped episodes whose footer is not on disk yet (listed)
        self.dirty: set = set()  # writers with something buffered (EpisodeWriter's ``dirty``): what a flush visits
        #: (device, run, first seq) of the episodes started lately: a replay of a start after the
        #: device was forgotten (device_expiry) must not make the same episode again (issue 23)
        self.starts: collections.OrderedDict = collections.OrderedDict()

    # --- what is open ----------------------------------------------------------------------
    def writers(self):
        """Every episode whose file is still open: recording, closing, or waiting for space."""
        for st in self.streams.values():
            for ep in [st.episode, *st.closing]:
                if ep is not None and not ep.writer.closed:
                    yield ep
        yield from (ep for ep in self.unwritten if not ep.writer.closed)

    def active_briefs(self) -> list[dict]:
        """Every episode not finalised yet: recording, closing, writing (its footer waits for
        space) or finalising (the finisher's queue): none drops out of ``list`` meanwhile."""
        out = [ep.brief() for st in list(self.streams.values()) for ep in [st.episode, *st.closing] if ep]
        out += [{**ep.brief(), "status": "writing", "store": self.store.state} for ep in list(self.unwritten)]
        out += [{**b, "status": "finalizing"} for b in list(self.catalogue.finalising.values())]
        return out

    # --- an episode's life -----------------------------------------------------------------
    def replayed(self, st, seq: int) -> bool:
        """Whether an episode of this device run already began at ``seq`` (a replayed start)."""
        key = (st.device, st.run, seq)
        if st.run is not None and key in self.starts:
            self.counters["replayed_starts"] += 1
            if self.counters["replayed_starts"] == 1 or self.counters["replayed_starts"] % 1000 == 0:
                self.tally.errors.append(f"start of {st.device} at {seq} (run {st.run}) replayed: that episode "
                                         f"exists ({self.starts[key]}); not started again")
            return True
        return False

    def new_episode(self, st, s0: int, source: str) -> Episode:
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        # an episode id is a path id too (services.net.keys.check_id: at most 128 characters), so a
        # long device id is cut: 80 + stamp + a 19-digit s0 + a ".k" suffix still fit
        eid = base = f"{st.device[:80]}-{stamp}-{s0}"
        k = 1
        while True:  # a device restarted within the same second must not append to an old episode
            d = os.path.join(self.s.store, eid)
            try:
                os.makedirs(d)
                break
            except FileExistsError:
                k += 1
                eid = f"{base}.{k}"
        w = ef.EpisodeWriter(os.path.join(d, "episode.rec"), self.s.flush_interval, self.s.fsync, self.files,
                                 self.dirty)
        w.append_map(ef.HEADER, {"format": "pathmod.episode", "version": 1, "episode": eid, "device": st.device,
                                 "info": st.info, "s0": s0, "recorder": self.s.recorder_id,
                                 "created_wall_ns": time.time_ns(), "source": source})
        ep = Episode(eid, st.device, d, w, dict(st.info), s0, identity=identity_of(self.s.identity, st.device, st.source))
        st.episode = ep
        self.starts[(st.device, st.run, s0)] = eid
        if len(self.starts) > MAX_STARTS:
            self.starts.popitem(last=False)
        if self.live.enabled:
            self.live.open(eid, st.info.get("scene", ""), s0, st.info.get("space"), ep.identity)
        # samples that arrived before a late (recovered) start event belong to it
        for seq, raw in list(st.idle):
            if seq >= s0 and seq not in ep.received:
                w.append(ef.SAMPLE, raw, None)
                ep.received.add(seq)
        st.idle.clear()
        return ep

    def event(self, st, ep: Episode, ev: str, seq: int, extra: dict, source: str) -> None:
        rec = {"event": ev, "seq": seq, "source": source, "t_wall_ns": time.time_ns()}
        if "label" in extra:
            rec["label"] = str(extra["label"])[:200]
        if ev == "stop" and extra.get("reason"):  # the device ended it short of its goal, and says why
            rec["reason"] = str(extra["reason"])[:300]
        ep.writer.append_map(ef.EVENT, rec)
        if ev == "stop":
            self.stop(st, seq)
        elif ev == "discard":
            self.discard(st, ep)
        elif ev == "pause":
            ep.paused = True
        elif ev == "resume":
            ep.paused = False
        elif ev == "mark":
            ep.marks += 1

    def stop(self, st, s1: int, interrupted: bool = False) -> None:
        ep = st.episode
        if ep is None:
            return
        ep.s1 = max(s1, ep.s0 - 1)
        ep.t_stopped_ns = time.monotonic_ns()
        if ep.t_stop_ns is None:  # from the device's last sample when it vanished; else now
            ep.t_stop_ns = ep.t_last if interrupted and ep.t_last is not None else time.monotonic_ns()
        ep.interrupted = ep.interrupted or interrupted
        ep.status = "closing"
        st.episode = None
        st.closing.append(ep)
        if interrupted:
            # nothing more will come: whatever is still missing is lost
            pending = st.missing.within(ep.s0, ep.s1)
            if pending:
                st.requests = [r for r in st.requests if r.hi < ep.s0 or r.lo > ep.s1]
                self.declare_lost(st, pending)
        self.maybe_finish(st, ep)

    def interrupt(self, st) -> None:
        """End the device's recording at its last sample, interrupted (stored and finalised)."""
        self.stop(st, st.max_seq, interrupted=True)

    def discard(self, st, ep: Episode) -> None:
        ep.status = "discarded"
        self.live.drop(ep.id)
        ep.writer.append_map(ef.FOOTER, {"status": "discarded", "t_wall_ns": time.time_ns()})
        try:
            ep.writer.close()
        except OSError as e:  # the footer waits for space; the episode stays discarded
            self.store.failed(e, f"discarding {ep.id}")
            self.unwritten.append(ep)
        if st.episode is ep:
            st.episode = None
        if ep in st.closing:
            st.closing.remove(ep)
        done = self.catalogue.done
        done[ep.id] = {**ep.brief(), "status": "discarded"}
        write_summary(ep.dir, done[ep.id])

    def declare_lost(self, st, runs: list[tuple[int, int]]) -> None:
        """``runs`` (inclusive ranges) will never come: lost, each a GAP record in its episode."""
        for lo, hi in runs:
            st.missing.remove(lo, hi)
            st.lost.add(lo, hi)  # until its sample comes after all (recorder.service.streams)
            self.counters["lost"] += hi - lo + 1
        st.lost.keep_last(MAX_LOST_RANGES)
        for lo, hi in runs:
            for ep in [st.episode, *st.closing]:
                if ep is None:
                    continue
                a, b = max(lo, ep.s0), hi if ep.s1 is None else min(hi, ep.s1)
                if a <= b:
                    self.live.skip(ep.id, a, b, st.missing.__contains__)
                    ep.lost += b - a + 1
                    ep.writer.append_map(ef.GAP, {"from": a, "to": b, "after_retries": self.s.recovery_retries})

    def maybe_finish(self, st, ep: Episode) -> None:
        if ep.status != "closing":
            return
        if st.missing.any_in(ep.s0, ep.s1):
            return
        ep.status = "finalizing"
        st.closing.remove(ep)
        for lo, hi in st.lost.within(ep.s0, ep.s1):  # its file is closing: too late for them now
            st.sealed.add(lo, hi)
        st.lost.remove(ep.s0, ep.s1)
        st.sealed.keep_last(MAX_LOST_RANGES)
        status = "interrupted" if ep.interrupted else "complete"
        # the live repair's tail goes first: the footer's fsync can take tens of ms
        if self.live.close_feed(ep.id):  # its own thread: the path is ready long before the finisher's
            self.publish_live(ep)
        for lo, hi in ep.dropped:  # what a full disk made us give up, as lost as any gap
            ep.writer.append_map(ef.GAP, {"from": lo, "to": hi, "reason": "disk full"})
        ep.writer.append_map(ef.FOOTER, {"status": status, "s0": ep.s0, "s1": ep.s1, "duplicates": ep.duplicates,
                                         "out_of_order": ep.out_of_order, "recovered": ep.recovered,
                                         "lost": ep.lost, "samples": len(ep.received), "t_wall_ns": time.time_ns()})
        self.unwritten.append(ep)  # listed ("writing") until its footer is on disk
        if self.store.state == "ok":
            self._close_file(ep)

    def finish_closing(self) -> None:
        """On the tick: the episodes whose stop waited for missing samples, and (once the store
        is writable) the files that waited for space."""
        for st in list(self.streams.values()):
            for c in list(st.closing):
                self.maybe_finish(st, c)
        if self.unwritten and self.store.state == "ok":
            for ep in list(self.unwritten):
                self._close_file(ep)

    def _close_file(self, ep: Episode) -> None:
        """The stopped episode's file written out and let go, then finalised (the finisher
        fsyncs it first: on this thread 200 short episodes' fsyncs, 8 ms each on a busy disk,
        held every other device's samples in the queue, issue 23); on a full disk it stays in
        ``unwritten`` (listed) and the writer's tick tries again."""
        try:
            ep.writer.close(sync=False)
        except OSError as e:
            self.store.failed(e, f"closing {ep.id}")
            return
        self.counters["stored"] += ep.writer.samples_flushed
        self.unwritten.remove(ep)
        if ep.status != "discarded":
            self.finalise(ep.dir, ep.brief(), ep.identity)

    def close_files(self) -> None:
        """At shutdown: every open file written and closed, left without a footer on purpose
        (the next start resumes it)."""
        left = list(self.writers())
        for ep in left:
            try:
                ep.writer.close(sync=len(left) <= 8)
            except OSError as e:  # a full disk: what is not written is lost (counted)
                self.store.failed(e, f"closing {ep.id}")
                self.counters["lost"] += ep.writer.samples_buffered
        if len(left) > 8:
            os.sync()  # one sync for them all: an fsync each took 11 s for 900 (a flood's episodes)

    # --- crash recovery --------------------------------------------------------------------
    def _resume_live(self, ep: Episode, ep_data: dict, st) -> None:
        """A resumed episode gets live repair too: a new repairer is fed what the file holds, in
        sequence order, before the samples still to come (from history or live) follow it."""
        if not self.live.enabled:
            return
        self.live.open(ep.id, ep.info.get("scene", ""), ep.s0, ep.info.get("space"), ep.identity)
        proxy = ep_data["proxy"]
        for k, seq in enumerate(ep_data["seqs"].tolist()):
            m = {"q": ep_data["states"][k], "proxy": proxy[k] if proxy is not None else None}
            self.live.add(ep.id, seq, self.live.state_of(m), st.missing.__contains__)

    def recover(self, stream_for: Callable, request_gap: Callable) -> None:
        """Finished episodes are listed; an episode file without a footer (the recorder died)
        is truncated to its last good record, marked interrupted, and resumed: samples of the
        same device run continue it, and what the recorder missed is fetched from history.
        ``stream_for(device)`` gives the device's Stream (made if new); ``request_gap(st, lo,
        hi)`` asks its history for ``lo..hi`` now."""
        for eid in sorted(os.listdir(self.s.store)):
            d = os.path.join(self.s.store, eid)
            rec = os.path.join(d, "episode.rec")
            if os.path.islink(d) or os.path.islink(rec) or os.path.islink(os.path.join(d, "summary.json")):
                # a link planted in the store would have recovery truncate and append to its target
                self.tally.error("rejected", f"store entry {eid!r}: a symbolic link, refused (left as is)")
                continue
            if not os.path.isfile(rec):
                continue
            summ = read_summary(d)
            if summ is not None and summ.get("status") in ("complete", "interrupted", "discarded"):
                self.catalogue.done[eid] = summ
                continue
            res = ef.read_records(rec)
            if res.torn_bytes:
                ef.truncate_to(rec, res.good_bytes)
            ep_data = load_episode(rec)
            header = ep_data["header"]
            if header is None:
                self.tally.errors.append(f"{rec}: no readable header, left as is")
                continue
            if ep_data["footer"] is not None:  # died while finalising: finish the job
                self.finalise(d, {"episode": eid, "device": header["device"]}, "")
                continue
            info = header["info"]
            w = ef.EpisodeWriter(rec, self.s.flush_interval, self.s.fsync, self.files,
                                 self.dirty)
            seqs = ep_data["seqs"]
            w.append_map(ef.RECOVERY, {"records": len(res.records), "dropped_bytes": res.torn_bytes,
                                       "problem": res.problem, "samples": int(len(seqs)),
                                       "last_seq": int(seqs[-1]) if len(seqs) else None, "t_wall_ns": time.time_ns()})
            w.flush()
            self.counters["recovered_episodes"] += 1
            self.tally.errors.append(f"recovered episode {eid}: {len(seqs)} samples, {res.torn_bytes} torn bytes dropped")
            st = stream_for(header["device"])
            st.use_info(info)
            st.run = info.get("run")
            ep = Episode(eid, header["device"], d, w, dict(info), int(header["s0"]),
                         received=SeqSet(int(header["s0"]), seqs), interrupted=True)
            stops = [e for e in ep_data["events"] if e.get("event") == "stop"]
            st.max_seq = int(seqs[-1]) if len(seqs) else ep.s0 - 1
            holes = np.setdiff1d(np.arange(ep.s0, st.max_seq + 1), seqs)
            if len(holes):
                cuts = np.flatnonzero(np.diff(holes) != 1)  # the runs of consecutive holes
                for a, b in zip(np.r_[0, cuts + 1], np.r_[cuts, len(holes) - 1]):
                    st.missing.add(int(holes[a]), int(holes[b]))
                request_gap(st, int(holes[0]), int(holes[-1]))
            st.last_rx = time.monotonic()
            ep.resume_deadline = time.monotonic() + self.s.resume_timeout
            st.episode = ep
            self.starts[(ep.device, st.run, ep.s0)] = eid
            self._resume_live(ep, ep_data, st)
            if stops:
                self.stop(st, int(stops[-1]["seq"]))
