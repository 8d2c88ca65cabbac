import json

import numpy as np
import pytest

from conftest import run_cli


def test_scenes_list_and_export(tmp_path):
    r = run_cli("scenes")
    assert r.returncode == 0
    for n in ("narrow", "walls", "hook_rigid"):
        assert n in r.stdout
    r = run_cli("scenes", "export", "narrow", tmp_path)
    assert r.returncode == 0, r.stderr
    assert np.load(tmp_path / "narrow.original.npy").shape == (502, 7)
    # the exported MJCF is usable as a scene file on its own
    r = run_cli("check", tmp_path / "narrow.xml", tmp_path / "narrow.original.npy", "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["nodes"] == 502 and m["colliding_nodes"] == 77


def test_scenes_lists_every_builtin_without_its_optional_package(tmp_path):
    # issue 21: right after the README's demo install (no dm_control, no gymnasium) `pathmod
    # scenes` listed five scenes and exited 2 on the Jaco; a missing package is marked instead.
    # The packages are hidden as a missing one is (find_spec answers None for them).
    import subprocess
    import sys
    from conftest import ROOT, child_env
    from pathmod.scenes import BUILTIN
    code = ("import sys; sys.modules['dm_control'] = None; sys.modules['gymnasium'] = None\n"
            "from pathmod.cli import main; sys.exit(main(['scenes']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=child_env(),
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr
    lines = {ln.split()[0]: ln for ln in r.stdout.splitlines() if ln.strip()}
    assert set(lines) == set(BUILTIN)
    assert "[needs dm_control: pip install 'pathmod[robots]']" in lines["jaco_shelf"]
    assert "[needs gymnasium: pip install 'pathmod[robots]']" in lines["pusher_table"]
    assert "needs" not in lines["walls"] and "resolution 0.05" in lines["walls"]


def test_help_texts_describe_every_argument():
    # issue 21: `scenes --help` described none of its arguments, check/repair's omitted URDF and
    # --agent's the fixed-base-arm rule
    r = run_cli("scenes", "--help")
    assert r.returncode == 0
    for arg in ("{list,export}", "name", "dir"):
        line = next(ln for ln in r.stdout.splitlines() if ln.strip().startswith(arg))
        assert len(line.split()) > 1, line  # a description beside the argument
    for cmd in ("check", "repair"):
        text = " ".join(run_cli(cmd, "--help").stdout.split())
        assert "URDF" in text and "fixed-base arm" in text, text


def test_repair_random_walk_writes_output_and_exit_code(tmp_path):
    run_cli("scenes", "export", "walls", tmp_path)
    out = tmp_path / "out.msgpack"
    r = run_cli("repair", "walls", tmp_path / "walls.original.npy", "-o", out, "--method", "random-walk",
                "--directions", 6, "--max-steps", 5, "--step-size", 0.1, "--seed", 2, "--json", tmp_path / "r.json")
    # random walk leaves invalid edges on walls: not accepted, exit 1, but the file is written
    assert r.returncode == 1, r.stderr
    assert "before" in r.stdout and "after" in r.stdout and "NOT ACCEPTED" in r.stdout
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["after"]["colliding_nodes"] == 0 and rep["after"]["invalid_edges"] > 0
    from pathmod.path import Path
    assert Path.from_msgpack(out.read_bytes()).metadata["scene"] == "walls"


def test_repair_accepted_exits_zero(tmp_path):
    q = np.zeros((10, 7)); q[:, 0] = np.linspace(0, 2, 10); q[:, 3] = 1
    np.save(tmp_path / "free.npy", q)
    r = run_cli("repair", "walls", tmp_path / "free.npy", "-o", tmp_path / "o.npy", "--query", "path",
                "--method", "random-walk")
    assert r.returncode == 0, r.stdout + r.stderr
    assert np.array_equal(np.load(tmp_path / "o.npy"), q)


@pytest.mark.parametrize("args,msg", [
    (("check", "atlantis", "x.npy"), "unknown scene"),
    (("check", "walls", "/nonexistent.npy"), "no such file"),
    (("check", "walls", "{bad6}"), "dimension"),
    (("check", "walls", "{nan}"), "NaN"),
    (("repair", "walls", "{nan}", "-o", "{out}"), "NaN"),
    (("repair", "walls", "{good}", "-o", "{out}", "--method", "nope"), "unknown strategy"),
    (("repair", "walls", "{good}", "-o", "{out}", "--directions", "0"), "directions"),
    (("repair", "walls", "{good}", "-o", "{out}", "--param", "shortcut.bogus=1"), "unknown parameter"),
    (("repair", "walls", "{good}", "-o", "{out}", "--param", "shortcutt.max_steps=1"), "no part"),
    (("check", "walls", "{good}", "--resolution", "-1"), "resolution"),
    (("check", "walls", "{good}", "--agent", "nobody"), "no body"),
])
def test_errors_print_one_line_and_exit_2(tmp_path, args, msg):
    np.save(tmp_path / "bad6.npy", np.zeros((3, 6)))
    nan = np.zeros((3, 7)); nan[:, 3] = 1; nan[1, 0] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    good = np.zeros((3, 7)); good[:, 3] = 1
    np.save(tmp_path / "good.npy", good)
    files = {"bad6": tmp_path / "bad6.npy", "nan": tmp_path / "nan.npy", "good": tmp_path / "good.npy",
             "out": tmp_path / "o.npy"}
    r = run_cli(*[a.format(**files) for a in args])
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert not (tmp_path / "o.npy").exists()  # refused before any repair ran
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pathmod: error:") and msg in lines[0], r.stderr


def test_bench_paper_quick(tmp_path):
    out = tmp_path / "paper.json"
    r = run_cli("bench", "paper", "--quick", "--json", out, "--scenes", "narrow,hook_rigid")
    assert r.returncode == 0, r.stderr
    assert "Table 1" in r.stdout and "Table 3" in r.stdout and "Random Walk" in r.stdout
    data = json.loads(out.read_text())
    hook = [x for x in data["results"] if x["scene"] == "hook_rigid"][0]
    assert hook["random_walk"]["solved"] == 0  # the paper's result: it fails Hook-Rigid
    assert hook["random_walk"]["stats"]["colliding_nodes"]["mean"] == 0


def test_python_dash_m_pathmod_is_the_command():
    import subprocess
    import sys
    from conftest import ROOT, child_env
    r = subprocess.run([sys.executable, "-m", "pathmod", "scenes"], capture_output=True, text=True, timeout=120,
                       env=child_env(), cwd=ROOT)
    assert r.returncode == 0 and "walls" in r.stdout, r.stderr
    r = subprocess.run([sys.executable, "-m", "pathmod", "check", "walls", "no-such.npy"], capture_output=True,
                       text=True, timeout=120, env=child_env(), cwd=ROOT)
    assert r.returncode == 2 and r.stderr.startswith("pathmod: error:"), r.stderr


def test_an_uncertified_sweep_is_said_on_the_verdict_line(tmp_path):
    """With nativeccd off MuJoCo's distances give no bound, so sweep certifies nothing: the
    result line says so instead of a bare ACCEPTED (and a certified repair says nothing)."""
    from _scenes import gap_wall
    from pathmod.cli import sweep_caveat
    xml = gap_wall().xml
    off = tmp_path / "gap_wall_legacy.xml"
    off.write_text(xml.replace("<option ", '<option><flag nativeccd="disable"/></option>\n  <option ', 1))
    path = tmp_path / "p.npy"
    np.save(path, np.array([[0, 0, 0, 1, 0, 0, 0], [2, 0, 0, 1, 0, 0, 0]], float))
    r = run_cli("repair", off, path, "-o", tmp_path / "r.npy", "--seed", "1", "--checker", "mujoco")
    line = [x for x in r.stdout.splitlines() if x.startswith("result:")][0]
    assert r.returncode == 0 and line.startswith("result: ACCEPTED (motion between checked states not certified"), r.stdout
    assert "nativeccd" in line
    on = tmp_path / "gap_wall.xml"
    on.write_text(xml)
    r = run_cli("repair", on, path, "-o", tmp_path / "r2.npy", "--seed", "1", "--checker", "mujoco")
    line = [x for x in r.stdout.splitlines() if x.startswith("result:")][0]
    assert r.returncode == 0 and line.startswith("result: ACCEPTED in "), r.stdout
    assert sweep_caveat({"sweep": {"grazing": 2, "left": 1}}).startswith(" (1 edge(s) graze")
    assert sweep_caveat({"sweep": {"grazing": 2, "left": 0}}) == "" == sweep_caveat({})


def test_library_commands_exit_without_the_last_garbage_collections(tmp_path, monkeypatch):
    """`run` (the console script) freezes the collector after a library command: the interpreter's
    final collections over everything a repair made took 200-700 ms of wall (issue #19); the
    result is written all the same. Networked and other commands exit as Python does."""
    import gc

    from pathmod import cli
    from pathmod.scenes import load_scene
    frozen = []
    monkeypatch.setattr(gc, "freeze", lambda: frozen.append(True))
    path = tmp_path / "walls.npy"
    load_scene("walls").original_path().save(str(path))
    out = tmp_path / "out.npy"
    assert cli.run(["repair", "walls", str(path), "-o", str(out)]) == 0
    assert frozen == [True] and out.stat().st_size > 0
    assert cli.run(["check", "walls", str(out)]) == 0 and frozen == [True, True]
    monkeypatch.setattr(cli, "main", lambda argv: 0)
    assert cli.run(["router"]) == 0 and frozen == [True, True]
