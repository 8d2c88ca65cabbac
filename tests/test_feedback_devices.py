"""What each device does with the collision feedback (in process, real scenes): the scripted
operator's hand is pushed back and slides, the keyboard shows contact, the SpaceMouse moves
from the proxy. The recorder side (the proxy stream on the wire and in the episode) is in
test_recorder_feedback.py."""

from __future__ import annotations

import io
import os
import pty
import select

import numpy as np
import pytest

from pathmod.feedback import Feedback
from pathmod.scenes import load_scene
from recorder.devices import make_device
from recorder.devices.spacemouse import AxisState
from benchmarks.feedback import drive


@pytest.mark.parametrize("name", ["walls", "hook_rigid"])
def test_scripted_operator_with_feedback_slides_instead_of_sinking_in(name):
    scene = load_scene(name)
    checker = scene.checker()
    without = with_ = 0
    for seed in (0, 2):
        raw0, _ = drive(scene, make_device("scripted", scene, seed=seed, duration=4.0), False)
        raw1, proxy = drive(scene, make_device("scripted", scene, seed=seed, duration=4.0), True)
        without += int((~checker.valid_batch(raw0)).sum())
        with_ += int((~checker.valid_batch(raw1)).sum())
        assert checker.valid_batch(proxy).all() and checker.edges_valid(proxy).all()  # 0 colliding proxy nodes
        # it still gets there: the route ends docked at the goal
        assert scene.space.distance(raw1[-1], scene.goal) == pytest.approx(scene.space.distance(raw0[-1], scene.goal),
                                                                           abs=0.05 * scene.bounding_radius)
        assert len(raw1) >= len(raw0)  # feeling contact, the operator slows down
    assert with_ <= 0.1 * without, (with_, without)


def test_scripted_leader_arm_operator_with_feedback_on_a_jointed_arm():
    """arm_shelf, joint-space waypoints: seed 3's aiming error clips the shelf; with feedback the
    leader arm's springs and the field along the distance's gradient keep the hand out, the proxy
    never collides, and every seed still gets its arm into the shelf."""
    scene = load_scene("arm_shelf")
    checker = scene.checker()
    raw0, _ = drive(scene, make_device("scripted", scene, seed=3, duration=4.0), False)
    raw1, proxy = drive(scene, make_device("scripted", scene, seed=3, duration=4.0), True)
    assert raw0.shape[1] == 4 and np.allclose(raw0[0], scene.start, atol=0.02) and np.allclose(raw0[-1], scene.goal, atol=1e-3)
    without, with_ = int((~checker.valid_batch(raw0)).sum()), int((~checker.valid_batch(raw1)).sum())
    assert without > 100 and with_ <= 0.1 * without, (with_, without)
    assert checker.valid_batch(proxy).all() and checker.edges_valid(proxy).all()
    assert scene.space.distance(proxy[-1], scene.goal) < 1e-3  # docked in the shelf
    a, pa = drive(scene, make_device("scripted", scene, seed=3, duration=4.0), True)
    assert np.array_equal(a, raw1) and np.array_equal(pa, proxy)  # seeded
    other, _ = drive(scene, make_device("scripted", scene, seed=4, duration=4.0), False)
    assert not np.allclose(other[1000], raw0[1000])


def test_a_scripted_operator_held_at_an_obstacle_gives_up_and_says_why():
    """dm_control's Jaco on jaco_shelf: with feedback the hand is held at the shelf (the lead cap
    stops the aim), 98% along its route, and never docked: the episode never ended. Now it ends
    once no progress is made for ``stall_s``, its stop event saying the goal was not reached; a
    ``max_duration`` shorter than that ends it at the cap, saying so."""
    scene = load_scene("jaco_shelf")
    dev = make_device("scripted", scene, seed=1, duration=3.0)
    limit = 20_000  # 20 s of ticks: far past any honest end of a 3 s episode
    events, n = [], 0
    with dev:
        from pathmod.feedback import Feedback
        fb = Feedback(scene)
        for n in range(1, limit + 1):
            c = dev.read()
            dev.feel(fb.step(c.q))
            events += c.events
            if c.done:
                break
    assert c.done and n < 11_000, n  # before the default cap, 3 x duration + 2 s
    (stop,) = [e for e in events if e["event"] == "stop"]
    assert "held at an obstacle" in stop["reason"] and "the goal was not reached" in stop["reason"], stop
    assert dev.end_reason == stop["reason"]
    assert scene.space.distance(c.q, scene.goal) > 1e-3  # it did not get there
    capped = make_device("scripted", scene, seed=1, duration=3.0, max_duration=2.5)
    raw, _ = drive(scene, capped, True, limit)
    assert len(raw) == 2500 and capped.end_reason.startswith("out of time after 2.5 s"), (len(raw), capped.end_reason)
    # one that gets there says nothing
    arm = load_scene("arm_shelf")
    done = make_device("scripted", arm, seed=3, duration=4.0)
    drive(arm, done, True, limit)
    assert done.end_reason is None


