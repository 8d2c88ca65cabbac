"""``pathmod teleop``: options declared by each device's config, a device added exactly as
docs/extending.md says and driven through the command into a recorder, and the summary printed
however the session ends (a real subprocess, interrupted with SIGINT or SIGTERM)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import types

import numpy as np
import pytest
import zenoh

from conftest import ROOT, child_env, free_port
from pathmod.cli import build_parser, main
from pathmod.path import load_path
from pathmod.scenes import load_scene
from recorder.devices import DEVICES, cli_options
from recorder.service import Recorder, RecorderSettings
from _support import wait_until
from services.net.zenoh_config import loopback_config

SUMMARY = re.compile(r"^(\S+): (\d+) samples at ([\d.]+) Hz \(nominal ([\d.]+)\), (\d+) late ticks$", re.M)


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    port = free_port()
    store = str(tmp_path_factory.mktemp("store"))
    with zenoh.open(loopback_config(port, listen=True, mode="router")), zenoh.open(loopback_config(port)) as s:
        # spacing None keeps every sample, so a recorded path can be compared with what was sent
        with Recorder(s, RecorderSettings(store, spacing=None, publish=False)) as r:
            r.port = port
            yield r


def zflags(rec):
    return ["-e", f"tcp/127.0.0.1:{rec.port}", "--no-multicast-scouting"]


def episode_of(rec, device):
    eps = [e for e in rec.done.values() if e.get("device") == device]
    return eps[0] if eps else None


# --- options from the device configs ------------------------------------------------------------
def test_every_config_field_is_a_teleop_option():
    help_text = build_parser()._subparsers._group_actions[0].choices["teleop"].format_help()
    for kind, cls in DEVICES.items():
        for name, _ in cli_options(cls.Settings):
            assert f"--{name.replace('_', '-')}" in help_text, (kind, name)
    assert "scripted device options" in help_text and "--seed" in help_text and "--deadzone" in help_text
    assert "--fd" not in help_text  # cli=False: a Python-only field


@pytest.mark.parametrize("argv, message", [
    (["--device", "keyboard", "--seed", "3"], "--seed is not an option of the keyboard device"),
    (["--device", "scripted", "--opt", "bogus=1"], "device 'scripted' has no option 'bogus'"),
    (["--device", "scripted", "--duration", "0"], "duration must be positive"),
    (["--device", "spacemouse", "--deadzone", "1.5"], "deadzone must be in [0, 1)"),
    (["--device", "scripted", "--cpu", "4096"], "--cpu 4096: not a CPU this process may use"),
    (["--device", "scripted", "--spin-us", "-1"], "--spin-us must be 0 or more"),
])
def test_bad_device_options_are_one_clear_line(capsys, argv, message):
    assert main(["teleop", "--scene", "walls", *argv]) == 2  # refused before any zenoh session opens
    err = capsys.readouterr().err
    assert err.startswith("pathmod: error: ") and message in err and err.count("\n") == 1, err


# --- a device added as docs/extending.md says -------------------------------------------------
def guide_device_code() -> str:
    """The code block of docs/extending.md for ``recorder/devices/sweep.py``, verbatim."""
    with open(os.path.join(ROOT, "docs", "extending.md")) as f:
        blocks = re.findall(r"```python\n(.*?)```", f.read(), re.S)
    (code,) = [b for b in blocks if b.startswith("# recorder/devices/sweep.py\n")]
    return code


@pytest.fixture
def sweep_module():
    """Step 1 of the guide: the page's code as the module recorder/devices/sweep.py (step 2, the
    import line, is this fixture importing it)."""
    name = "recorder.devices.sweep"
    mod = types.ModuleType(name)
    mod.__package__ = "recorder.devices"
    sys.modules[name] = mod
    try:
        exec(compile(guide_device_code(), os.path.join(ROOT, "recorder", "devices", "sweep.py"), "exec"), mod.__dict__)
        yield mod
    finally:
        DEVICES.pop("sweep", None)
        sys.modules.pop(name, None)


def test_a_device_added_as_the_guide_says(rec, sweep_module, capsys):
    assert DEVICES["sweep"] is sweep_module.SweepDevice and DEVICES["sweep"].Settings is sweep_module.SweepSettings
    # step 3: `pathmod teleop --device sweep --scene walls --steps N`, into a recorder on loopback
    rc = main(["teleop", "--device", "sweep", "--scene", "walls", "--steps", "60", "--device-id", "guide-sweep",
               "--linger", "0.5", *zflags(rec)])
    out = capsys.readouterr().out
    assert rc == 0
    assert SUMMARY.search(out).group(1, 2, 4) == ("guide-sweep", "60", "200")  # its own default rate
    ep = wait_until(lambda: episode_of(rec, "guide-sweep"), 20)
    assert ep and ep["status"] == "complete" and ep["samples"] == 60 and ep["lost"] == 0
    scene = load_scene("walls")
    path = load_path(os.path.join(rec.s.store, ep["episode"], "recorded.msgpack"), scene.space)
    assert path.metadata["device_kind"] == "sweep"
    np.testing.assert_allclose(path.states, scene.space.interpolate(scene.start, scene.goal, np.linspace(0, 1, 60)),
                               atol=1e-12)
    # its option is checked when the device is made, and refused in one line
    assert main(["teleop", "--device", "sweep", "--scene", "walls", "--steps", "1", *zflags(rec)]) == 2
    assert "steps must be at least 2" in capsys.readouterr().err


# --- the summary, however the session ends --------------------------------------------------------
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_the_summary_is_printed_when_the_session_is_interrupted(rec, sig):
    dev = f"interrupted-{sig.name.lower()}"
    p = subprocess.Popen([sys.executable, "-m", "pathmod.cli", "teleop", "--device", "scripted", "--scene", "walls",
                          "--duration", "120", "--device-id", dev, *zflags(rec)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env(), cwd=ROOT)
    try:
        def stored():
            st = rec.streams.get(dev)
            return st is not None and st.episode is not None and len(st.episode.received) >= 200
        assert wait_until(stored, 60), "no samples reached the recorder"
        seen = len(rec.streams[dev].episode.received)
        p.send_signal(sig)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    m = SUMMARY.search(out)
    assert m, out
    sent = int(m.group(2))
    assert m.group(1) == dev and sent >= seen and float(m.group(3)) > 0
    # the device vanished mid-episode: the recorder closes it as interrupted, with what was sent
    ep = wait_until(lambda: episode_of(rec, dev), 30)
    assert ep and ep["status"] == "interrupted" and seen <= ep["samples"] <= sent
