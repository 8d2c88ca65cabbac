"""Wire protocol: every message type round-trips; every malformed input is a ProtocolError with
the documented code (never another exception)."""

import msgpack
import numpy as np
import pytest

from pathmod.codec import encode_array
from pathmod.metrics import PathMetrics
from pathmod.scenes import load_scene
from pathmod.summary import RepairSummary
from services.net.keys import Keys, KeyExprError, check_id
from services.net.protocol import (ERROR_CODES, VERSION, ErrorReply, Limits, PathMessage, ProtocolError, RepairReply,
                               RepairRequest, StatusReply, decode, encode, fit_states)


@pytest.fixture(scope="module")
def narrow():
    return load_scene("narrow")


def _path_msg(n=5, d=7, **kw):
    q = np.zeros((n, d))
    q[:, 0] = np.linspace(0, 1, n)
    if d == 7:
        q[:, 3] = 1.0
    return PathMessage(q, **kw)


def _request(**kw):
    base = dict(request_id="r1", scene="narrow", path=_path_msg(), methods=["random-walk"],
                params={"random-walk": {"directions": 3}}, postprocess=[], seed=4, time_budget=1.5, query="path")
    base.update(kw)
    return RepairRequest(**base)


def _raw(req: RepairRequest) -> dict:
    return msgpack.unpackb(encode(req), raw=False)


def _code(data, **kw) -> str:
    with pytest.raises(ProtocolError) as e:
        decode(data, **kw)
    assert e.value.code in ERROR_CODES
    return e.value.code


# --- round trips -------------------------------------------------------------------------
def test_path_message_round_trip_keeps_everything(narrow):
    p = narrow.original_path()
    ts = np.linspace(0, 5, len(p))
    m = PathMessage.from_path(p, path_id="op-1", scene="narrow", timestamps=ts)
    m.metadata["operator"] = "ana"
    back = decode(encode(m))
    assert isinstance(back, PathMessage)
    assert np.array_equal(back.states, p.states) and back.states.dtype == np.float64
    assert np.array_equal(back.timestamps, ts)
    assert (back.path_id, back.scene, back.metadata["operator"]) == ("op-1", "narrow", "ana")
    assert back.space == p.space.describe()
    assert back.to_path(narrow.space).length() == pytest.approx(p.length())


def test_empty_path_round_trips():
    back = decode(encode(PathMessage(np.zeros((0, 7)))))
    assert back.states.shape == (0, 7) and back.timestamps is None and back.metadata == {}


def test_repair_request_round_trip():
    req = _request()
    back = decode(encode(req))
    assert isinstance(back, RepairRequest)
    assert (back.request_id, back.scene, back.methods, back.params, back.postprocess, back.seed, back.time_budget,
            back.query) == ("r1", "narrow", ["random-walk"], {"random-walk": {"directions": 3}}, [], 4, 1.5, "path")
    assert np.array_equal(back.path.states, req.path.states)


def test_repair_request_defaults_round_trip():
    req = RepairRequest("r2", "walls", _path_msg())
    back = decode(encode(req))
    assert (back.methods, back.postprocess, back.time_budget, back.seed, back.query, back.params) == \
        (None, None, None, 0, "scene", {})


def test_repair_reply_round_trip_with_numpy_values_in_report():
    report = {"accepted": True, "strategy": "random-walk", "checks": np.int64(12), "seconds": np.float64(0.5),
              "attempts": [{"strategy": "random-walk", "segments": [{"lo": np.int64(3), "hi": 7, "fixed": True}]}],
              "postprocess": []}
    before = {"length": 2.0, "nodes": 5, "colliding_nodes": 1, "invalid_edges": 2, "components": 2, "connects": False}
    after = dict(before, colliding_nodes=0, invalid_edges=0, components=1, connects=True)
    summary = RepairSummary(True, "random-walk", PathMetrics(**before), PathMetrics(**after), True, np.int64(12),
                            np.float64(0.5), (), tuple(report["attempts"]), ())
    rep = RepairReply("r1", "svc", _path_msg(path_id="p1"), summary, {"repair": 0.4})
    back = decode(encode(rep))
    assert isinstance(back, RepairReply) and back.accepted
    assert back.summary.attempts[0]["segments"][0]["lo"] == 3 and back.summary.checks == 12
    assert back.summary.after.as_dict() == after and back.summary.before.as_dict() == before
    assert back.summary == RepairSummary.from_plain(summary.to_plain())
    assert back.path.path_id == "p1" and back.timings == {"repair": 0.4}


