"""Episodes: one device's recording from start to stop, its file, and recovery after a crash.

An episode is started by the device's ``start`` event or a control ``start``, ended by ``stop``
(or interrupted: the device restarted or vanished), thrown away by ``discard``. Its samples go to
an append-only ``episode.rec`` (see episode_file); once stopped and nothing within it is still
being fetched, the file gets a footer and is closed, and the finisher thread turns it into a
path (recorder.service.publishing). After a crash (or a stop while recording) the next start finds the
files without a footer, truncates them to their last good record and resumes them.

:class:`Episodes` is one part of :class:`recorder.service.Recorder` (a mixin over the writer
thread's state): it uses the Recorder's ``s``, ``streams``, ``done``, ``counters``, ``errors``,
``_finisher``, ``_safe``, and ``_stream`` / ``_declare_lost`` of recorder.service.streams and
``_finalise`` of recorder.service.publishing. Runs on the writer thread (recovery: before it starts).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field

import numpy as np

from .. import episode_file as ef
from ..finalize import load_episode
from .streams import GapRequest, Stream


MAX_STARTS = 100_000  # episode starts remembered against replays (device, run, first seq)


class SeqSet:
    """The sequence numbers an episode holds, one bit each from the episode's first (``base``)."""

    def __init__(self, base: int, seqs=()):
        self.base, self.bits, self.n = base, bytearray(), 0
        for q in seqs:
            self.add(int(q))

    def add(self, seq: int) -> None:
        i = seq - self.base
        if i < 0:
            raise ValueError("sequence number before the episode")
        byte, bit = i >> 3, 1 << (i & 7)
        if byte >= len(self.bits):
            self.bits.extend(bytes(max(byte + 1 - len(self.bits), len(self.bits), 1024)))
        if not self.bits[byte] & bit:
            self.bits[byte] |= bit
            self.n += 1

    def __contains__(self, seq: int) -> bool:
        i = seq - self.base
        return 0 <= i and (i >> 3) < len(self.bits) and bool(self.bits[i >> 3] & (1 << (i & 7)))

    def __len__(self) -> int:
        return self.n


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
    identity: str = ""  # whose it is, for the finisher's fair queue (recorder.service.identity_of)
    dropped: list = field(default_factory=list)  # [lo, hi] runs not kept while the disk was full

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


def write_summary(d: str, summary: dict) -> None:
    """``<d>/summary.json``, replaced atomically (a crash leaves the old one or the new one)."""
    tmp = os.path.join(d, "summary.json.tmp")
    with open(tmp, "w") as f:
        json.dump(summary, f, indent=1, default=lambda o: o.item() if hasattr(o, "item") else str(o))
    os.replace(tmp, os.path.join(d, "summary.json"))


def read_summary(d: str) -> dict | None:
    try:
        with open(os.path.join(d, "summary.json")) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


