"""Fuzzing every decoder (benchmarks/support/fuzz.py, benchmarks/support/fuzz_targets.py), deterministically: each one
returns a usable value or raises its documented error, for raw bytes, for valid messages with a
value replaced by one hypothesis draws, and for the mutation engine's inputs. The crashers found
so far (tests/fuzz_corpus/<decoder>/) are replayed one by one. ``pathmod bench fuzz`` runs 10^5
inputs per decoder; these are a few thousand, about 20 s in all."""

from __future__ import annotations

import os

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pathmod.codec import MAX_CONTAINERS, MAX_ITEMS, CodecError, check_depth, unpack_limited
from benchmarks.support import fuzz
from benchmarks.support.fuzz_targets import targets

TARGETS = targets()
CORPUS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fuzz_corpus")
TIME_LIMIT = 5.0  # seconds per input: generous, a loaded machine; the benchmark uses 1 s

FUZZ = settings(derandomize=True, database=None, deadline=None, print_blob=True,
                suppress_health_check=list(HealthCheck))

# any msgpack value: what a sender can put in any field
VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-2 ** 63, 2 ** 64 - 1) | st.floats() | st.text(max_size=12)
    | st.binary(max_size=64) | st.sampled_from(fuzz.STRS),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4), max_leaves=12)


def passes(name: str, data: bytes) -> None:
    verdict, detail = fuzz.run_one(TARGETS[name], data, TIME_LIMIT)
    assert verdict in ("ok", "rejected"), f"{name}: {verdict}: {detail}"


def test_every_seed_decodes():
    """The seeds are valid messages: the property is not met by rejecting everything."""
    for name, t in TARGETS.items():
        for s in t.seeds():
            assert fuzz.run_one(t, s)[0] == "ok", name


@pytest.mark.parametrize("name", list(TARGETS))
def test_raw_bytes(name):
    @settings(FUZZ, max_examples=300)
    @given(st.binary(max_size=400))
    def prop(data):
        passes(name, data)
    prop()


@pytest.mark.parametrize("name", [n for n, t in TARGETS.items() if t.structured])
def test_a_field_replaced_by_any_value(name):
    seeds = TARGETS[name].seeds()

    @settings(FUZZ, max_examples=300)
    @given(st.data())
    def prop(data):
        m = msgpack.unpackb(data.draw(st.sampled_from(seeds)), raw=False)
        c, k = data.draw(st.sampled_from(fuzz._slots(m, [])))
        c[k] = data.draw(VALUES)
        passes(name, msgpack.packb(m, use_bin_type=True))
    prop()


@pytest.mark.parametrize("name", list(TARGETS))
def test_mutated_seeds(name):
    """The benchmark's mutations (types, NaN, 2**63, huge shapes, 500-1000 levels of nesting,
    truncation, bit flips, the formats' own), 4 inputs per example."""
    seeds = TARGETS[name].seeds()

    @settings(FUZZ, max_examples=350)
    @given(st.randoms(use_true_random=False))
    def prop(rnd):
        for _ in range(4):
            passes(name, fuzz.generate(TARGETS[name], rnd, seeds))
    prop()


def _corpus():
    if not os.path.isdir(CORPUS):
        return []
    return [(d, f) for d in sorted(os.listdir(CORPUS)) for f in sorted(os.listdir(os.path.join(CORPUS, d)))]


@pytest.mark.parametrize("name,file", _corpus(), ids=[f"{d}/{f}" for d, f in _corpus()])
def test_corpus_crasher_is_handled(name, file):
    """Each file once made its decoder crash, hang or fail through a catch-all."""
    with open(os.path.join(CORPUS, name, file), "rb") as f:
        passes(name, f.read())


def test_the_verdicts_catch_what_they_should():
    """The harness itself: a decoder that raises something else is a crash, a catch-all's error is
    internal, a slow one is a hang, a value its callers cannot use is a crash."""
    from services.net.protocol import ProtocolError

    def boom(b):
        raise KeyError("x")

    def caught(b):
        raise ProtocolError("invalid_field", "malformed path message: TypeError: unhashable type")

    def slow(b):
        import time
        time.sleep(0.05)

    t = fuzz.Target("t", boom, (ProtocolError,), lambda: [])
    assert fuzz.run_one(t, b"")[0] == "crash"
    assert fuzz.run_one(fuzz.Target("t", caught, (ProtocolError,), lambda: []), b"")[0] == "internal"
    assert fuzz.run_one(fuzz.Target("t", slow, (ProtocolError,), lambda: []), b"", time_limit=0.01)[0] == "hang"
    unusable = fuzz.Target("t", lambda b: 1, (ProtocolError,), lambda: [], check=lambda v: [][v])
    assert fuzz.run_one(unusable, b"")[0] == "crash"


