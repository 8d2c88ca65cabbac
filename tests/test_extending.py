"""docs/extending.md, done exactly as the page says: its three example files (a strategy, a
post-processing stage, a checker) are taken from the page, written to disk, registered as the
page says, and used through settings and the CLI as the page says."""

from __future__ import annotations

import importlib
import os
import re
import sys

import numpy as np
import pytest

from pathmod.cli import main as cli_main
from pathmod.path import Path
from pathmod.repair import make_settings, repair

from _scenes import dip, line, side_wall

DOC = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "extending.md")


def _block(filename: str) -> str:
    """The page's code block whose first line is ``# filename``."""
    blocks = re.findall(r"```python\n(.*?)```", open(DOC).read(), re.S)
    found = [b for b in blocks if b.startswith(f"# {filename}\n")]
    assert len(found) == 1, f"docs/extending.md has no (single) block for {filename}"
    return found[0]


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """The page's three files in a directory on sys.path, imported (which registers them)."""
    d = tmp_path_factory.mktemp("extending")
    for name in ("my_strategy.py", "my_stage.py", "my_checker.py"):
        (d / name).write_text(_block(name))
    sys.path.insert(0, str(d))
    mods = {m: importlib.import_module(m) for m in ("my_strategy", "my_stage", "my_checker")}
    yield d, mods
    sys.path.remove(str(d))
    for m in mods:
        sys.modules.pop(m, None)


@pytest.fixture
def files(tmp_path):
    """A scene file and a path that dips into its wall, for the CLI."""
    sc = side_wall()
    (tmp_path / "side_wall.xml").write_text(sc.xml)
    np.save(tmp_path / "dip.npy", dip(sc))
    return sc, tmp_path


def test_a_strategy_is_one_file_and_one_registration(page, files):
    sc, d = files
    rep = repair(sc, Path(dip(sc), sc.space), make_settings(["straight", "random-walk"], {"straight": {"nodes": 3}}))
    assert rep.accepted and rep.result.strategy == "straight" and rep.result.verdict.strict_valid
    seg = [s for s in rep.result.attempts[0].segments if s.decision == "modify"]
    assert seg and all(s.fixed and s.strategy == "straight" and "3 node(s)" in s.note for s in seg)
    # the CLI, as the page says
    out = d / "out.npy"
    assert cli_main(["repair", str(d / "side_wall.xml"), str(d / "dip.npy"), "-o", str(out), "--method", "straight",
                     "--param", "straight.nodes=3"]) == 0
    assert np.array_equal(np.load(out), rep.path.states)  # no post-processing asked for in either


@pytest.mark.parametrize("param", ["straight.bogus=1", "straight.nodes=-1"])
def test_a_strategy_parameter_is_refused_before_any_work(page, files, param, capsys):
    sc, d = files
    assert cli_main(["repair", str(d / "side_wall.xml"), str(d / "dip.npy"), "-o", str(d / "o.npy"), "--method",
                     "straight", "--param", param]) == 2
    assert not (d / "o.npy").exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pathmod: error: straight")


def test_a_postprocess_stage_is_one_file_and_one_registration(page, files):
    sc, d = files
    q = np.repeat(line(sc, 21), 3, axis=0)  # every node three times: 63 nodes, 21 distinct
    rep = repair(sc, Path(q, sc.space), make_settings(["random-walk"], {"drop-close": {"tol": 0.05}},
                                                      postprocess=["drop-close"]))
    assert rep.accepted and rep.result.postprocess[0]["stage"] == "drop-close" and rep.result.postprocess[0]["kept"]
    # nodes 0.1 apart, tol 0.05: the repeats go, the distinct nodes stay (the last node is always kept)
    assert len(rep.path) == 22 and len(np.unique(rep.path.states, axis=0)) == 21
    with pytest.raises(ValueError, match="drop-close: unknown parameter"):
        make_settings(postprocess=["drop-close"], params={"drop-close": {"tolerance": 1}})
    np.save(d / "rep.npy", q)
    assert cli_main(["repair", str(d / "side_wall.xml"), str(d / "rep.npy"), "-o", str(d / "o.npy"), "--method",
                     "random-walk", "--postprocess", "drop-close", "--param", "drop-close.tol=0.05"]) == 0
    assert np.array_equal(np.load(d / "o.npy"), rep.path.states)


def test_a_checker_is_one_file_and_one_line_in_checkers(page, files, monkeypatch, capsys):
    from pathmod.validity import CHECKERS
    sc, d = files
    monkeypatch.setitem(CHECKERS, "mine", "my_checker:MyChecker")  # the page's one line
    mine = sc.checker("mine")
    assert mine.name == "mine" and not mine.supports_contacts
    q = dip(sc)
    assert np.array_equal(mine.valid_batch(q), sc.checker("mujoco").valid_batch(q))  # agrees with MuJoCo
    assert mine.edges_valid(q).sum() < len(q) - 1  # motion checks come from the base class
    # the CLI's --checker choices come from CHECKERS
    assert cli_main(["check", str(d / "side_wall.xml"), str(d / "dip.npy"), "--checker", "mine"]) == 0
    assert "checker mine" in capsys.readouterr().out
    # and the default pipeline runs on it (bridge without contact-guided corrections)
    rep = repair(sc, Path(q, sc.space), make_settings(seed=2), mine)
    assert rep.accepted and rep.result.verdict.strict_valid
