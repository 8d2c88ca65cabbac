"""Publishing: a closed episode becomes a path, goes to the repair service, and its answer is stored.

Runs on the *finisher* thread (reading a long episode back must not delay other devices' writes):
the episode file is read back and turned into a path (recorder.finalize), stored as
``recorded.msgpack`` / ``recorded.npy`` with ``summary.json`` (and, when the device sent the
feedback's proxy stream, ``proxy.msgpack`` / ``proxy.npy`` beside it), and the one chosen by
``repair_source`` (the proxy by default, when there is one) is published on ``paths/<id>``.
Until the repair service answers on ``repaired/<id>`` the path is re-published every
``republish_interval`` seconds, ``republish_count`` times; the answer is checked against the
recorded path and stored as ``repaired.msgpack`` / ``repaired.npy`` (or, when the repair failed,
as ``repair_error`` in the summary).

:class:`Publisher` owns the threads this runs on (the finishers, fair per identity, and the
live results' own) and is handed everything else it touches in its constructor.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from typing import Callable

from services.net import capture as messages
from services.net.keys import Keys, digest
from services.net.protocol import ErrorReply, RepairReply

from ..episode_file import read_summary, write_summary
from ..finalize import episode_path, load_episode, proxy_path
from .episodes import Catalogue, Episode
from .fair import FairPool
from .live import PHASES

LIVE_YIELD_S = 1.0  # the longest the finisher waits for an episode's own live repair (from its stop)
WRITER_FIRST_S = 1.0  # the longest a finisher's job waits for the writer to catch up with its queue


def _sync(filename: str) -> None:
    """fsync a closed episode file (the writer closes it unsynced: recorder.service.episodes)."""
    fd = os.open(filename, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Publisher:
    """Finalising closed episodes into paths, publishing them, storing the repair's answer.

    Given: ``settings`` (store, spacing, publish, repair_source, republish_*, recorder_id,
    finishers), ``session`` and ``keys`` (puts on ``paths/<id>`` and ``repaired/<id>``),
    ``scenes`` (the scene registry: resolutions, limits), ``catalogue`` (``done`` and
    ``finalising`` written), ``tally``, ``store`` (the store's health: told of a failed write,
    read before a retry), ``live`` (the live repairs' results, read) and ``guard`` (runs each job).
    Owns: the finisher and live-result pools, the summary files' lock, the nonces and request ids
    of what it published, the re-publishing schedule and the finalisings to retry."""

    def __init__(self, settings, session, keys, scenes, catalogue: Catalogue, tally, store, live, guard,
                 writer_behind: Callable[[], bool] = lambda: False):
        self.s, self.session, self.keys, self.scenes, self.catalogue = settings, session, keys, scenes, catalogue
        self.done = catalogue.done
        self.tally, self.counters, self.store, self.live, self.guard = tally, tally.counters, store, live, guard
        self.writer_behind = writer_behind
        # finalising closed episodes and storing repairs, fair per identity (recorder.service.fair)
        self.finisher = FairPool(settings.finishers, "recorder-finish", pause=self._let_the_writer_catch_up)
        # live repair results, fair per identity too
        self._live_pool = FairPool(2, "recorder-live", pause=self._let_the_writer_catch_up)
        self.live_service = f"live:{settings.recorder_id}"  # the service name of its repaired paths
        self._summary_lock = threading.Lock()  # summary.json: the finisher and the live thread
        self._live_fields: dict[str, dict] = {}  # live repair fields waiting for the finisher's summary
        self._live_done: dict[str, threading.Event] = {}  # episode id -> set once its live result is published
        self._live_whose: dict[str, tuple] = {}  # episode id -> (identity, until when others yield to it)
        self._refinalise: queue.SimpleQueue = queue.SimpleQueue()  # (dir, brief, identity): failed on the store
        self._pending_publish: dict[str, list] = {}  # path id -> [next time, count left]
        self._nonces: dict[str, str] = {}  # path id -> the nonce its published path carries
        self._asked: dict[str, set] = {}  # path id -> request ids of the repairs this recorder asked for
        self._answered: dict[str, dict] = {}  # path id -> {request id: digest of the one reply accepted}
        self._timed_q: queue.Queue | None = None

    def _let_the_writer_catch_up(self) -> None:
        """Before each job: wait (at most ``WRITER_FIRST_S``) while the writer has samples
        queued. These threads share its GIL: 200 short episodes' finalisings and live results
        made each of its system calls wait ~1 ms for it, and 400 messages took it 1.1 s to read
        while another operator's samples waited behind them (issue 23)."""
        t_end = time.monotonic() + WRITER_FIRST_S
        while self.writer_behind() and time.monotonic() < t_end:
            time.sleep(0.002)

    # --- what the other parts hand over ------------------------------------------------------
    def finalise_later(self, d: str, brief: dict, identity: str = "") -> None:
        """A closed episode's file (``d``), to be finalised on a finisher thread; listed as
        finalizing until its summary is written."""
        self.catalogue.finalising[brief["episode"]] = brief
        self.finisher.submit(identity or brief.get("device", ""), self.guard.job, self._finalise_job, d, brief,
                             identity, time.monotonic())

    def publish_live_later(self, ep: Episode) -> None:
        """The episode's live repair has its last sample: its result is stored and published on
        the live thread (the path is ready long before the finisher's)."""
        self._live_done[ep.id] = threading.Event()
        self._live_whose[ep.id] = (ep.identity, time.monotonic() + LIVE_YIELD_S)
        self._live_pool.submit(ep.identity, self.guard.job, self._publish_live, ep.dir, ep.id, ep.info.get("scene"),
                               (ep.t_stop_ns, ep.t_stopped_ns))

    def repaired_later(self, key: str, payload: bytes) -> None:
        """A message on ``repaired/<id>`` (a zenoh callback): checked and stored by a finisher."""
        self.finisher.submit("repaired", self.guard.job, self._on_repaired, key, payload)

    def tick(self, now: float) -> None:
        """On the writer's tick: finalisings that failed on the store again once it is writable,
        and the re-publishings that are due."""
        while self.store.state == "ok" and not self._refinalise.empty():
            self.finalise_later(*self._refinalise.get_nowait())
        self._republish_due(now)

    def queued(self) -> int:
        return self.finisher.queued()

    def close(self) -> int:
        """Drop what has not started (a stop under a backlog is prompt: every episode whose
        finalising was dropped has its footer on disk, so the next start finalises it); returns
        how many were dropped."""
        dropped = self.finisher.shutdown(cancel=True)
        self._live_pool.shutdown(cancel=True)
        return dropped

    def _spacing(self, scene_name: str):
        sp = self.s.spacing
        if sp == "auto":
            # through the registry the repair service uses: a name, never a file (docs/security.md)
            try:
                return self.scenes.get(scene_name).resolution
            except Exception as e:
                self.tally.errors.append(f"scene {scene_name!r}: {e}: path not resampled")
                return None
        return float(sp) if sp else None

    # the finisher (seconds of Python for a long episode) yields to the episode's own live result:
    # sharing the GIL with its hand-off would add tens of ms to repair_ready_ms. Only its own, and
    # at most LIVE_YIELD_S from when it was queued: waiting for *every* pending live result (as
    # this did) made each of a flood's 200 finalisings wait up to 2 s (issue 23)
    def _live_end(self, eid: str) -> None:
        self._live_whose.pop(eid, None)
        ev = self._live_done.pop(eid, None)
        if ev is not None:
            ev.set()

    def _yield_to_others_live(self, identity: str) -> None:
        """Before a finalising: wait while another identity's live result is pending, each up to
        LIVE_YIELD_S from its stop. The finishers and the live worker share the machine's cores:
        another session's 200 short episodes, finalised while an operator's tail was repaired,
        took up to 3x its repair_ready_ms alone (the worker's finish ran ~80% of its wall
        time off-CPU, issue 23). A few ms per live result, only while one is out."""
        for eid, (who, until) in list(self._live_whose.items()):
            ev = self._live_done.get(eid)
            if who != identity and ev is not None:
                ev.wait(max(0.0, until - time.monotonic()))

    def _finalise_job(self, d: str, brief: dict, identity: str, t_queued: float) -> None:
        """On a finisher thread: finalise, or on a store error (a full disk) queue it again for
        when the store is writable (it stays listed as finalizing meanwhile)."""
        eid = brief["episode"]
        self._yield_to_others_live(identity)
        try:
            _sync(os.path.join(d, "episode.rec"))  # its footer on disk before anything is made of it
            ev = self._live_done.get(eid)
            if ev is not None:
                ev.wait(max(0.0, t_queued + LIVE_YIELD_S - time.monotonic()))
            self._finalise(d, brief)
        except OSError as e:
            self.store.failed(e, f"finalising {eid}")
            self._refinalise.put((d, brief, identity))
            return
        except Exception as e:
            self.tally.error("internal_errors", f"finalising {eid}: {type(e).__name__}: {e}")
            import traceback
            traceback.print_exc()
        self.catalogue.finalising.pop(eid, None)

    def _finalise(self, d: str, brief: dict) -> None:
        ep = load_episode(os.path.join(d, "episode.rec"))
        info = (ep["header"] or {}).get("info") or {}
        path, meta = episode_path(ep, self._spacing(info.get("scene", "")))
        path.save(os.path.join(d, "recorded.msgpack"))
        path.save(os.path.join(d, "recorded.npy"))
        proxy = proxy_path(ep, meta)
        if proxy is not None:
            proxy.save(os.path.join(d, "proxy.msgpack"))
            proxy.save(os.path.join(d, "proxy.npy"))
        source = "proxy.msgpack" if proxy is not None and self.s.repair_source == "proxy" else "recorded.msgpack"
        status = "interrupted" if meta["interrupted"] else "complete"
        skipped = self.live.skipped.pop(meta["episode"], None)  # too short to be worth a live repairer
        live = {"live_repair": {"stream": self.live.stream, "skipped": skipped}} if skipped else {}
        with self._summary_lock:  # the live repair's thread may be adding its fields
            summary = {**brief, **meta, **live, "status": status, "recorded": "recorded.msgpack",
                       "proxy": "proxy.msgpack" if proxy is not None else None,
                       "proxy_nodes": len(proxy) if proxy is not None else None,
                       "repair_source": source, "repaired": None, **self._live_fields.pop(meta["episode"], {})}
            write_summary(d, summary)
            self.done[meta["episode"]] = summary
        if self.s.publish and len(path) >= 2:
            self._publish(meta["episode"], proxy if source == "proxy.msgpack" else path)
            self._pending_publish[meta["episode"]] = [time.monotonic() + self.s.republish_interval, self.s.republish_count]
        if summary.get("live_repaired"):  # the live repair's, until the service answers
            self._store_timed(d, meta["episode"], info.get("scene", ""), ep)

    def _store_timed(self, d: str, pid: str, scene_name: str, ep: dict | None = None) -> None:
        """The timed repair (recorder.timed) beside the repaired path, with the scene's limits,
        made by a child process at low priority (a minute's episode takes about a second of
        numpy and TOPP-RA: in this process it would hold the GIL the writer needs), one at a
        time; what went wrong, if anything, is a summary field (the repaired path stays as is)."""
        if self._timed_q is None:
            self._timed_q = queue.Queue()
            threading.Thread(target=self._timed_loop, name="recorder-timed", daemon=True).start()
        try:
            scene = self.scenes.get(scene_name)
            # its file (the child has no scene directory) with the reference's options: the
            # agents of a two-arm device (without them: "name the agent", no timed repair)
            options = scene.ref[len(scene.name):] if scene.ref.startswith(scene.name) else ""
            self._timed_q.put((d, pid, (scene.source or scene.name) + options))
        except Exception as e:
            self._merge_summary(d, pid, {"timed_error": f"{type(e).__name__}: {e}"})

    def _timed_loop(self) -> None:
        import json
        import subprocess
        import sys
        while True:
            d, pid, scene_ref = self._timed_q.get()
            try:
                r = subprocess.run([sys.executable, "-m", "recorder.timed", d, scene_ref], capture_output=True, text=True,
                                   timeout=300, preexec_fn=lambda: os.nice(10))
                lines = r.stdout.strip().splitlines()
                fields = json.loads(lines[-1]) if lines else {"timed_error": (r.stderr.strip().splitlines() or ["failed"])[-1]}
            except (subprocess.TimeoutExpired, OSError, ValueError) as e:
                fields = {"timed_error": f"{type(e).__name__}: {e}"}
            try:
                self._merge_summary(d, pid, fields)
            except OSError:
                pass  # the episode's folder is gone (discarded): nothing to add to

    def _publish_live(self, d: str, pid: str, scene: str, stamps: tuple) -> None:
        """On the live thread, at stop: the live repair's result (recorder.service.live), stored as
        ``live_repaired.msgpack`` / ``.npy`` and published on ``repaired/<id>``; its fields go into
        the summary (now, or when the finisher writes it)."""
        try:
            self._publish_live_result(d, pid, scene, stamps)
        finally:
            self._live_end(pid)

    def _publish_live_result(self, d: str, pid: str, scene: str, stamps: tuple) -> None:
        res = self.live.result(pid)
        t_got = time.monotonic_ns()
        if res is None:
            return
        if "error" in res or res.get("space") is None:
            err = res.get("error", "no space")
            self._add_live_fields(d, pid, {"live_repair": {"stream": self.live.stream, "error": err}, "live_error": err})
            return
        from pathmod.path import Path
        from pathmod.space import space_from_description
        s = res["summary"]
        info = {"stream": self.live.stream, "accepted": res["accepted"], "strict_valid": s["strict_valid"],
                "reasons": s["reasons"][:10], "nodes_in": s["nodes_in"], "nodes": s["nodes_out"], "length": s["length"],
                "stretches": len(s["stretches"]), "stream_s": s["stream_seconds"], "finish_ms": 1e3 * s["finish_seconds"],
                # the work bound's effect (pathmod.streaming work_per_node): checks, and polishes skipped
                "checks": s.get("checks"), "string_pulling": s.get("string_pulling")}
        path = Path(res["states"], space_from_description(res["space"]),
                    {"episode": pid, "repair": "streaming", **{k: info[k] for k in ("stream", "accepted", "strict_valid")}})
        path.save(os.path.join(d, "live_repaired.msgpack"))
        path.save(os.path.join(d, "live_repaired.npy"))
        t_saved = time.monotonic_ns()
        if self.s.publish and len(path):
            import zenoh
            from pathmod.summary import RepairSummary
            msg = messages.encode_live_repaired(pid, scene or "", path, RepairSummary.from_plain(res["repair_summary"]),
                                                self.live_service)
            self.session.put(self.keys.repaired(pid), msg, congestion_control=zenoh.CongestionControl.BLOCK)
        t_pub = time.monotonic_ns()
        out = {"live_repair": info, "live_repaired": "live_repaired.msgpack"}
        t_stop, t_stopped = stamps
        if t_stop is not None:  # from the stop (the device's stamp, same machine clock) to written and published
            out["repair_ready_ms"] = (t_pub - t_stop) / 1e6
            # where that time went, phase by phase (they add up to repair_ready_ms)
            marks = [t_stop, t_stopped, res.get("t_close_ns"), res.get("t_in_ns"), res.get("t_out_ns"),
                     res.get("t_read_ns"), t_got, t_saved, t_pub]
            if None not in marks:
                info["phases_ms"] = {k: (b - a) / 1e6 for k, a, b in zip(PHASES, marks[:-1], marks[1:])}
        if res.get("finish_cpu_ns") is not None:
            info["finish_cpu_ms"] = res["finish_cpu_ns"] / 1e6
        self.counters["live_repaired"] += 1
        self._add_live_fields(d, pid, out)

    def _add_live_fields(self, d: str, pid: str, fields: dict) -> None:
        with self._summary_lock:
            if pid not in self.done:  # the finisher has not written the summary yet: it will add them
                self._live_fields[pid] = fields
                return
        self._merge_summary(d, pid, fields)

    def _publish(self, pid: str, path) -> None:
        # a nonce per episode makes the repair service's request id for this message
        # ("auto:<id>:<digest of the message>", services/repair_service.py) unguessable before
        # the path is published; only a reply echoing it is stored (one nonce per episode: a
        # re-published path is the same message, so the service's reply cache answers it)
        nonce = self._nonces.setdefault(pid, os.urandom(12).hex())
        msg = messages.encode_path_message(pid, path.metadata.get("scene") or "", path.space.describe(), path.states,
                                           None, {**path.metadata, "request_nonce": nonce})
        self._asked.setdefault(pid, set()).add(f"auto:{pid}:{digest(msg).hex()}")
        import zenoh
        self.session.put(self.keys.paths(pid), msg, congestion_control=zenoh.CongestionControl.BLOCK)
        self.counters["published"] += 1

    def _republish_due(self, now: float) -> None:
        """On the writer's tick: hand the paths whose re-publishing is due to the finisher."""
        for pid, (due, left) in list(self._pending_publish.items()):
            if now >= due:
                if left <= 0:
                    del self._pending_publish[pid]
                else:
                    self._pending_publish[pid] = [now + self.s.republish_interval, left - 1]
                    self.finisher.submit("republish", self.guard.job, self._republish, pid)

    def _republish(self, pid: str) -> None:
        summ = self.done.get(pid)
        if not summ or summ.get("repaired") or summ.get("repair_error"):
            self._pending_publish.pop(pid, None)
            return
        from pathmod.path import Path
        with open(os.path.join(self.s.store, pid, summ.get("repair_source") or "recorded.msgpack"), "rb") as f:
            self._publish(pid, Path.from_msgpack(f.read()))

    def _on_repaired(self, key: str, payload: bytes) -> None:
        pid = Keys.chunk(key)
        try:
            m = messages.decode_repaired(payload)
        except messages.ProtocolError as e:
            self.tally.error("rejected", f"repaired {pid}: {e}")
            return
        if isinstance(m, RepairReply) and m.service == self.live_service:
            return  # this recorder's own live repair, stored when it was published
        d = os.path.join(self.s.store, pid)
        summ = self.done.get(pid) or read_summary(d)
        if summ is None or not os.path.exists(os.path.join(d, "recorded.msgpack")):
            self.tally.error("rejected", f"repaired path for unknown episode {pid!r}")
            return
        rid = getattr(m, "request_id", None)
        first = self._answered.get(pid, {}).get(rid)
        if first is not None and first != digest(payload):
            # a second, different answer to one request: on an open router either may be the forged
            # one (a sniffer of paths/<id> computes the request id, and can answer before the
            # service does); the first stays, and the episode says it was contested (issue 23)
            self.counters["conflicting"] += 1
            self._merge_summary(d, pid, {"repair_conflict": f"request {rid} was answered twice with different "
                                         "results; the first is kept, and on an open router either may be "
                                         "forged (docs/security.md)"})
        if rid is None or rid not in self._asked.get(pid, ()) or first is not None:
            # (or one already answered: a forged reply reusing an id seen in clear, sent after the
            # genuine one, replaced repaired.npy before: issue 23)
            # a bare path, or an answer to nothing this recorder asked (attack 5 of issue #12)
            self.tally.error("unrequested", f"repaired {pid}: not an answer to a request of this recorder "
                                            f"(request id {rid!r}): ignored")
            return
        self._pending_publish.pop(pid, None)
        self._answered.setdefault(pid, {})[rid] = digest(payload)  # one accepted reply per request id
        if isinstance(m, ErrorReply):
            self.tally.errors.append(f"repair of {pid} failed: {m.code}: {m.message}")
            self._merge_summary(d, pid, {"repair_error": f"{m.code}: {m.message}"})
            return
        from pathmod.path import Path
        source = summ.get("repair_source") or "recorded.msgpack"
        with open(os.path.join(d, source), "rb") as f:
            rec = Path.from_msgpack(f.read())
        reply = m if isinstance(m, RepairReply) else None
        pm = reply.path if reply is not None else m
        if pm.states.shape[1:] != (rec.space.dim,):
            self.tally.error("rejected", f"repaired {pid}: states of dimension {pm.states.shape[1:]} for a {rec.space.dim}-D space")
            return
        meta = {**pm.metadata, "episode": pid, "repaired_from": source}
        if reply is not None:
            s = reply.summary
            meta.update({"accepted": s.accepted, "before": s.before.as_dict(), "service": reply.service})
            if s.after is not None:
                meta["after"] = s.after.as_dict()
        rp = Path(pm.states, rec.space, meta)
        rp.save(os.path.join(d, "repaired.msgpack"))
        rp.save(os.path.join(d, "repaired.npy"))
        self._merge_summary(d, pid, {"repaired": "repaired.msgpack", "repaired_nodes": len(rp),
                                     "repair_accepted": reply.accepted if reply else None})
        self.counters["repaired"] += 1
        self._store_timed(d, pid, summ.get("scene") or "")

    def _merge_summary(self, d: str, pid: str, fields: dict) -> None:
        """Add ``fields`` to an episode's summary (the finisher and the live thread both write it)."""
        with self._summary_lock:
            summ = {**(self.done.get(pid) or read_summary(d) or {}), **fields}
            write_summary(d, summ)
            self.done[pid] = summ