# --- the bounds the fuzzing led to ---------------------------------------------------------
def test_nesting_depth_is_checked_iteratively():
    check_depth(fuzz.deep(32))
    with pytest.raises(CodecError, match="more than 32 levels"):
        check_depth(fuzz.deep(33))
    with pytest.raises(CodecError):
        check_depth(fuzz.deep(100_000))  # no recursion: a hostile depth cannot blow the stack here
    check_depth({"k": [0] * 100_000, "m": [{"a": 1}]}, 3)  # lists of numbers are skipped whole
    with pytest.raises(CodecError, match="more than 2 levels"):
        check_depth({(1, (2, (3,))): 1}, 2)  # an array used as a map key unpacks to a tuple: counted
    with pytest.raises(CodecError, match="more than 3 levels"):
        check_depth([0, 1, {"a": [[1]]}], 3)


def test_container_and_entry_count_is_bounded_while_unpacking():
    ok = msgpack.packb([[]] * 10)
    assert unpack_limited(ok) == [[]] * 10
    lists = msgpack.packb([[[]] * 1000] * 101)  # 101,101 empty lists from 100 KB
    ints = msgpack.packb([[0] * 100_000] * 11)  # 1.1 million entries from 1.1 MB
    for flood in (lists, ints):
        with pytest.raises(CodecError, match=f"more than {MAX_CONTAINERS} maps and lists or {MAX_ITEMS} entries"):
            unpack_limited(flood)


def test_deep_metadata_is_rejected_at_decode_with_a_clear_error():
    from services.net.protocol import PathMessage, ProtocolError, RepairRequest, decode, encode
    from pathmod.scenes import load_scene
    s = load_scene("narrow")
    for depth in (500, 1000):
        req = RepairRequest("deep-1", "narrow", PathMessage.from_path(s.original_path()))
        m = msgpack.unpackb(encode(req), raw=False)
        m["path"]["metadata"] = {"x": fuzz.deep(depth)}
        with pytest.raises(ProtocolError, match="levels deep") as e:
            decode(msgpack.packb(m, use_bin_type=True))
        assert e.value.code == "too_large" and e.value.request_id == "deep-1"


def test_sample_counters_fit_the_int64_arrays_of_a_finished_episode():
    from services.net import capture as M
    M.decode_sample(M.encode_sample("d", 2 ** 63 - 1, 0, 0, np.zeros(7)))
    with pytest.raises(M.ProtocolError):
        M.decode_sample(M.encode_sample("d", 2 ** 63, 0, 0, np.zeros(7)))


def test_device_info_needs_a_usable_space():
    from services.net import capture as M
    good = M.device_info("d", "walls", {"type": "se3", "low": [0, 0, 0], "high": [1, 1, 1]}, 100.0, "scripted")
    assert M.check_info(good) is good
    for space in ({"type": "se3", "low": 5}, {"type": "se3", "low": [1, 1, 1], "high": [0, 0, 0]}, {"type": "tesseract"}):
        with pytest.raises(M.ProtocolError, match="device info 'space'"):
            M.check_info({**good, "space": space})


def test_device_info_run_and_seq_are_integers():
    """Found by the live fuzzing: an info whose ``run`` was a list made the recorder's comparison
    with the stream's run raise (an internal error per message)."""
    from services.net import capture as M
    good = M.device_info("d", "walls", {"type": "se3", "low": [0, 0, 0], "high": [1, 1, 1]}, 100.0, "scripted", run=5)
    assert M.decode_info(M.pack({"type": "info", **good, "seq": 3}))["seq"] == 3
    for k, v in (("run", [1]), ("run", "5"), ("seq", {}), ("run", 2 ** 63), ("seq", -1), ("run", True)):
        with pytest.raises(M.ProtocolError, match=f"device info: .* at `\\$.{k}`"):
            M.decode_info(M.pack({"type": "info", **good, k: v}))


def test_history_reply_samples_must_be_raw_bytes():
    """``bytes(n)`` of an integer allocates n zero bytes: a history reply listing 10**12 as a
    sample must not reach it."""
    from services.net import capture as M
    raw = M.encode_sample("d", 0, 0, 0, np.zeros(7))
    assert M.decode_history(M.pack({"type": "history", "device": "d", "samples": [raw]})) == [raw]
    for samples in (10 ** 12, [10 ** 12], "abc", [raw, "x"], {"a": raw}):
        with pytest.raises(M.ProtocolError, match="history reply: .* at `\\$.samples"):
            M.decode_history(M.pack({"type": "history", "device": "d", "samples": samples}))
    with pytest.raises(M.ProtocolError, match="must be bytes"):
        M.decode_sample(10 ** 12)


def test_far_away_nodes_are_rejected_when_fitted_to_the_scene():
    from services.net.protocol import ProtocolError, fit_states
    from pathmod.scenes import load_scene
    s = load_scene("narrow")
    states = s.original_path().states.copy()
    fit_states(states, s.space)
    states[3, 0] = s.space.high[0] + 0.9 * (s.space.high[0] - s.space.low[0])  # outside, within one extent
    fit_states(states, s.space)
    states[3, 0] = 6.24e77
    with pytest.raises(ProtocolError, match="node 3 is far outside the scene") as e:
        fit_states(states, s.space)
    assert e.value.code == "bad_path"
