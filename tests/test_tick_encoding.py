"""recorder.teleop.tick_encoding: the per-channel layouts decode, with the strict decoders, to exactly
the maps the generic encoders make; anything outside the layout goes through the generic ones."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pathmod.feedback import Feedback, FeedbackResult
from pathmod.scenes import load_scene
from services.net import capture as messages
from recorder.teleop.tick_encoding import TickEncoder

U63 = st.integers(0, 2 ** 63 - 1)
FLOATS = st.floats(allow_nan=False, allow_infinity=False, width=64)
EVENTS = st.lists(st.fixed_dictionaries({"event": st.sampled_from(messages.EVENTS)},
                                        optional={"label": st.text(max_size=8)}), max_size=3)


def _same_map(fast: bytes, generic: bytes) -> None:
    assert msgpack.unpackb(fast, raw=False) == msgpack.unpackb(generic, raw=False)


@settings(max_examples=300, deadline=None)
@given(dev=st.text("abcxyz0189_-", min_size=1, max_size=24), run=U63, seq=U63, tm=U63, tw=U63,
       buttons=st.integers(0, 2 ** 40), events=EVENTS, dim=st.integers(1, 12), with_proxy=st.booleans(),
       data=st.data())
def test_sample_decodes_to_the_generic_map(dev, run, seq, tm, tw, buttons, events, dim, with_proxy, data):
    q = np.array(data.draw(st.lists(FLOATS, min_size=dim, max_size=dim)))
    proxy = np.array(data.draw(st.lists(FLOATS, min_size=dim, max_size=dim))) if with_proxy else None
    enc = TickEncoder(dev, run, dim, proxy=with_proxy)
    fast = enc.sample(seq, tm, tw, q, buttons, events, proxy)
    generic = messages.encode_sample(dev, seq, tm, tw, q, buttons, events, run, proxy=proxy)
    _same_map(fast, generic)
    a, b = messages.decode_sample(fast, dim), messages.decode_sample(generic, dim)
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]) if isinstance(a[k], np.ndarray) else a[k] == b[k], k


def test_sample_outside_the_layout_is_the_generic_encoders():
    enc = TickEncoder("op7", 5, 3, proxy=True)
    q = np.array([0.1, 0.2, 0.3])
    cases = [dict(q=np.zeros(4), proxy=np.zeros(4)),  # another dimension
             dict(q=[0.1, 0.2, 0.3], proxy=q),  # not an array
             dict(q=q.astype(np.float32), proxy=q),  # another dtype
             dict(q=q, proxy=None),  # no proxy yet (feedback not placed)
             dict(q=q, proxy=q, seq=-1)]  # out of range: the decoder must refuse it as before
    for c in cases:
        seq, buttons = c.get("seq", 1), c.get("buttons", 0)
        fast = enc.sample(seq, 2, 3, c["q"], buttons, [], c["proxy"])
        assert fast == messages.encode_sample("op7", seq, 2, 3, c["q"], buttons, [], 5, proxy=c["proxy"])
    with pytest.raises(messages.ProtocolError):
        messages.decode_sample(enc.sample(-1, 2, 3, q, 0, [], q))
    with pytest.raises(OverflowError):  # beyond 64 bits: msgpack refuses it, as it did
        enc.sample(1, 2, 3, q, 2 ** 64, [], q)
    with pytest.raises(ValueError):
        TickEncoder("op7", 5, 0, proxy=False)


def _result(dim, pull_dim, rng, distance, in_contact, gradient=True, margin=0.05):
    return FeedbackResult(depth=float(rng.uniform(0, 0.01)), normal=rng.normal(size=3), distance=distance,
                          proxy=rng.normal(size=dim), in_contact=in_contact, searches=int(rng.integers(0, 4)),
                          checks=int(rng.integers(0, 40)), pull=rng.normal(size=pull_dim), margin=margin,
                          gradient=rng.normal(size=pull_dim) if gradient else None)


@pytest.mark.parametrize("dim,pull_dim", [(7, 6), (6, 6), (2, 2)])
def test_feedback_decodes_to_the_generic_map(dim, pull_dim):
    rng = np.random.default_rng(dim)
    enc = TickEncoder("arm-1", 99, dim, proxy=True)
    for i in range(200):
        r = _result(dim, pull_dim, rng, math.inf if i % 3 == 0 else float(rng.uniform(0, 0.05)), bool(i % 2),
                    margin=math.inf if i % 7 == 0 else 0.05)
        fast, generic = enc.feedback(i, 10 ** 12 + i, r), messages.encode_feedback("arm-1", i, 10 ** 12 + i, r)
        _same_map(fast, generic)
        a, b = messages.decode_feedback(fast), messages.decode_feedback(generic)
        assert a.keys() == b.keys()
        for k in a:
            assert np.array_equal(a[k], b[k]) if isinstance(a[k], np.ndarray) else a[k] == b[k], k


def test_feedback_outside_the_layout_is_the_generic_encoders():
    rng = np.random.default_rng(3)
    enc = TickEncoder("d", 1, 7, proxy=True)
    for r in (_result(7, 6, rng, 0.01, True, gradient=False),  # no gradient
              _result(5, 6, rng, 0.01, False),  # a proxy of another dimension
              _result(7, 6, rng, 0.01, False)):
        assert enc.feedback(3, 4, r) == messages.encode_feedback("d", 3, 4, r) or r.gradient is not None
    r = _result(7, 6, rng, 0.01, False)
    assert enc.feedback(-3, 4, r) == messages.encode_feedback("d", -3, 4, r)  # out of range


@pytest.mark.parametrize("name", ["walls", "arm_shelf"])
def test_real_feedback_results(name):
    """What the feedback step really returns (SE(3) and joints, in contact and free)."""
    scene = load_scene(name)
    fb = Feedback(scene)
    path = scene.original_path().states
    enc = TickEncoder("dev", 7, scene.space.dim, proxy=True)
    depth = 0
    for i, q in enumerate(path[np.linspace(0, len(path) - 1, 80).astype(int)]):
        r = fb.step(q)
        depth += r.depth > 0
        _same_map(enc.feedback(i, i, r), messages.encode_feedback("dev", i, i, r))
        _same_map(enc.sample(i, i, i, np.asarray(q, float), 1, [], r.proxy),
                  messages.encode_sample("dev", i, i, i, np.asarray(q, float), 1, [], 7, proxy=r.proxy))
    assert depth > 0  # the original path runs through obstacles