class Episodes:
    """Opening, events, stopping, discarding and closing episodes; resuming them after a crash."""

    def _new_episode(self, st: Stream, s0: int, source: str) -> Episode:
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
        w = ef.EpisodeWriter(os.path.join(d, "episode.rec"), self.s.flush_interval, self.s.fsync, self._files)
        w.append_map(ef.HEADER, {"format": "pathmod.episode", "version": 1, "episode": eid, "device": st.device,
                                 "info": st.info, "s0": s0, "recorder": self.s.recorder_id,
                                 "created_wall_ns": time.time_ns(), "source": source})
        ep = Episode(eid, st.device, d, w, dict(st.info), s0, identity=self._identity(st))
        st.episode = ep
        self._starts[(st.device, st.run, s0)] = eid
        if len(self._starts) > MAX_STARTS:
            self._starts.popitem(last=False)
        if self.live.enabled:
            self.live.open(eid, st.info.get("scene", ""), s0, st.info.get("space"))
        # samples that arrived before a late (recovered) start event belong to it
        for seq, raw in list(st.idle):
            if seq >= s0 and seq not in ep.received:
                w.append(ef.SAMPLE, raw, None)
                ep.received.add(seq)
        st.idle.clear()
        return ep

    def _episode_event(self, st: Stream, ep: Episode, ev: str, seq: int, extra: dict, source: str) -> None:
        rec = {"event": ev, "seq": seq, "source": source, "t_wall_ns": time.time_ns()}
        if "label" in extra:
            rec["label"] = str(extra["label"])[:200]
        ep.writer.append_map(ef.EVENT, rec)
        if ev == "stop":
            self._stop_episode(st, seq)
        elif ev == "discard":
            self._discard(st, ep)
        elif ev == "pause":
            ep.paused = True
        elif ev == "resume":
            ep.paused = False
        elif ev == "mark":
            ep.marks += 1

    def _stop_episode(self, st: Stream, s1: int, interrupted: bool = False) -> None:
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
                self._declare_lost(st, pending)
        self._maybe_finish(st, ep)

    def _discard(self, st: Stream, ep: Episode) -> None:
        ep.status = "discarded"
        self.live.drop(ep.id)
        ep.writer.append_map(ef.FOOTER, {"status": "discarded", "t_wall_ns": time.time_ns()})
        try:
            ep.writer.close()
        except OSError as e:  # the footer waits for space; the episode stays discarded
            self._store_failed(e, f"discarding {ep.id}")
            self._unwritten.append(ep)
        if st.episode is ep:
            st.episode = None
        if ep in st.closing:
            st.closing.remove(ep)
        self.done[ep.id] = {**ep.brief(), "status": "discarded"}
        write_summary(ep.dir, self.done[ep.id])

    def _maybe_finish(self, st: Stream, ep: Episode) -> None:
        if ep.status != "closing":
            return
        if st.missing.any_in(ep.s0, ep.s1):
            return
        ep.status = "finalizing"
        st.closing.remove(ep)
        status = "interrupted" if ep.interrupted else "complete"
        # the live repair's tail goes first: the footer's fsync can take tens of ms
        if self.live.close_feed(ep.id):  # its own thread: the path is ready long before the finisher's
            self._live_begin(ep.id)
            self._live_thread.submit(ep.identity, self._safe, self._publish_live, ep.dir, ep.id, ep.info.get("scene"),
                                     (ep.t_stop_ns, ep.t_stopped_ns))
        for lo, hi in ep.dropped:  # what a full disk made us give up, as lost as any gap
            ep.writer.append_map(ef.GAP, {"from": lo, "to": hi, "reason": "disk full"})
        ep.writer.append_map(ef.FOOTER, {"status": status, "s0": ep.s0, "s1": ep.s1, "duplicates": ep.duplicates,
                                         "out_of_order": ep.out_of_order, "recovered": ep.recovered,
                                         "lost": ep.lost, "samples": len(ep.received), "t_wall_ns": time.time_ns()})
        self._unwritten.append(ep)  # listed ("writing") until its footer is on disk
        if self.store_state == "ok":
            self._close_file(ep)

    def _close_file(self, ep: Episode) -> None:
        """The stopped episode's file written out, synced and let go, then finalised; on a full
        disk it stays in ``_unwritten`` (listed) and the writer's tick tries again."""
        try:
            ep.writer.close(sync=True)
        except OSError as e:
            self._store_failed(e, f"closing {ep.id}")
            return
        self.counters["stored"] += ep.writer.samples_flushed
        self._unwritten.remove(ep)
        if ep.status != "discarded":
            self._submit_finalise(ep.dir, ep.brief(), ep.identity)

    def _submit_finalise(self, d: str, brief: dict, identity: str = "") -> None:
        self._finalising[brief["episode"]] = brief
        self._finisher.submit(identity or brief.get("device", ""), self._finalise_job, d, brief, identity,
                              time.monotonic())

    # --- crash recovery --------------------------------------------------------------------
    def _resume_live(self, ep: Episode, ep_data: dict, st: Stream) -> None:
        """A resumed episode gets live repair too: a new repairer is fed what the file holds, in
        sequence order, before the samples still to come (from history or live) follow it."""
        if not self.live.enabled:
            return
        self.live.open(ep.id, ep.info.get("scene", ""), ep.s0, ep.info.get("space"))
        proxy = ep_data["proxy"]
        for k, seq in enumerate(ep_data["seqs"].tolist()):
            m = {"q": ep_data["states"][k], "proxy": proxy[k] if proxy is not None else None}
            self.live.add(ep.id, seq, self.live.state_of(m), st.missing.__contains__)

    def _recover_store(self) -> None:
        """Finished episodes are listed; an episode file without a footer (the recorder died)
        is truncated to its last good record, marked interrupted, and resumed: samples of the
        same device run continue it, and what the recorder missed is fetched from history."""
        for eid in sorted(os.listdir(self.s.store)):
            d = os.path.join(self.s.store, eid)
            rec = os.path.join(d, "episode.rec")
            if os.path.islink(d) or os.path.islink(rec) or os.path.islink(os.path.join(d, "summary.json")):
                # a link planted in the store would have recovery truncate and append to its target
                self._error("rejected", f"store entry {eid!r}: a symbolic link, refused (left as is)")
                continue
            if not os.path.isfile(rec):
                continue
            summ = read_summary(d)
            if summ is not None and summ.get("status") in ("complete", "interrupted", "discarded"):
                self.done[eid] = summ
                continue
            res = ef.read_records(rec)
            if res.torn_bytes:
                ef.truncate_to(rec, res.good_bytes)
            ep_data = load_episode(rec)
            header = ep_data["header"]
            if header is None:
                self.errors.append(f"{rec}: no readable header, left as is")
                continue
            if ep_data["footer"] is not None:  # died while finalising: finish the job
                self._submit_finalise(d, {"episode": eid, "device": header["device"]})
                continue
            info = header["info"]
            w = ef.EpisodeWriter(rec, self.s.flush_interval, self.s.fsync, self._files)
            seqs = ep_data["seqs"]
            w.append_map(ef.RECOVERY, {"records": len(res.records), "dropped_bytes": res.torn_bytes,
                                       "problem": res.problem, "samples": int(len(seqs)),
                                       "last_seq": int(seqs[-1]) if len(seqs) else None, "t_wall_ns": time.time_ns()})
            w.flush()
            self.counters["recovered_episodes"] += 1
            self.errors.append(f"recovered episode {eid}: {len(seqs)} samples, {res.torn_bytes} torn bytes dropped")
            st = self._stream(header["device"])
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
                st.requests.append(GapRequest(int(holes[0]), int(holes[-1]), due=time.monotonic()))
            st.last_rx = time.monotonic()
            ep.resume_deadline = time.monotonic() + self.s.resume_timeout
            st.episode = ep
            self._starts[(ep.device, st.run, ep.s0)] = eid
            self._resume_live(ep, ep_data, st)
            if stops:
                self._stop_episode(st, int(stops[-1]["seq"]))
