"""Devices: the registry, the scripted operator, the keyboard through a pty, the SpaceMouse
with recorded HID reports (no hardware), and twist integration."""

from __future__ import annotations

import os
import pty
import struct
import termios

import numpy as np
import pytest

from pathmod.metrics import evaluate
from pathmod.path import Path
from pathmod.scenes import load_scene
from pathmod.space import quat_angle
from recorder.devices import DEVICES, DeviceError, make_device
from recorder.devices.spacemouse import AxisState, decode_report, twist_from_state
from recorder.devices.twist import integrate_twist


@pytest.fixture(scope="module")
def walls():
    return load_scene("walls")


@pytest.fixture(scope="module")
def hook():
    return load_scene("hook_rigid")


def drain(dev, n):
    return [dev.read() for _ in range(n)]


# --- registry ------------------------------------------------------------------------------
def test_registry_has_the_three_devices(walls):
    assert {"scripted", "keyboard", "spacemouse"} <= set(DEVICES)
    with pytest.raises(DeviceError, match="unknown device 'joystick'"):
        make_device("joystick", walls)


def test_each_device_takes_its_options_as_a_config(walls):
    from recorder.devices.scripted import ScriptedSettings
    cfg = ScriptedSettings(seed=4, duration=1.0, rate_hz=500.0)
    a, b = DEVICES["scripted"](walls, cfg), make_device("scripted", walls, seed=4, duration=1.0, rate_hz=500.0)
    assert a.config == b.config == cfg and a.rate_hz == 500.0 and a.seed == 4
    with a, b:
        assert np.array_equal(a.read().q, b.read().q)
    with pytest.raises(DeviceError, match=r"device 'keyboard' has no option 'seed' \(its options: .*hold"):
        make_device("keyboard", walls, seed=1)
    for kind, cls in DEVICES.items():  # every device has its own config, validated when made
        assert cls.Settings.__dataclass_params__.frozen, kind
        with pytest.raises(DeviceError, match="rate must be positive"):
            make_device(kind, walls, rate_hz=0)


def test_read_before_open_is_an_error(walls):
    with pytest.raises(DeviceError, match="not open"):
        make_device("scripted", walls).read()


# --- scripted operator ---------------------------------------------------------------------
def test_scripted_is_deterministic_and_seeded(walls):
    def run(seed):
        with make_device("scripted", walls, seed=seed, duration=1.0) as d:
            return np.array([c.q for c in drain(d, d.ticks)])
    a, b, c = run(3), run(3), run(4)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_scripted_episode_events_and_shape(walls):
    with make_device("scripted", walls, seed=1, duration=2.0) as d:
        assert d.rate_hz == 1000.0
        cmds = drain(d, d.ticks)
    assert len(cmds) == 2001
    assert cmds[0].events == [{"event": "start"}]
    assert cmds[-1].events[-1] == {"event": "stop"} and cmds[-1].done
    assert not any(c.done for c in cmds[:-1])
    marks = [e["label"] for c in cmds for e in c.events if e["event"] == "mark"]
    assert marks == [f"wall{i}" for i in range(5)]  # one per window, in order
    q = np.array([c.q for c in cmds])
    assert np.allclose(np.linalg.norm(q[:, 3:], axis=1), 1.0)
    # starts at the start; docks near the goal
    assert np.linalg.norm(q[0, :3] - walls.start[:3]) < 0.05
    assert np.linalg.norm(q[-1, :3] - walls.goal[:3]) < 0.1
    # smooth like a hand at 1 kHz: no jumps
    assert np.max(np.linalg.norm(np.diff(q[:, :3], axis=0), axis=1)) < 0.05


def test_scripted_operator_is_human_enough_to_need_repair(walls, hook):
    # aiming errors, overshoot and cutting corners make the agent clip obstacles (the point)
    for scene in (walls, hook):
        with make_device("scripted", scene, seed=1, duration=2.0) as d:
            q = np.array([c.q for c in drain(d, d.ticks)])
        m = evaluate(Path(q[::5], scene.space), scene.checker())
        assert 0 < m.colliding_nodes < len(q[::5]) // 4, (scene.name, m)


def test_scripted_hook_rolls_ninety_degrees(hook):
    with make_device("scripted", hook, seed=2, duration=2.0) as d:
        q = np.array([c.q for c in drain(d, d.ticks)])
    assert quat_angle(q[-1, 3:], hook.goal[3:]) < 0.1
    assert quat_angle(q[0, 3:], hook.start[3:]) < 0.05