def test_repair_summary_from_plain_rejects_bad_fields():
    good = RepairSummary(False, None, PathMetrics(1.0, 2, 1, 1, 2, False), None, None, 3, 0.1).to_plain()
    assert RepairSummary.from_plain(good).after is None
    for bad in ({**good, "accepted": 1}, {**good, "before": {"length": 1.0}}, {**good, "checks": "3"},
                {**good, "seconds": float("nan")}, {**good, "attempts": [1]}, {**good, "reasons": [None]},
                {k: v for k, v in good.items() if k != "before"}, [good]):
        with pytest.raises(ValueError):
            RepairSummary.from_plain(bad)
    m = msgpack.unpackb(encode(RepairReply("r1", "svc", _path_msg(), RepairSummary.from_plain(good))), raw=False)
    m["summary"]["before"] = "x"
    with pytest.raises(ProtocolError) as e:
        decode(msgpack.packb(m, use_bin_type=True))
    assert e.value.code == "invalid_field" and e.value.request_id == "r1"


def test_error_and_status_round_trip():
    e = decode(encode(ErrorReply("busy", "full", "r9", "svc")))
    assert (e.code, e.message, e.request_id, e.service) == ("busy", "full", "r9", "svc")
    s = StatusReply("svc", 2, 1, 3, 16, 10, 2, 1, 0.012, 5.0, ["narrow"], True, "running")
    assert decode(encode(s)) == s
    s0 = StatusReply("svc", 1, 0, 0, 4, 0, 0, 0, None, 0.1)
    assert decode(encode(s0)).median_latency is None


def test_decode_expect_rejects_other_types():
    assert _code(encode(ErrorReply("busy", "x")), expect="repair_request") == "invalid_field"


# --- bad input ---------------------------------------------------------------------------
@pytest.mark.parametrize("data", [b"", b"\xc1", b"\x00garbage\xff\xfe", b"\x92\x01", b"\x81\xa1v",
                                  msgpack.packb([1, 2, 3]), msgpack.packb("text"), "not bytes"])
def test_garbage_is_bad_message(data):
    assert _code(data) == "bad_message"


def test_unknown_version_and_type():
    m = _raw(_request())
    assert _code(msgpack.packb({**m, "v": VERSION + 1})) == "unsupported_version"
    assert _code(msgpack.packb({**m, "v": "1"})) == "invalid_field"
    assert _code(msgpack.packb({k: v for k, v in m.items() if k != "v"})) == "bad_message"
    assert _code(msgpack.packb({**m, "type": "launch_missiles"})) == "invalid_field"


@pytest.mark.parametrize("missing", ["request_id", "scene", "path"])
def test_missing_fields(missing):
    m = _raw(_request())
    del m[missing]
    with pytest.raises(ProtocolError) as e:
        decode(msgpack.packb(m))
    assert e.value.code == "invalid_field" and missing in e.value.message
    if missing != "request_id":
        assert e.value.request_id == "r1"  # the error reply can name the request


@pytest.mark.parametrize("field,value", [("scene", 5), ("seed", "abc"), ("seed", 1.5), ("seed", True), ("seed", -1),
                                         ("time_budget", "1"), ("time_budget", -1.0), ("time_budget", float("nan")),
                                         ("time_budget", float("inf")), ("query", "sideways"), ("methods", "rw"),
                                         ("methods", [1, 2]), ("params", {"rw": 3}), ("params", []), ("path", [1]),
                                         ("request_id", ""), ("request_id", "x" * 200), ("postprocess", {}),
                                         ("path_evaluator", 3)])
def test_wrong_types_and_values(field, value):
    m = _raw(_request())
    m[field] = value
    assert _code(msgpack.packb(m)) == "invalid_field"


def _with_states(arr_map):
    m = _raw(_request())
    m["path"]["states"] = arr_map
    return msgpack.packb(m)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_nan_and_inf_are_bad_path(bad):
    q = _path_msg().states
    q[2, 1] = bad
    assert _code(_with_states(encode_array(q))) == "bad_path"


