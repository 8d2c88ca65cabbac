"""The fuzz targets: every decoder as its callers use it, with valid seeds and a usability check.

``targets()`` names them in the benchmark's table order: the wire protocol's ``request``,
``reply``, ``path-msg`` and ``status`` (services/net/protocol.py ``decode`` then ``fit_states``),
the capture side's ``sample``, ``info``, ``history``, ``control`` and ``repaired``
(services/net/capture.py), the array ``codec`` (pathmod/codec.py), path files (``path-npy``,
``path-msgpack``: pathmod/path.py ``load_path``) and ``episode`` files (recorder/episode_file.py ``read_records``, then
recorder/finalize.py ``load_episode``). A target's ``check`` says what its callers need of an
accepted value: a request pickles for a worker and encodes again; a device's info gives a space
and packs into the episode header; a loaded path saves again.
"""

from __future__ import annotations

import atexit
import functools
import os
import pickle
import random
import shutil
import struct
import tempfile

import msgpack
import numpy as np

from benchmarks.support.fuzz import Target, mutate_bytes, mutate_value

@functools.lru_cache(maxsize=None)
def _scene():
    from pathmod.scenes import load_scene
    return load_scene("narrow")


def _states(n: int = 12) -> np.ndarray:
    return np.ascontiguousarray(_scene().original_path().states[::40][:n])


def _pickles(*values) -> None:
    pickle.dumps(values)  # what the service sends to a worker


def _protocol_targets() -> list[Target]:
    from pathmod.summary import RepairSummary
    from services.net import protocol as P

    def path_msg(meta=None, ts=True):
        s = _states()
        return P.PathMessage(s, "op7-0042", "narrow", _scene().space.describe(),
                             np.arange(len(s), dtype=np.float64) * 0.01 if ts else None,
                             meta if meta is not None else {"operator": "op7", "gaps": [[3, 5]], "k": {"x": [1.5, None]}})

    def req_seeds():
        return [P.encode(P.RepairRequest("9f1c2a7e", "narrow", path_msg(), ["random-walk", "bridge"],
                                         {"random-walk": {"directions": 5, "max_steps": 5}}, ["shortcut"], "strict",
                                         3, 2.5, "path")),
                P.encode(P.RepairRequest("r2", "narrow", path_msg({}, ts=False)))]

    def request(b):
        r = P.decode(b, expect="repair_request")
        P.fit_states(r.path.states, _scene().space, rid=r.request_id)
        return r

    def check_request(r):
        _pickles(r.params, r.path.metadata, r.methods, r.postprocess)
        P.decode(P.encode(r), expect="repair_request")

    metrics = {"length": 3.5, "nodes": 12, "colliding_nodes": 2, "invalid_edges": 3, "components": 2, "connects": False}
    report = {"accepted": True, "strategy": "bridge", "checks": 75, "seconds": 0.1, "strict_valid": True, "reasons": [],
              "postprocess": [{"stage": "shortcut", "applied": True}],
              "attempts": [{"strategy": "bridge", "accepted": True, "reasons": [], "checks": 70, "seconds": 0.1,
                            "segments": [{"index": 1, "kind": "invalid", "lo": 3, "hi": 5, "decision": "modify",
                                          "fixed": True, "note": "ok"}]}]}

    def reply_seeds():
        summary = RepairSummary.from_plain({**report, "before": metrics, "after": {**metrics, "colliding_nodes": 0}})
        return [P.encode(P.RepairReply("9f1c2a7e", "repair-3fa2", path_msg(ts=False), summary,
                                       {"queued": 0.001, "repair": 0.1})),
                P.encode(P.ErrorReply("bad_path", "quaternion at node 3 has norm 2", "9f1c2a7e", "repair-3fa2"))]

    def reply(b):
        r = P.decode(b, expect=("repair_reply", "error"))
        if isinstance(r, P.RepairReply):
            P.fit_states(r.path.states, _scene().space, rid=r.request_id)
        return r

    def check_reply(r):
        _pickles(r)
        P.decode(P.encode(r))

    def path(b):
        m = P.decode(b, expect="path")
        m.states = P.fit_states(m.states, _scene().space)
        return m

    def check_path(m):
        m.to_path(_scene().space)
        check_reply(m)

    def status_seeds():
        return [P.encode(P.StatusReply("repair-3fa2", 2, 1, 0, 16, 118, 3, 0, 0.19, 3605.2, ["narrow", "walls"], True))]

    return [Target("request", request, (P.ProtocolError,), req_seeds, check_request),
            Target("reply", reply, (P.ProtocolError,), reply_seeds, check_reply),
            Target("path-msg", path, (P.ProtocolError,), lambda: [P.encode(path_msg())], check_path),
            Target("status", lambda b: P.decode(b, expect="status"), (P.ProtocolError,), status_seeds, check_reply)]


