"""Every module of pathmod, recorder and services imports alone, first, in a fresh process: no
import circle, no module that works only after another one was imported (issue #11)."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tools"))

import import_each  # noqa: E402


def test_every_module_imports_alone_first_in_a_fresh_process():
    names = import_each.modules()
    assert {"pathmod.modifier", "pathmod.validity.motion", "recorder.service", "services.repair_service"} <= set(names)
    r = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "import_each.py")], capture_output=True,
                       text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"{len(names)} of {len(names)} modules import alone" in r.stdout


def test_a_module_that_needs_another_imported_first_is_caught(tmp_path):
    """The check can fail: a two-module circle where ``a`` works only if ``b`` was imported first."""
    pkg = tmp_path / "circ"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from circ.b import B\nA = 1\n")
    (pkg / "b.py").write_text("from circ.a import A\nB = 2\n")
    sys.path.insert(0, str(tmp_path))
    try:
        assert "cannot import name" in import_each.import_in_fork("circ.a")
        assert import_each.import_in_fork("circ") is None
    finally:
        sys.path.remove(str(tmp_path))


def test_the_command_line_does_not_set_up_mujocos_gl_unless_asked():
    """``pathmod.cli`` (the ``pathmod`` command) renders nothing, so MuJoCo is imported without its
    GL context (glfw, a third of its import); a MUJOCO_GL the user set is kept."""
    code = "import sys, os, pathmod.cli, mujoco; print('glfw' in sys.modules, os.environ['MUJOCO_GL'])"
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True,
                         timeout=120).stdout.split()
    assert out == ["False", "disable"]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120,
                         env={**env, "MUJOCO_GL": "glfw"}).stdout.split()
    assert out == ["True", "glfw"]
