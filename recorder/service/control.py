"""Control: the requests on ``recorder/<id>/control`` (list, get, export, start, stop, pause,
resume, mark, discard), answered by the writer thread in order with the samples, so "stop" means
"after the last sample seen". Bad requests get one error reply and are counted in ``bad_control``.

:class:`Control` runs on the writer thread (exports on their own queue); what it may touch is
in its constructor.
"""

from __future__ import annotations

import os
import time

from services.net import capture as messages
from services.net.control import check_control_key, decode_control
from services.net.keys import check_id
from services.net.protocol import ErrorReply, ProtocolError, encode

from .. import episode_file as ef
from ..episode_file import read_summary
from .episodes import Catalogue, EpisodeBook
from .fair import FairPool, identity_of
from .store import MAX_EXPORTS, store_code
from .table import Stream


class Control:
    """One handler per op (``_op_<name>``); the episode events share one. Given: ``settings``
    (recorder_id, store, identity), ``keys``, ``streams`` (device -> Stream: read), ``book``
    (episodes started, events, the active ones listed), ``catalogue`` (the finished ones: read),
    ``tally`` and ``store`` (the store's health: told of a failed write). Owns: the exports'
    queue (one thread, fair per identity)."""

    def __init__(self, settings, keys, streams: dict, book: EpisodeBook, catalogue: Catalogue, tally, store):
        self.s, self.keys, self.streams, self.book, self.catalogue = settings, keys, streams, book, catalogue
        self.tally, self.store = tally, store
        # exports have their own queue (minutes of samples take seconds), a few queued per identity
        self.exports = FairPool(1, "recorder-export", max_queued=MAX_EXPORTS)

    def close(self) -> int:
        return self.exports.shutdown(cancel=True)

    def on_control(self, query, *_):
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            req = decode_control(payload)
            check_control_key(query.key_expr, self.keys.recorder(self.s.recorder_id, "control"), req)
            handler = getattr(self, f"_op_{req['op']}", None) or self._op_episode_event
            reply = handler(req, query)
        except ProtocolError as e:
            self._reject_control(query, e.code, e.message)
            return
        except messages.ProtocolError as e:
            self._reject_control(query, e.code, str(e))
            return
        except OSError as e:  # the store: a full disk, no descriptors left
            self.store.failed(e, f"control {getattr(query, 'key_expr', '')}")
            self._reject_control(query, store_code(e), f"store: {e.strerror or e}")
            return
        except (ValueError, KeyError) as e:  # a bad id (KeyExprError) or a missing field
            self._reject_control(query, "invalid_field", str(e) if not isinstance(e, KeyError) else f"unknown {e}")
            return
        if reply is not None:  # None: answered later, by the finisher thread
            query.reply(query.key_expr, messages.pack({"type": "control_reply", "ok": True, **reply}))

    def _reject_control(self, query, code: str, msg: str) -> None:
        """The network's one error reply (``services.net.protocol.ErrorReply``), as the repair service sends it."""
        self.tally.error("bad_control", f"control: {msg}")
        query.reply(query.key_expr, encode(ErrorReply(code, msg, None, self.s.recorder_id)))

    def _active(self) -> list[dict]:
        """The active briefs, less any episode finished meanwhile: the finisher files an episode
        under done before it leaves finalising, and a reply that met it in both showed it twice
        (list) or as finalising without its states (get, seen in CI)."""
        briefs = self.book.active_briefs()
        done = self.catalogue.done
        return [b for b in briefs if b["episode"] not in done]

    def _op_list(self, req, query) -> dict:
        eps = self._active()
        shown = ("episode", "device", "status", "samples", "lost", "scene", "repaired", "interrupted", "repair_ready_ms",
                 "live_repaired", "live_error")
        return {"episodes": eps + [{k: v for k, v in s.items() if k in shown} for s in list(self.catalogue.done.values())]}

    def _op_get(self, req, query) -> dict:
        eid = check_id(req["episode"], "episode id")
        s = self.catalogue.done.get(eid)
        if s is None:
            for b in self._active():
                if b["episode"] == eid:
                    return {"episode": b}
            s = self.catalogue.done.get(eid) or read_summary(os.path.join(self.s.store, eid))
        if s is None:
            raise ProtocolError("not_found", f"no episode {eid!r}")
        out = {"episode": s, "dir": eid}  # relative to the store: replies never disclose its path
        if req.get("states"):
            from pathmod.codec import encode_array
            from pathmod.path import Path
            for which in ("recorded", "repaired"):
                f = os.path.join(self.s.store, eid, f"{which}.msgpack")
                if os.path.exists(f):
                    with open(f, "rb") as fh:
                        out[which] = encode_array(Path.from_msgpack(fh.read()).states)
        return out

    def _op_export(self, req, query) -> None:
        from ..export import EXPORTERS, export_episode
        eid = check_id(req["episode"], "episode id")
        d = os.path.join(self.s.store, eid)
        if not os.path.isfile(os.path.join(d, "episode.rec")):
            raise ProtocolError("not_found", f"no episode {eid!r}")
        fmt = req.get("format", "mcap")
        if fmt not in EXPORTERS:
            raise ValueError(f"unknown export format {fmt!r} ({', '.join(EXPORTERS)})")

        def job():  # minutes of samples take seconds to export: never on the writer thread
            try:
                f = export_episode(os.path.join(d, "episode.rec"), os.path.join(d, f"{eid}.ros2.mcap" if fmt == "mcap-ros2" else f"{eid}.{fmt}"), fmt)
                query.reply(query.key_expr, messages.pack({"type": "control_reply", "ok": True,
                                                           "file": os.path.relpath(f, self.s.store)}))
            except OSError as e:
                self._reject_control(query, store_code(e), f"export failed: {e.strerror or e}")
            except Exception as e:
                self._reject_control(query, "internal", f"export failed: {type(e).__name__}: {e}")
        # exports have their own queue (one thread), a few per identity: twenty exports by one
        # operator delayed another's episode by 27 s when they shared the finisher (issue 23)
        who = (read_summary(d) or {}).get("device") or eid
        st = self.streams.get(who)
        if not self.exports.submit(identity_of(self.s.identity, who, st.source if st is not None else None), job):
            raise ProtocolError("busy", f"{MAX_EXPORTS} exports already queued for this identity; try again later")
        return None

    def _device_stream(self, req) -> Stream:
        dev = check_id(req["device"], "device id")
        st = self.streams.get(dev)
        if st is None or st.info is None:
            raise ProtocolError("not_found", f"unknown device {dev!r} (no samples or info from it yet)")
        return st

    def _op_start(self, req, query) -> dict:
        st = self._device_stream(req)
        if st.episode is not None:
            raise ProtocolError("invalid_state", f"device {st.device!r} is already recording episode {st.episode.id}")
        ep = self.book.new_episode(st, st.max_seq + 1, source="control")  # from the next sample on
        ep.writer.append_map(ef.EVENT, {"event": "start", "seq": ep.s0, "source": "control", "t_wall_ns": time.time_ns()})
        return {"episode": ep.id, "s0": ep.s0}

    def _op_episode_event(self, req, query) -> dict:
        """stop, pause, resume, mark, discard: at the last sample seen from the device."""
        st = self._device_stream(req)
        ep, op = st.episode, req["op"]
        if ep is None:
            raise ProtocolError("invalid_state", f"device {st.device!r} has no episode recording")
        if op == "pause" and ep.paused or op == "resume" and not ep.paused:
            raise ProtocolError("invalid_state", f"episode {ep.id} is already {'paused' if ep.paused else 'recording'}")
        extra = {"label": req["label"]} if "label" in req else {}
        self.book.event(st, ep, op, st.max_seq, extra, source="control")
        return {"episode": ep.id, "seq": st.max_seq}