def _recorder_targets() -> list[Target]:
    from services.net import capture as M
    from services.net import control as C
    from pathmod.summary import RepairSummary
    from services.net import protocol as P

    q = _states(1)[0]

    def sample_seeds():
        return [M.encode_sample("op7", 41, 10 ** 12, 1.7e18, q, 3, [{"event": "start"}, {"event": "mark", "label": "x"}],
                                run=123),
                M.encode_sample("op7", 0, 5, 6, q), M.encode_sample("op7", 1, 5, 6, q, proxy=q)]

    def sample(b):
        m = M.decode_sample(b)
        M.decode_sample(b, dim=len(m["q"]))
        return m

    def check_sample(m):
        assert m["q"].dtype == np.float64 and np.isfinite(m["q"]).all()
        msgpack.packb(m["events"], use_bin_type=True)  # events are stored as records of their own

    def info_seeds():
        i = M.device_info("op7", "narrow", _scene().space.describe(), 1000.0, "scripted", "op7", run=123)
        return [M.pack({"type": "info", **i}), M.pack({"type": "info", **i, "seq": 41})]

    def check_info(m):
        from pathmod.space import space_from_description
        space_from_description(m["space"])
        for k in ("run", "seq"):  # compared with the stream's
            assert m.get(k) is None or type(m[k]) is int, f"{k} is a {type(m[k]).__name__}"
        msgpack.packb(m, use_bin_type=True)  # the episode's header carries it

    def history_seeds():
        return [M.pack({"type": "history", "device": "op7", "samples": [M.encode_sample("op7", i, i, i, q) for i in range(3)]})]

    def history(b):  # what the recorder does with a device's answer to its history query
        out = []
        for raw in M.decode_history(b):
            try:
                out.append(M.decode_sample(raw))
            except M.ProtocolError:
                pass  # counted and skipped, one sample at a time
        return out

    def control_seeds():
        return [M.pack(m) for m in ({"op": "start", "device": "op7"}, {"op": "get", "episode": "op7-1", "states": True},
                                    {"op": "list"}, {"op": "mark", "device": "op7", "label": "here"},
                                    {"op": "export", "episode": "op7-1", "format": "mcap"})]

    def repaired_seeds():
        return [*_protocol_targets()[1].seeds(),
                M.encode_path_message("op7-1", "narrow", _scene().space.describe(), _states(), None, {"gaps": [[1, 2]]})]

    def check_repaired(m):
        if not isinstance(m, P.ErrorReply):
            from pathmod.path import Path
            pm = m.path if isinstance(m, P.RepairReply) else m
            Path(pm.states, _scene().space, pm.metadata).to_msgpack()  # stored as repaired.msgpack

    def feedback_seeds():  # what a teleop loop publishes on .../feedback (pathmod.feedback's result)
        from pathmod.feedback import FeedbackResult
        return [M.encode_feedback("op7", 41, 10 ** 12, FeedbackResult(0.01, np.array([1.0, 0, 0]), d, q, c, 2, 5,
                                                                        np.zeros(6), 0.2, g))
                for d, c, g in ((0.05, True, np.array([0.0, 0, 1, 0.1, 0, 0])), (float("inf"), False, None))]

    def check_feedback(m):
        assert m["proxy"].dtype == np.float64 and np.isfinite(m["proxy"]).all() and np.isfinite(m["pull"]).all()
        assert m["distance"] is None or m["distance"] >= 0
        g = m["gradient"]
        assert g is None or (g.dtype == np.float64 and g.shape == m["pull"].shape and np.isfinite(g).all())

    return [Target("sample", sample, (M.ProtocolError,), sample_seeds, check_sample),
            Target("feedback", M.decode_feedback, (M.ProtocolError,), feedback_seeds, check_feedback),
            Target("info", M.decode_info, (M.ProtocolError,), info_seeds, check_info),
            Target("history", history, (M.ProtocolError,), history_seeds, lambda ms: [check_sample(m) for m in ms]),
            Target("control", C.decode_control, (M.ProtocolError,), control_seeds,
                   lambda m: msgpack.packb(m, use_bin_type=True)),
            Target("repaired", M.decode_repaired, (M.ProtocolError,), repaired_seeds, check_repaired)]


