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


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nprint(' '.join(sorted(sys.modules)))"], capture_output=True,
                         text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    return {m.split(".")[0] for m in out.stdout.split()} | set(out.stdout.split())


def test_importing_the_command_line_imports_no_numpy_nor_mujoco():
    """`pathmod.cli` imports the library inside the commands that use it (issue #19)."""
    mods = _modules_after("import sys, pathmod.cli\npathmod.cli.build_parser(benchmarks=False, plugins=False)")
    assert not mods & {"numpy", "mujoco", "fcl", "pathmod.scene", "pathmod.repair"}, mods


def test_pathmod_help_lists_every_command_without_numpy():
    """`pathmod --help` (and a plugin command's help) imports only what its parser needs: the
    device options of `teleop` (numpy, through the devices' modules) only for `teleop`, `serve`'s
    settings only for `serve` (issue #19)."""
    code = ("import contextlib, io, sys\nfrom pathmod.cli import main\nout = io.StringIO()\n"
            "with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):\n    main([{}])\n"
            "assert {!r} in out.getvalue(), out.getvalue()")
    mods = _modules_after(code.format("'--help'", "teleop "))
    assert not mods & {"numpy", "mujoco", "recorder.devices", "services.settings"}, mods & {"numpy", "mujoco", "recorder.devices", "services.settings"}
    mods = _modules_after(code.format("'recorder', '--help'", "--episode"))
    assert not mods & {"numpy", "mujoco", "recorder.devices"}, mods & {"numpy", "recorder.devices"}
    # the command asked for gets its whole parser
    mods = _modules_after(code.format("'teleop', '--help'", "scripted device options"))
    assert "recorder.devices" in mods
    mods = _modules_after(code.format("'serve', 'repair', '--help'", "--workers"))
    assert "services.settings" in mods


def test_bench_imports_only_the_benchmark_it_runs():
    """`pathmod bench --help` lists every benchmark from its docstring without importing one (or
    numpy); `pathmod bench NAME` imports NAME's module alone (issue #19)."""
    code = ("import contextlib, io, sys\nfrom pathmod.cli import main\nout = io.StringIO()\n"
            "with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):\n    main({})\n"
            "assert {!r} in out.getvalue(), out.getvalue()")
    mods = _modules_after(code.format(["bench", "--help"], "the paper's Tables 1-3 on our scenes"))
    assert not {m for m in mods if m.startswith("benchmarks.")} and "numpy" not in mods, sorted(mods)
    mods = _modules_after(code.format(["bench", "paper", "--help"], "--seeds"))
    assert "benchmarks.paper" in mods and "benchmarks.compare" not in mods and "benchmarks.load" not in mods


def test_a_library_command_loads_no_networked_plugin(tmp_path):
    """`pathmod check` and `repair` do not import services, recorder, zenoh or msgspec: their commands
    are not registered when a library command runs (they were 30-60 ms of each repair's start)."""
    path = tmp_path / "walls.npy"
    code = ("import sys\nfrom pathmod.scenes import load_scene\nfrom pathmod.cli import main\n"
            f"load_scene('walls').original_path().save({str(path)!r})\n"
            f"rc = main(['check', 'walls', {str(path)!r}])\nassert rc == 0, rc")
    mods = _modules_after(code)
    assert "pathmod.metrics" in mods  # the command ran
    assert not mods & {"services", "recorder", "zenoh", "msgspec"}, mods & {"services", "recorder", "zenoh", "msgspec"}


def test_the_command_lines_constants_are_the_librarys():
    from pathmod import cli, repair
    assert cli.DEFAULT_TIME_BUDGET == repair.DEFAULT_TIME_BUDGET
    assert set(cli.LIBRARY_COMMANDS) <= set(cli.build_parser(benchmarks=False)._subparsers._group_actions[0].choices)