def test_scripted_operator_with_feedback_stays_seeded():
    scene = load_scene("walls")
    a, pa = drive(scene, make_device("scripted", scene, seed=3, duration=1.5), True)
    b, pb = drive(scene, make_device("scripted", scene, seed=3, duration=1.5), True)
    c, _ = drive(scene, make_device("scripted", scene, seed=4, duration=1.5), True)
    assert np.array_equal(a, b) and np.array_equal(pa, pb)
    assert len(a) != len(c) or not np.allclose(a, c)
    # and without feedback it is exactly the planned motion
    plan, _ = drive(scene, make_device("scripted", scene, seed=3, duration=1.5), False)
    with make_device("scripted", scene, seed=3, duration=1.5) as d:
        assert np.array_equal(plan, np.array([d.read().q for _ in range(d.ticks)]))


def test_keyboard_shows_contact_in_the_terminal():
    scene = load_scene("walls")
    master, slave = pty.openpty()
    out = io.StringIO()
    try:
        dev = make_device("keyboard", scene, fd=slave, status=out)
        fb = Feedback(scene)
        q = scene.start.copy()
        lines = []
        for x in list(np.linspace(2.0, 2.4, 40)) + list(np.linspace(2.4, 2.0, 40)):
            q[0] = x
            dev.feel(fb.step(q))
            lines = [ln for ln in out.getvalue().splitlines() if ln]  # "\\r" starts a line too
    finally:
        os.close(master)
        os.close(slave)
    assert len(lines) == 2, lines  # one line when contact begins, one when it ends
    assert lines[0].strip().startswith("[contact] depth") and "normal (-1.00" in lines[0]
    assert lines[1].strip() == "[free]"


def test_keyboard_integrates_from_the_proxy():
    """Holding w (+x) into the first wall, then d (-y) for a moment: without feedback the pose
    goes through the wall; with it each tick integrates from the proxy, so the pose is never
    deeper than one tick's motion and slides sideways along the wall."""
    scene = load_scene("walls")
    checker = scene.checker()

    class Typing:
        """The keyboard device with w typed every 10 ticks (key repeat) and d at tick 150."""

        def __init__(self, dev, master):
            self.dev, self.master, self.t = dev, master, 0

        def __enter__(self):
            self.dev.open()
            return self

        def __exit__(self, *exc):
            self.dev.close()

        def read(self):
            keys = (b"w" if self.t % 10 == 0 else b"") + (b"d" if self.t == 150 else b"")
            self.t += 1
            if keys:  # wait until the terminal has the bytes
                os.write(self.master, keys)
                assert select.select([self.dev.fd], [], [], 5.0)[0]
            return self.dev.read()

        def feel(self, r):
            self.dev.feel(r)

    def run(feedback: bool):
        master, slave = pty.openpty()
        try:
            dev = make_device("keyboard", scene, fd=slave, status=io.StringIO(), linear_speed=2.0)
            return drive(scene, Typing(dev, master), feedback, limit=300)
        finally:
            os.close(master)
            os.close(slave)

    raw0, _ = run(False)
    raw1, proxy = run(True)
    assert raw0[-1, 0] > 2.6  # straight through the wall
    assert checker.valid_batch(proxy).all() and checker.edges_valid(proxy).all()
    assert max(checker.penetration(q)[0] for q in raw1) <= 2.0 / 100.0 + 1e-9  # one tick at 100 Hz
    assert 2.2 < raw1[-1, 0] < 2.4  # held at the wall...
    assert raw1[-1, 1] == pytest.approx(raw1[149, 1] - 0.6)  # ...sliding all the way while d was held (0.3 s at 2 m/s)


def test_spacemouse_moves_from_the_proxy():
    """Pushing the cap forward into the first wall: without feedback the pose sinks through it,
    with feedback it slides along the proxy and never gets deeper than one tick's motion."""
    scene = load_scene("walls")
    push = AxisState(y=1.0, x=-0.3)  # forward, a little left

    def device():
        return make_device("spacemouse", scene, backend=lambda: push, deadzone=0.0, linear_speed=2.0)
    checker = scene.checker()
    raw0, _ = drive(scene, device(), False, limit=300)
    raw1, proxy = drive(scene, device(), True, limit=300)
    assert raw0[-1, 0] > 2.6  # straight through the wall
    assert checker.valid_batch(proxy).all() and checker.edges_valid(proxy).all()
    step = 2.0 * np.hypot(1.0, 0.3) / 100.0  # one tick at 100 Hz
    assert max(checker.penetration(q)[0] for q in raw1) <= step + 1e-9
    assert raw1[-1, 0] < 2.4 and raw1[-1, 1] > raw1[100, 1]  # held at the wall, sliding sideways
