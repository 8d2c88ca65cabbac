"""Issue 18 item 7: the time budget bounds the whole command (the input's metrics, the
strategies, post-processing, sweep, the verdicts and the quality figures), measured on a work
clock with a deliberately slow checker (tests/_slow.py): no timing, no flake."""

import numpy as np
import pytest

from _slow import SlowChecker, Work, work_clock
from pathmod import cli
from pathmod.scenes import load_scene
from pathmod.validity import CHECKERS


@pytest.fixture
def slow(monkeypatch):
    monkeypatch.setitem(CHECKERS, "slow", "_slow:SlowChecker")
    return work_clock(monkeypatch)


@pytest.mark.parametrize("budget", [3.0, 12.0, 40.0])
def test_repair_ends_within_the_budget_with_a_slow_checker(slow, tmp_path, capsys, budget):
    """jaco_shelf's operator path with every check costing 1 ms: the input's metrics alone cost
    2.6 s of work, the whole command unbounded 70.8 s (the bridge 35.6 s). Before, the budget
    started after the input's metrics, and the search's overshoot, the verdicts and the quality
    figures ran past it: 3 s ended after 15.3 s of work, 12 s after 16.2 s. Now 3.16, 12.63 and
    42.03 s (40 s: ACCEPTED, post-processing cut short), each with its verdict."""
    scene = load_scene("jaco_shelf")
    p = tmp_path / "in.npy"
    np.save(p, scene.original_path().states)
    code = cli.main(["repair", "jaco_shelf", str(p), "-o", str(tmp_path / "out.npy"), "--checker", "slow",
                     "--time-budget", str(budget), "--json", str(tmp_path / "r.json")])
    spent = Work.done * 1e-3
    out = capsys.readouterr().out
    assert spent <= 1.1 * budget, (spent, out)
    assert "result: ACCEPTED" in out or f"result: NOT ACCEPTED: time budget ({budget:g} s) ran out" in out, out
    assert code == (0 if "result: ACCEPTED" in out else 1)
    assert (tmp_path / "out.npy").exists()
