"""The scripted operator's online loop in Python floats (recorder.devices.scripted.Operator) moves
bit for bit as its numpy formulation did (tests/scripted_reference.py), with real feedback,
seed by seed, on SE(3) scenes and a jointed arm (seeds whose hands meet an obstacle)."""

import numpy as np
import pytest

from pathmod.feedback import Feedback
from pathmod.scenes import load_scene
from recorder.devices import make_device
from recorder.devices import scripted
from tests.scripted_reference import ReferenceOperator


def _drive(scene, seed, operator_cls, limit):
    saved = scripted.Operator
    scripted.Operator = operator_cls  # ScriptedDevice.feel builds the online operator by this name
    try:
        dev = make_device("scripted", scene, seed=seed, duration=1.5)
        fb = Feedback(scene)
        out = []
        with dev:
            for _ in range(limit):
                c = dev.read()
                r = fb.step(c.q)
                dev.feel(r)
                out.append((c.q.copy(), [e.get("label") for e in c.events], c.done, (r.in_contact, bool(np.isfinite(r.distance)))))
                if c.done:
                    break
        return out
    finally:
        scripted.Operator = saved


@pytest.mark.parametrize("name,seeds", [("walls", (0, 3)), ("hook_rigid", (1,)), ("arm_shelf", (0, 3))])
def test_float_operator_is_bit_identical_to_the_numpy_one(name, seeds):
    scene = load_scene(name)
    contact = 0
    for seed in seeds:
        ref = _drive(scene, seed, ReferenceOperator, 6000)
        new = _drive(scene, seed, scripted.Operator, 6000)
        assert len(new) == len(ref)
        for k, ((q0, e0, d0, c0), (q1, e1, d1, c1)) in enumerate(zip(ref, new)):
            assert np.array_equal(q0, q1), (seed, k, np.max(np.abs(q0 - q1)))
            assert (e0, d0, c0) == (e1, d1, c1), (seed, k)
        contact += sum(sum(c) for *_, c in ref)
    # the feedback did push the hand (in contact, or within the margin's field): the comparison
    # covers those branches
    assert contact > 0
