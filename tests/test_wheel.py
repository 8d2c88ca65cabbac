"""An installed wheel works without the checkout: pathmod built into a wheel, installed into a
fresh venv in a temporary folder (the dependencies from this environment, nothing fetched), run
from there: every package imports from the venv, the four C paths build from the wheel's own
sources and load, and a benchmark runs (tools/wheel_check.py; by hand it runs them all)."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig

from conftest import ROOT


def test_an_installed_wheel_uses_the_c_paths_and_runs_a_benchmark():
    site = sysconfig.get_paths()["purelib"]
    r = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "wheel_check.py"), "--deps-from", site, "paper"],
                       capture_output=True, text=True, timeout=900)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    for line in ("every package imports from the venv", "the C path _collide.c builds and loads",
                 "the C path _distance.c builds and loads", "the C path _feedback.c builds and loads",
                 "the C path _topp.c builds and loads",
                 "pathmod bench paper --quick"):
        assert f"ok   {line}" in out, out