def test_scripted_bad_options(walls):
    with pytest.raises(DeviceError, match="duration"):
        make_device("scripted", walls, duration=0)
    with pytest.raises(DeviceError, match="rate"):
        make_device("scripted", walls, rate_hz=-1)


def test_scripted_unknown_scene_gets_a_straight_route():
    narrow = load_scene("narrow")
    with make_device("scripted", narrow, seed=0, duration=3.0) as d:
        q = np.array([c.q for c in drain(d, d.ticks)])
    assert np.linalg.norm(q[-1, :3] - narrow.goal[:3]) < 0.5


# --- keyboard through a pseudo-terminal ----------------------------------------------------
@pytest.fixture
def tty_pair():
    master, slave = pty.openpty()
    yield master, slave
    os.close(master)
    os.close(slave)


def test_keyboard_through_a_pty(walls, tty_pair):
    master, slave = tty_pair
    before = termios.tcgetattr(slave)
    dev = make_device("keyboard", walls, fd=slave, hold=0.05)  # 5 ticks at 100 Hz
    with dev:
        assert not termios.tcgetattr(slave)[3] & termios.ICANON  # cbreak: no line buffering
        c = dev.read()
        assert np.allclose(c.q, walls.start) and c.events == []
        os.write(master, b" ")  # start
        assert dev.read().events == [{"event": "start"}]
        os.write(master, b"w")  # +x for 5 ticks
        qs = [dev.read().q for _ in range(10)]
        dx = qs[-1][0] - walls.start[0]
        assert dx == pytest.approx(5 * dev.dt * dev.linear_speed, rel=1e-6)
        assert np.allclose(qs[-1][1:3], walls.start[1:3])
        os.write(master, b"D")  # fast -y
        for _ in range(10):
            q = dev.read().q
        assert q[1] == pytest.approx(-4 * 5 * dev.dt * dev.linear_speed, rel=1e-6)
        os.write(master, b"j")  # yaw +
        for _ in range(10):
            q = dev.read().q
        assert quat_angle(q[3:], walls.start[3:]) == pytest.approx(5 * dev.dt * dev.angular_speed, rel=1e-6)
        os.write(master, b"m")
        ev = dev.read().events
        assert ev[0]["event"] == "mark"
        os.write(master, b" ")
        assert dev.read().events == [{"event": "stop"}]
        os.write(master, b" x")  # start then discard
        assert [e["event"] for e in dev.read().events] == ["start", "discard"]
        os.write(master, b" q")  # start, then quit stops it
        c = dev.read()
        assert [e["event"] for e in c.events] == ["start", "stop"] and c.done
        os.write(master, b"z?\x1b[A")  # unknown keys and escape sequences are ignored
        assert dev.read().events == []
    assert termios.tcgetattr(slave) == before  # the terminal is restored


def test_keyboard_needs_a_terminal(walls, tmp_path):
    with open(tmp_path / "f", "w") as f:
        with pytest.raises(DeviceError, match="terminal"):
            make_device("keyboard", walls, fd=f.fileno()).open()


# --- SpaceMouse: recorded HID reports ------------------------------------------------------
def report(rid, *vals):
    return bytes([rid]) + struct.pack("<" + "h" * len(vals), *vals)


# a capture in the 3Dconnexion report format: translation (id 1), rotation (id 2), buttons (id 3)
RECORDED = [report(1, 0, -350, 0), report(2, 0, 0, 0), report(3, 0)[:2],   # push the cap forward, full scale
            report(1, 0, -350, 0), report(2, 0, 0, 0),
            report(1, 0, 0, 0), report(2, 0, 0, -175), report(3, 0)[:2],    # twist (yaw) at half scale
            bytes([3, 1]), bytes([3, 0]),                                    # left button press, release
            bytes([3, 2]), bytes([3, 0]),                                    # right button
            bytes([3, 1]), bytes([3, 3]), bytes([3, 0]),                     # both, as a hand does it: discard
            bytes([3, 1]), bytes([3, 0]),                                    # a new episode
            bytes([0x17, 90])]                                               # battery report: ignored


