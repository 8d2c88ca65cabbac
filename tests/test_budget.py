"""Issue 18 item 7: the time budget bounds the whole command (the input's metrics, the
strategies, post-processing, sweep, the verdicts and the quality figures), measured on a work
clock with a deliberately slow checker (tests/_slow.py): no timing, no flake."""

import json

import numpy as np
import pytest

from _slow import Work, work_clock
from pathmod import cli
from pathmod.scenes import load_scene
from pathmod.validity import CHECKERS


@pytest.fixture
def slow(monkeypatch):
    monkeypatch.setitem(CHECKERS, "slow", "_slow:SlowChecker")
    monkeypatch.setitem(CHECKERS, "slow-fcl", "_slow:SlowFcl")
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


@pytest.fixture
def bridges(monkeypatch, slow):
    """Each bridge call's (start, end, the modifier's deadline) on the work clock."""
    from pathmod.strategies.bridge import Bridge
    calls, real = [], Bridge.modify

    def timed(self, segment, ctx):
        t0 = slow.monotonic()
        try:
            return real(self, segment, ctx)
        finally:
            calls.append((t0, slow.monotonic(), ctx.deadline))
    monkeypatch.setattr(Bridge, "modify", timed)
    return calls


@pytest.mark.parametrize("scene_name,checker,budget", [("pusher_table", "slow-fcl", 13.0),
                                                        ("jaco_shelf", "slow", 40.0)])
def test_the_bridge_keeps_its_deadline_and_the_verdict_holds(slow, bridges, tmp_path, capsys, scene_name,
                                                            checker, budget):
    """FCL on gymnasium's pusher, and dm_control's Jaco, with every state checked costing 1 ms of
    work: a bridge found before the modifier's deadline used to run its checks after the search
    (its shortcut, its strict check) to the end: the pusher's last bridge ended 1.70 s of work past
    the deadline, the Jaco's 8.87 s (12.8 s of strict check), the time kept for the path's
    verdict. Now each bridge ends within one state of its deadline (0.04 s, 0.01 s measured),
    keeping the bridge it found unverified (the path's verdict checks it on both grids), and the
    verdict printed is what an independent check of the written path finds."""
    from independent import Independent
    from pathmod.validity.motion import STRICT_FACTOR, edge_states
    scene = load_scene(scene_name)
    p = tmp_path / "in.npy"
    np.save(p, scene.original_path().states)
    code = cli.main(["repair", scene_name, str(p), "-o", str(tmp_path / "out.npy"), "--checker", checker,
                     "--time-budget", str(budget), "--json", str(tmp_path / "r.json")])
    spent = slow.monotonic() - slow.t0
    out = capsys.readouterr().out
    assert spent <= 1.1 * budget, (spent, out)
    assert bridges and all(end <= deadline + 0.05 for _, end, deadline in bridges), bridges
    assert any(t0 < deadline for t0, _, deadline in bridges)  # a bridge ran, before the deadline
    report = json.load(open(tmp_path / "r.json"))
    after = report["after"]
    assert after is not None and after["colliding_nodes"] is not None, out  # judged, not cut
    states = np.load(tmp_path / "out.npy")
    ind = Independent(scene)
    nodes = ind.mj_colliding(states)
    assert int(nodes.sum()) == after["colliding_nodes"], out
    dense, _ = edge_states(scene.space, states, np.arange(len(states) - 1),
                           (scene.resolution / STRICT_FACTOR,))
    clean = not nodes.any() and not ind.mj_colliding(dense).any()
    assert ("result: ACCEPTED" in out) == clean == (code == 0), out


def test_a_hard_stop_inside_a_strategy_keeps_the_segments_it_fixed(slow):
    """The repair's hard stop falling inside step 4 (here with no soft deadline at all, so the
    bridge runs into it): the segments fixed before it are kept in the returned path, which is
    not judged (no check can run) and says so. Before, the whole attempt's work was dropped:
    the input came back unchanged (109 colliding nodes by the independent check; now 105, four
    of the pusher's six invalid segments bridged before the stop)."""
    from independent import Independent
    from pathmod.modifier import modify
    from pathmod.repair import make_settings
    scene = load_scene("pusher_table")
    path = scene.original_path()
    checker = scene.checker("slow-fcl")
    settings = make_settings(["bridge"], postprocess=())
    t0 = slow.monotonic()
    result = modify(path, checker, settings, scene.start, scene.goal, scene=scene, stop=t0 + 4.0)
    assert slow.monotonic() - t0 <= 4.0 + 0.05
    assert not result.accepted
    (reason,) = result.verdict.reasons
    assert "ran out while repairing bridge's path: the partial path is returned, not judged" in reason, reason
    (attempt,) = result.attempts
    fixed = [r for r in attempt.segments if r.decision == "modify" and r.fixed]
    cut = [r for r in attempt.segments if r.note == "cut by the time budget's hard stop"]
    assert fixed and len(cut) == 1 and f"({len(fixed)} of " in reason
    ind = Independent(scene)
    before, after = int(ind.mj_colliding(path.states).sum()), int(ind.mj_colliding(result.path.states).sum())
    assert after < before, (before, after)