@pytest.mark.parametrize("arr", [
    {"dtype": "<f8", "shape": [2, 7], "data": b"\x00" * 10},  # wrong byte count
    {"dtype": "|O", "shape": [1, 7], "data": b"\x00" * 56},  # objects: never
    {"dtype": "<f8", "shape": [14], "data": b"\x00" * 112},  # 1-D
    {"dtype": "<f8", "shape": [2, -7], "data": b""},
    {"dtype": "<f8", "shape": [2, 0], "data": b""},  # zero dimension
    {"shape": [1, 7], "data": b"\x00" * 56},  # no dtype
    {"dtype": "<f8", "shape": [1, 7], "data": [0.0] * 7},  # a list, not bytes
])
def test_malformed_arrays_are_bad_path(arr):
    assert _code(_with_states(arr)) == "bad_path"


def test_float32_states_are_accepted_as_float64():
    q = _path_msg().states.astype(np.float32)
    r = decode(_with_states(encode_array(q)))
    assert r.path.states.dtype == np.float64


def test_over_limit_nodes_and_bytes():
    lim = Limits(max_nodes=10, max_bytes=4096)
    assert _code(encode(_request(path=_path_msg(n=11))), limits=lim) == "too_large"
    assert _code(encode(_request(path=_path_msg(n=100))), limits=lim) == "too_large"  # 5.6 kB > 4 kB
    # a lying shape is caught before any allocation
    assert _code(_with_states({"dtype": "<f8", "shape": [10 ** 9, 7], "data": b""})) == "too_large"
    big = _path_msg()
    big.metadata["blob"] = b"x" * 70_000
    assert _code(encode(_request(path=big))) == "too_large"


def test_timestamps_validated():
    p = _path_msg(n=4)
    p.timestamps = np.array([0.0, 1.0, 0.5, 2.0])  # goes back in time
    assert _code(encode(p)) == "bad_path"
    p.timestamps = np.array([0.0, 1.0])  # wrong length
    assert _code(encode(p)) == "bad_path"


def test_unsafe_path_id_rejected():
    m = msgpack.unpackb(encode(_path_msg()), raw=False)
    m["path_id"] = "a/../b"
    assert _code(msgpack.packb(m)) == "invalid_field"


# --- fitting to a scene ------------------------------------------------------------------
def test_fit_states_dimension(narrow):
    with pytest.raises(ProtocolError) as e:
        fit_states(np.zeros((3, 3)), narrow.space)
    assert e.value.code == "bad_path" and "dimension 3" in e.value.message


def test_fit_states_quaternions(narrow):
    q = narrow.original_path().states[:4].copy()
    exact = fit_states(q, narrow.space)
    assert np.array_equal(exact, q)  # already unit: bit-identical
    near = q.copy()
    near[1, 3:] *= 1.0 + 5e-4  # within tolerance: normalised
    out = fit_states(near, narrow.space)
    assert np.allclose(np.linalg.norm(out[:, 3:], axis=1), 1.0, atol=1e-12)
    for scale in (2.0, 0.5, 0.0):
        far = q.copy()
        far[2, 3:] *= scale
        with pytest.raises(ProtocolError) as e:
            fit_states(far, narrow.space)
        assert e.value.code == "bad_path" and "node 2" in e.value.message