def _file_targets() -> list[Target]:
    from pathmod.codec import CodecError, decode_array, encode_array, unpack_limited
    from pathmod.path import Path, PathError, load_path

    # in memory where there is a tmpfs: an open() on this machine's disk costs milliseconds
    tmp = tempfile.mkdtemp(prefix="pathmod-fuzz-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
    atexit.register(shutil.rmtree, tmp, True)

    def codec(b):
        try:
            m = unpack_limited(b, raw=False)
        except Exception as e:  # the harness's framing, not the decoder under test
            raise CodecError(str(e)) from None
        return decode_array(m, max_bytes=1 << 24)

    def codec_seeds():
        s = _states()
        return [msgpack.packb(encode_array(a), use_bin_type=True)
                for a in (s, s.astype(np.float32), np.arange(5, dtype=np.int64), np.zeros((0, 7)))]

    def loader(ext):
        def load(b):
            os.makedirs(tmp, exist_ok=True)  # (a cleaner of temporary files may have taken it)
            f = os.path.join(tmp, f"p{os.getpid()}{ext}")
            with open(f, "wb") as fh:
                fh.write(b)
            return load_path(f, _scene().space)
        return load

    def npy_seeds():
        import io
        out = []
        for a in (_states(), _states().astype(np.float32), np.zeros((0, 7))):
            buf = io.BytesIO()
            np.save(buf, a)
            out.append(buf.getvalue())
        return out

    def msgpack_seeds():
        return [Path(_states(), _scene().space, {"operator": "op7", "gaps": [[1, 2]]}).to_msgpack(),
                Path(_states(), _scene().space).to_msgpack()]

    def check_path(p):
        assert p.states.dtype == np.float64 and p.states.shape[1] == 7
        p.to_msgpack()  # saving it again works

    return [Target("codec", codec, (CodecError,), codec_seeds),
            Target("path-npy", loader(".npy"), (PathError,), npy_seeds, check_path, structured=False,
                   special=_npy_header_mutation),
            Target("path-msgpack", loader(".msgpack"), (PathError,), msgpack_seeds, check_path),
            _episode_target(tmp)]


def _episode_target(tmp: str) -> Target:
    from recorder import episode_file as ef
    from services.net import capture as M
    from recorder.finalize import load_episode

    def seeds():
        f = os.path.join(tmp, "seed.rec")
        if os.path.exists(f):
            os.unlink(f)
        w = ef.EpisodeWriter(f)
        w.append_map(ef.HEADER, {"format": "pathmod.episode", "version": 1, "episode": "op7-1", "device": "op7",
                                 "info": {"scene": "narrow"}, "s0": 0})
        for i in range(6):
            w.append(ef.SAMPLE, M.encode_sample("op7", i, 1000 * i, 2000 * i, _states(1)[0] + 0.01 * i))
        w.append_map(ef.EVENT, {"event": "mark", "seq": 3, "label": "x"})
        w.append_map(ef.GAP, {"from": 6, "to": 7})
        w.append_map(ef.FOOTER, {"status": "done", "s0": 0, "s1": 5})
        w.close()
        with open(f, "rb") as fh:
            return [fh.read()]

    def load(b):
        os.makedirs(tmp, exist_ok=True)
        f = os.path.join(tmp, f"e{os.getpid()}.rec")
        with open(f, "wb") as fh:
            fh.write(b)
        res = ef.read_records(f)
        # the clean prefix is exactly the frames read, and nothing is lost or invented
        assert b"".join(ef.frame(k, p) for k, p in res.records) == b[:res.good_bytes]
        assert res.good_bytes + res.torn_bytes == len(b)
        return load_episode(f)

    def check(ep):
        for k in ("header", "footer"):
            assert ep[k] is None or isinstance(ep[k], dict), f"{k} is a {type(ep[k]).__name__}"
        for k in ("events", "gaps", "recoveries"):
            assert all(isinstance(x, dict) for x in ep[k]), f"{k} holds a non-map"
        assert ep["states"].ndim == 2 and len(ep["states"]) == len(ep["seqs"])

    return Target("episode", load, (ValueError,), seeds, check, structured=False, special=reframe)


@functools.lru_cache(maxsize=None)
def targets() -> dict[str, Target]:
    """Every decoder, by name (the order of the benchmark's table)."""
    return {t.name: t for t in (*_protocol_targets(), *_recorder_targets(), *_file_targets())}


def _npy_header_mutation(rnd: random.Random, seed: bytes) -> bytes:
    """A well-formed .npy header that lies (shape, dtype, order) over the seed's data."""
    descr = rnd.choice(["<f8", "<f4", "|O", "<U10", "V8", "<c16", "[('a', '<f8')]", "<i8", "|b1", "bogus"])
    shape = rnd.choice(["(20, 7)", "(2**62, 7)", "(4611686018427387904, 7)", "(-1, 7)", "(0, 7)", "()", "(140,)",
                        "(20, 7, 1)", "(1e3, 7)", "(99999999999, 99999999999)"])
    descr_s = descr if descr.startswith("[") else repr(descr)
    header = f"{{'descr': {descr_s}, 'fortran_order': {rnd.choice(['False', 'True', '1'])}, 'shape': {shape}, }}"
    header = header.ljust(118) + "\n"
    data = seed[128:]
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode() + data[: rnd.randrange(len(data) + 1)]




def reframe(rnd: random.Random, data: bytes) -> bytes:
    """An episode file whose frames are intact (right checksums) but one payload is mutated: what a
    reader sees from a buggy or hostile writer, past the checksum."""
    from recorder import episode_file as ef
    recs = ef.parse_records(data).records
    if not recs:
        return data
    i = rnd.randrange(len(recs))
    k, p = recs[i]
    try:
        v = mutate_value(rnd, msgpack.unpackb(p, raw=False), 1)
        p = msgpack.packb(v, use_bin_type=True)
    except (ValueError, TypeError, OverflowError):
        p = mutate_bytes(rnd, p)
    recs[i] = (k, p)
    return b"".join(ef.frame(k, p) for k, p in recs)