def test_hid_decoding():
    s = decode_report(report(1, 35, -350, 700), AxisState())
    assert (s.x, s.y, s.z) == (pytest.approx(0.1), pytest.approx(1.0), -1.0)  # clipped to [-1, 1]
    s = decode_report(report(2, 0, 175, -350), s)
    assert (s.pitch, s.roll, s.yaw) == (0.0, pytest.approx(-0.5), pytest.approx(1.0))
    s = decode_report(bytes([3, 3]), s)
    assert s.buttons == (1, 1)
    s13 = decode_report(report(1, 0, 0, 0, 350, 0, 0), AxisState())  # newer devices: one 13-byte report
    assert s13.pitch == pytest.approx(-1.0)
    assert decode_report(b"", s) is s and decode_report(bytes([9, 1, 2]), s) == s


def test_deadzone_and_mapping():
    v, w = twist_from_state(AxisState(x=0.05, y=0.05, yaw=0.07), 0.08, 2.0, 1.0)
    assert np.all(v == 0) and np.all(w == 0)  # a resting cap does not drift
    v, w = twist_from_state(AxisState(y=1.0, x=-1.0, z=0.54), 0.08, 2.0, 1.0)
    assert v == pytest.approx([2.0, 2.0, 1.0])  # forward -> +x, left -> +y, up -> +z
    v, w = twist_from_state(AxisState(roll=-1.0), 0.0, 2.0, 1.0)
    assert w == pytest.approx([-1.0, 0, 0])


def test_spacemouse_replays_recorded_readings(walls):
    reports = iter(RECORDED)
    state = [AxisState()]

    def reader():  # one HID report per tick, as the hidraw back end decodes them
        r = next(reports, None)
        if r is not None:
            state[0] = decode_report(r, state[0])
        return state[0]

    dev = make_device("spacemouse", walls, backend=reader, deadzone=0.1, linear_speed=1.0, angular_speed=2.0)
    with dev:
        cmds = [dev.read() for _ in range(len(RECORDED) + 2)]
    q = np.array([c.q for c in cmds])
    # ticks 0..4 hold "forward at full scale" (x += 1 m/s * 10 ms per tick); then the cap is released
    assert q[4, 0] - walls.start[0] == pytest.approx(5 * 0.01, rel=1e-6)
    assert np.allclose(q[4:, :3], q[4, :3])
    # yaw at half scale past the dead zone, for ticks 6..: rate 2 * (0.5 - 0.1) / 0.9 rad/s
    yaw_rate = 2.0 * (0.5 - 0.1) / 0.9
    ticks_yawing = len(cmds) - 6
    assert quat_angle(q[-1, 3:], walls.start[3:]) == pytest.approx(ticks_yawing * 0.01 * yaw_rate, rel=1e-6)
    events = [e["event"] for c in cmds for e in c.events]
    assert events == ["start", "mark", "discard", "start"]
    assert cmds[8].buttons == 1 and cmds[8].events == []  # acts on release
    assert cmds[9].events == [{"event": "start"}]


def test_spacemouse_without_pyspacemouse_says_how_to_install(walls):
    try:
        import pyspacemouse  # noqa: F401
        pytest.skip("pyspacemouse is installed")
    except ImportError:
        pass
    with pytest.raises(DeviceError, match="pip install"):
        make_device("spacemouse", walls).open()
    with pytest.raises(DeviceError, match="backend"):
        make_device("spacemouse", walls, backend="bluetooth")


# --- twist integration ---------------------------------------------------------------------
def test_twist_body_versus_world_frame():
    from pathmod.space import quat_from_rotvec
    q = np.concatenate([[0, 0, 0], quat_from_rotvec(np.array([0, 0, np.pi / 2]))])  # yawed 90 degrees
    body = integrate_twist(q, [1, 0, 0], [0, 0, 0], 0.5)
    world = integrate_twist(q, [1, 0, 0], [0, 0, 0], 0.5, frame="world")
    assert body[:3] == pytest.approx([0, 0.5, 0], abs=1e-12)  # the agent's x points along world y
    assert world[:3] == pytest.approx([0.5, 0, 0])
    spun = integrate_twist(q, [0, 0, 0], [0, 0, 1.0], 0.25)
    assert quat_angle(spun[3:], q[3:]) == pytest.approx(0.25)
    with pytest.raises(ValueError):
        integrate_twist(q, [0, 0, 0], [0, 0, 0], 0.1, frame="tool")