# --- keys --------------------------------------------------------------------------------
def test_keys_layout_and_checks():
    k = Keys("lab/pathmod")
    assert k.repair == "lab/pathmod/repair" and k.repair_at("s1") == "lab/pathmod/repair/s1"
    assert k.paths("p-1") == "lab/pathmod/paths/p-1" and k.repaired("p-1") == "lab/pathmod/repaired/p-1"
    assert k.alive("s1") == "lab/pathmod/alive/repair/s1" and k.status_all() == "lab/pathmod/status/repair/*"
    # one liveliness layout for devices, recorders and services
    assert k.alive("arm-1", "teleop") == "lab/pathmod/alive/teleop/arm-1"
    assert k.alive("main", "recorder") == "lab/pathmod/alive/recorder/main"
    assert k.alive_all("teleop") == "lab/pathmod/alive/teleop/*"
    assert k.teleop("arm-1", "state") == "lab/pathmod/teleop/arm-1/state"
    assert k.recorder("main", "control") == "lab/pathmod/recorder/main/control"
    assert Keys.chunk(k.alive("arm-1", "teleop")) == "arm-1" and Keys.chunk(k.teleop("arm-1", "info"), -2) == "arm-1"
    with pytest.raises(KeyExprError):
        k.alive("x", "robot")
    # one id rule: a key chunk and a safe single path segment
    for good in ("a", "op7-0042", "repair-3fa2c1d0", "ep.2", "...", "x" * 128, "A_b.c-D"):
        assert check_id(good) == good
    for bad in ("a/b", "*", "**", "a$b", "", ".", "..", "a?b", "a#b", "a:b", "a@b", "a b", "a\\b", "x" * 129,
                "\x00", "é", None, 3):
        with pytest.raises(KeyExprError):
            check_id(bad)
    for make in (k.paths, k.repaired, k.repair_at, k.status, lambda i: k.teleop(i, "state"),
                 lambda i: k.recorder(i, "control"), lambda i: k.alive(i, "teleop")):
        with pytest.raises(KeyExprError):
            make("..")
    assert k.control("main", "stop", "arm-1") == "lab/pathmod/recorder/main/control/stop/arm-1"
    with pytest.raises(KeyExprError):
        k.control("main", "stop", "a*")
    # patterns (access-control rules): wildcards in id positions, still never a '/'
    w = Keys("lab/pathmod", patterns=True)
    assert w.teleop("alice.$*", "state") == "lab/pathmod/teleop/alice.$*/state"
    assert w.control("*", "get", "*") == "lab/pathmod/recorder/*/control/get/*"
    with pytest.raises(KeyExprError):
        w.teleop("a/b", "state")
    with pytest.raises(KeyExprError):
        k.teleop("alice.$*", "state")
    with pytest.raises(KeyExprError):
        Keys("pathmod/*")


# --- settings travel as validated data ------------------------------------------------------
def test_settings_travel_as_data_validated_once():
    import pickle

    from pathmod.modifier import ModifierSettings
    from pathmod.repair import make_settings, settings_from_data, settings_to_data
    from services.client import request_from_settings
    s = make_settings(["random-walk", "bridge"], {"random-walk": {"directions": 5}}, seed=3, time_budget=2.0,
                      postprocess=["shortcut"], path_evaluator="strict")
    data = settings_to_data(s)
    assert pickle.loads(pickle.dumps(data)) == data  # what a worker's task carries
    assert settings_from_data(data) == s
    # every rebuild checks, the worker's too: data cannot make settings that skipped the checks
    bogus = dict(data, strategies=["no-such-strategy"])
    with pytest.raises(ValueError, match="no-such-strategy"):
        settings_from_data(bogus)
    with pytest.raises(TypeError):
        settings_from_data(data, trusted=True)  # the bypass is gone
    # the request carries the same settings, field for field
    req = decode(encode(request_from_settings("narrow", np.zeros((2, 7)), s)))
    assert make_settings(req.methods, req.params, req.seed, req.time_budget, req.postprocess,
                         req.path_evaluator) == s
    # settings a request cannot name are refused, not silently dropped
    with pytest.raises(ValueError, match="segmenter"):
        request_from_settings("narrow", np.zeros((2, 7)), ModifierSettings(segmenter="invalid-runs"))


# --- the repair service's reply cache ---------------------------------------------------------
def test_reply_cache_bounds_evicts_oldest_use_and_tells_conflicts():
    from services.reply_cache import ReplyCache, digest
    c = ReplyCache(max_items=2, max_bytes=10)
    a, b = digest(b"request a"), digest(b"request b")
    assert a != b and digest(b"request a") == a
    c.put("a", a, b"AAAA")
    c.put("b", b, b"BBBB")
    assert c.get("a", a) == b"AAAA"  # a is now the most recently used
    c.put("c", a, b"CC")  # over the count: b, the least recently used, goes
    assert (c.get("b", b), c.get("a", a), len(c), c.used_bytes) == (None, b"AAAA", 2, 6)
    c.put("d", a, b"DDDDDD")  # over the count again: c goes (a was used since), 10 bytes fit
    assert (len(c), c.used_bytes, c.get("c", a)) == (2, 10, None)
    c.put("e", b, b"EEEEEE")  # over the bytes too: the oldest uses go until it fits
    assert (len(c), c.used_bytes, c.get("e", b)) == (1, 6, b"EEEEEE")
    with pytest.raises(ProtocolError) as e:
        c.get("e", a)  # same id, other bytes: a client bug, not a retry
    assert e.value.code == "conflict" and e.value.request_id == "e"
    c.put("e", b, b"E")  # replacing an answer keeps the byte count right
    assert c.used_bytes == 1
