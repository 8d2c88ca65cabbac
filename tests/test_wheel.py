"""An installed wheel works without the checkout: pathmod built into a wheel, installed into a
fresh venv in a temporary folder (the dependencies from this environment, nothing fetched), run
from there: the wheel carries the four C libraries built at install time, every package imports
from the venv, each C path loads its library from there with no compiler (nothing compiled at
first use), and a benchmark runs (tools/wheel_check.py; by hand it runs them all)."""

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
    for line in ("the wheel carries the 4 C libraries", "every package imports from the venv",
                 *(f"the C path {src} loads its library built at install"
                   for src in ("_collide.c", "_distance.c", "_feedback.c", "_topp.c")),
                 "nothing compiled at first use", "pathmod bench paper --quick"):
        assert f"ok   {line}" in out, out


def test_the_install_time_build_uses_the_locked_mujoco():
    """pip gives the build environment no constraints: pyproject.toml pins the MuJoCo the C loops
    compile against at install, and it must be the locked one, or the installed libraries never
    match the installed MuJoCo and every first use compiles again (tools/lock.sh copies it)."""
    import re
    import tomllib
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        requires = tomllib.load(f)["build-system"]["requires"]
    (pin,) = [r for r in requires if r.startswith("mujoco-core")]
    with open(os.path.join(ROOT, "constraints.txt")) as f:
        locked = dict(re.findall(r"^([\w.-]+)==(\S+)", f.read(), re.M))
    assert pin == f"mujoco-core=={locked['mujoco-core']}" and locked["mujoco"] == locked["mujoco-core"], (pin, locked.get("mujoco"))


def test_a_reused_build_directory_keeps_only_the_library_of_the_current_source(tmp_path):
    """A build directory that already holds a library built for an older source (another name,
    ``cbuild.prebuilt_name``) gets the new one in its place, not beside it: the wheel built from a
    checkout whose C source changed since its last build carried both (tools/wheel_check.py:
    "the wheel carries the 4 C libraries" failed)."""
    from setuptools import Distribution, Extension
    from pathmod.validity import cbuild
    ext = Extension("pathmod.pathmod_topp", [os.path.join(ROOT, "pathmod", "_topp.c")])
    cmd = cbuild.BuildC(Distribution({"name": "pathmod", "ext_modules": [ext]}))
    cmd.build_lib, cmd.build_temp = str(tmp_path / "lib"), str(tmp_path / "tmp")
    cmd.ensure_finalized()
    out = cmd.get_ext_fullpath(ext.name)
    os.makedirs(os.path.dirname(out))
    stale = os.path.join(os.path.dirname(out), "pathmod_topp_0123456789abcdef.so")
    open(stale, "wb").close()
    other = os.path.join(os.path.dirname(out), "pathmod_feedback_0123456789abcdef.so")
    open(other, "wb").close()
    cmd.build_extension(ext)
    assert os.path.isfile(out) and not os.path.exists(stale) and os.path.exists(other)
