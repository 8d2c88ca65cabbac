"""(Over 400 lines: every strategy against the same scenes and cases, one section each.)

The repair strategies: each fixes what it is meant to, reports what it cannot, and is
deterministic; the default pipeline handles the trivial and bad cases."""

from __future__ import annotations

import sys
import time
import types

import numpy as np
import pytest

from pathmod.modifier import ModifierSettings, modify
from pathmod.modifier import lookup
from pathmod.standard_parts import strict_valid
from pathmod.path import Path
from pathmod.repair import DEFAULT_METHODS, make_settings, repair
from pathmod.scenes import load_scene

from _scenes import cage, closed_wall, dip, gap_wall, line, side_wall


def _run(scene, states, methods, seed=0, post=(), params=None, start=None, goal=None, time_budget=None):
    checker = scene.checker()
    s = ModifierSettings(strategies=tuple(methods), postprocess=tuple(post), seed=seed, params=params or {},
                         time_budget=time_budget)
    path = Path(states, scene.space)
    r = modify(path, checker, s, scene.start if start is None else start, scene.goal if goal is None else goal,
               scene=scene)
    return r, checker


def _segments(r):
    return [s for a in r.attempts for s in a.segments if s.decision == "modify"]


# --- bridge ------------------------------------------------------------------------------
def test_bridge_finds_the_gap_and_the_result_passes_strict():
    sc = gap_wall()
    r, checker = _run(sc, line(sc), ["bridge"])
    assert r.accepted, r.verdict.reasons
    assert r.verdict.strict_valid and strict_valid(r.path, checker)
    assert np.allclose(r.path.states[0], sc.start) and np.allclose(r.path.states[-1], sc.goal)
    # it went through the gap (y > 0.6 somewhere near the wall)
    q = r.path.states
    dense = np.vstack([sc.space.interpolate(a, b, np.linspace(0, 1, 50)) for a, b in zip(q[:-1], q[1:])])
    near = np.abs(dense[:, 0] - 1.0) < 0.05
    assert near.any() and (dense[near, 1] > 0.6).all()


def test_bridge_is_deterministic():
    sc = gap_wall()
    # the 20 s safety limit lifted: on a loaded machine it fired and cut one of the runs short
    slow = {"bridge": {"time_limit": 3600}}
    a, _ = _run(sc, line(sc), ["bridge"], seed=3, params=slow)
    b, _ = _run(sc, line(sc), ["bridge"], seed=3, params=slow)
    c, _ = _run(sc, line(sc), ["bridge"], seed=4, params=slow)
    assert np.array_equal(a.path.states, b.path.states)
    assert a.accepted and c.accepted


def test_bridge_on_an_arm_stops_searching_once_good_enough():
    # good_enough 1000: any first search is good enough, so the result is that of one search;
    # good_enough 1 (never reached here): every search runs and the shortest stretch is kept
    sc = load_scene("arm_shelf")
    q = sc.original_path().states
    # (the first samples in the whole margin's box, ``joint_box_first`` 1: the tight first box
    # makes seed 1's first search the shortest of three, so every search would give its path)
    run = lambda **b: _run(sc, q, ["bridge"], seed=1,
                           params={"bridge": {"time_limit": 3600, "joint_box_first": 1.0, **b}})[0]
    one, enough = run(joint_tries=1), run(joint_tries=3, good_enough=1000)
    assert one.accepted and enough.accepted
    assert np.array_equal(one.path.states, enough.path.states)
    every, again = run(joint_tries=3, good_enough=1), run(joint_tries=3, good_enough=1)
    assert every.accepted and np.array_equal(every.path.states, again.path.states)
    assert not np.array_equal(every.path.states, one.path.states)


def test_a_joint_space_bridge_makes_no_retractor_it_would_not_use(monkeypatch):
    # no shifted hints in joint space by default, so no contact corrections: its MjData was
    # 0.6 ms of a 20 ms repair
    from pathmod.strategies import retraction
    sc = load_scene("arm_shelf")

    def refuse(*a, **k):
        raise AssertionError("a Retractor was made")
    monkeypatch.setattr(retraction.Retractor, "__init__", refuse)
    assert repair(sc, sc.original_path(), make_settings(seed=0)).accepted


def test_bridge_on_arm_shelf_takes_the_way_over_the_board():
    # arm_shelf has two ways around its top board: over it (the elbow stays >= 0, ~2.7 rad) and
    # under it (the shoulder dips, the elbow bends back below -1, ~5.5 rad); shortcutting never
    # moves a path from one to the other. Sampling the operator's box first finds the way over
    # on every seed here; sampling the whole bounds at once (margin 1) goes under on some.
    sc = load_scene("arm_shelf")
    path = sc.original_path()
    checker = sc.checker()

    def run(seed, **bridge):
        rep = repair(sc, path, make_settings(seed=seed, params={"bridge": {"time_limit": 3600, **bridge}}), checker)
        assert rep.accepted and rep.result.verdict.strict_valid
        return rep.path

    seeds = range(6)
    boxed = [run(s) for s in seeds]
    assert all(p.states[:, 2].min() > -0.3 for p in boxed)
    assert max(p.length() for p in boxed) < 1.6 * path.length()
    assert np.array_equal(run(0).states, boxed[0].states)  # same seed, same path
    anywhere = [run(s, joint_box_margin=1.0) for s in seeds]
    assert any(p.states[:, 2].min() < -1.0 for p in anywhere)


def test_partial_shortcut_takes_out_a_one_joint_detour_on_arm_shelf():
    # over the board, some searches swing the yaw past the shelf (below 0, the goal's yaw) and
    # back: no straight shortcut removes that, one joint interpolated alone (the default
    # pipeline's partial-shortcut) does
    sc = load_scene("arm_shelf")
    path, checker = sc.original_path(), sc.checker()
    # (the bridge this was written on makes that detour on these seeds: its first samples span
    # the whole margin's box, ``joint_box_first`` 1, and it searches on the checker's grid; the
    # default's tight first box avoids the detour there)
    without = ("shortcut", "reduce-vertices", "resample")
    wide = {"bridge": {"joint_box_first": 1.0, "joint_sparse_search": False}}
    fixed = 0
    for seed in (0, 2, 4):
        straight = repair(sc, path, make_settings(seed=seed, postprocess=without, params=wide), checker).path
        default = repair(sc, path, make_settings(seed=seed, params=wide), checker)
        assert default.accepted and default.result.verdict.strict_valid
        assert straight.states[:, 0].min() < -0.3  # the detour
        fixed += default.path.states[:, 0].min() > -0.05 and default.path.length() < 0.8 * straight.length()
    assert fixed >= 2


def test_bridge_failure_is_reported_and_widened_not_hidden():
    sc = closed_wall()
    states = line(sc)
    params = {"bridge": {"max_samples": 150, "time_limit": 0.3, "widen": 2}}
    r, checker = _run(sc, states, ["bridge"], params=params)
    assert not r.accepted
    segs = _segments(r)
    assert segs and all(s.fixed is False for s in segs)
    assert "widened" in segs[0].note or "bridge over" in segs[0].note
    assert segs[0].note.count("failed") >= 2  # the first try and at least one widening
    assert "not fixed" in segs[0].note
    # the unfixed segment is returned as it was: the colliding nodes are still there
    assert np.array_equal(r.path.states, states)
    assert r.verdict.metrics.colliding_nodes > 0


def test_bridge_attempts_take_turns_so_a_hopeless_one_does_not_spend_its_whole_budget():
    """A line through a closed box: the segment entering it has an anchor inside the box, from
    which no bridge exists, and only its widening (over the segment leaving it) has one. The
    attempts run in rounds (``first_samples``, doubling), so the widened one is found after the
    hopeless one spent its first round, not its whole ``max_samples``: the same kind of repair
    for a fraction of the checks of trying them one after the other."""
    sc = cage()
    states = line(sc)
    checker = sc.checker()
    assert not checker.valid_batch(states).all() and checker.is_valid(states[50])  # inside the box
    slow = {"time_limit": 3600, "max_samples": 2000}
    rounds, _ = _run(sc, states, ["bridge"], params={"bridge": {**slow, "first_samples": 100}})
    one_by_one, _ = _run(sc, states, ["bridge"], params={"bridge": {**slow, "first_samples": 2000}})
    for r in (rounds, one_by_one):
        assert r.accepted and strict_valid(r.path, checker)
        (seg,) = [s for s in _segments(r)]
        assert "widened" in seg.note and "bridge over 28:43" in seg.note, seg.note
    assert "failed (2000 samples)" in _segments(one_by_one)[0].note  # the hopeless attempt, all of it
    assert "left after 100 samples" in _segments(rounds)[0].note  # its first round only
    assert rounds.checks < one_by_one.checks / 3, (rounds.checks, one_by_one.checks)


def test_a_widening_on_one_side_keeps_the_good_anchor_of_the_other():
    """The cage's entering segment (28:43) has its second anchor in the box: widening on that
    side alone (over the segment leaving the box) is enough. With ``one_sided`` (the default)
    the attempts widen one side, then the other, then both, so the bridge found keeps the
    first anchor (27) and replaces only 28:73; widened on both sides at once (the old order)
    it also moved the first anchor away into the valid run (12:73)."""
    sc = cage()
    states = line(sc)
    one, checker = _run(sc, states, ["bridge"])
    both, _ = _run(sc, states, ["bridge"], params={"bridge": {"one_sided": False}})
    for r in (one, both):
        assert r.accepted and strict_valid(r.path, checker)
    assert "widened to nodes 28:73" in _segments(one)[0].note, _segments(one)[0].note
    assert "widened to nodes 12:73" in _segments(both)[0].note, _segments(both)[0].note


def test_attempts_with_the_same_anchor_grow_one_tree():
    """A segment's attempts share the tree rooted at an anchor they have in common: what one
    attempt explored from there (valid on the same grid) is where the next one starts."""
    from pathmod.parts import Context
    from pathmod.search_checks import Coarse
    from pathmod.strategies.bridge import BridgeParams, _Planner
    sc = cage()
    states, checker = line(sc), sc.checker()
    ctx = Context(checker=checker, rng=np.random.default_rng(0))
    trees = {}
    qa, qb, qc = states[27], states[50], states[73]  # outside, in the box, outside past it
    first = _Planner(ctx, BridgeParams(), time.monotonic() + 3600, Coarse(checker))
    first.trees, first.limit = trees, 50
    assert first.solve(qa, qb, states[28:50], ctx.rng)[0] is None  # no way into the box
    (left, _) = trees.values()
    grown = left.n
    assert grown > 1
    second = _Planner(ctx, BridgeParams(), time.monotonic() + 3600, Coarse(checker))
    second.trees = trees
    nodes, _ = second.solve(qa, qc, states[28:73], ctx.rng)
    assert nodes is not None and len(trees) == 3 and trees[qa.tobytes()] is left and left.n >= grown


def test_a_widening_does_not_start_inside_an_earlier_replacement():
    """A widened segment whose first anchor was replaced by an earlier segment's bridge starts
    where that replacement starts (it supersedes it whole): bridged from the replaced anchor,
    the input's nodes between the two starts came back (spirelli seed 0: 21 colliding nodes)."""
    from pathmod.parts import Segment
    from pathmod.strategies.bridge import _clear_of
    seg = Segment("invalid", 97, 179, 96, 179)
    assert _clear_of(seg, [(45, 65), (65, 112)]) == Segment("invalid", 65, 179, 64, 179)
    assert _clear_of(seg, [(45, 65), (113, 129)]) == seg  # anchor 96 is still on the path
    assert _clear_of(seg, [(0, 100)]) == Segment("invalid", 0, 179, None, 179)  # from the start
    assert _clear_of(seg, None) == seg


def test_in_each_round_the_attempt_whose_trees_reach_least_goes_first(monkeypatch):
    """The rounds' order (``order_by_reach``, the default on triangle meshes): after the first round, the open attempts take
    their turns by the share of their samples that their trees reached in one extension, the
    lowest first. A constructed case on the cage's entering segment, its attempts' searches
    replaced by scripted ones: the segment's own (28:43) reaches 30% of its samples and never
    connects, its widening on the right (28:73) 0% and connects at its 600th sample, the others
    20%, never. With the order, 28:73 resumes first in round 2 and 28:43 is left after its 500
    samples of round 1; in the old order 28:43 spent its 1,000 of round 2 before."""
    from pathmod.strategies import bridge as B
    rates = {(28, 43): 0.3, (28, 73): 0.0}

    def scripted(self, lv, budget, ctx):
        span = (lv.seg.lo, lv.seg.hi)
        lv.gen = lv.gen or object()
        win = span == (28, 73) and budget >= 600
        lv.paused = 600 if win else budget
        lv.planner = types.SimpleNamespace(reached=rates.get(span, 0.2) * lv.paused)
        if win:
            lv.done, lv.samples = True, 600
            return [], 0, "", True
        return None
    monkeypatch.setattr(B.Bridge, "_advance", scripted)
    sc = cage()
    notes = {}
    for order in (True, False):
        r, _ = _run(sc, line(sc), ["bridge"], params={"bridge": {"order_by_reach": order}})
        notes[order] = _segments(r)[0].note
    assert "bridge over 28:43 left after 500 samples" in notes[True], notes[True]
    assert "widened to nodes 28:73" in notes[True] and "in 600 sample(s)" in notes[True], notes[True]
    assert "bridge over 28:43 left after 1000 samples" in notes[False], notes[False]
    r, _ = _run(sc, line(sc), ["bridge"])  # not by default on MuJoCo's scenes
    assert _segments(r)[0].note == notes[False]


def test_a_segment_whose_every_attempt_spent_its_samples_gets_more():
    """gap_wall seed 0 with 25 samples per attempt: every attempt (the segment and its three
    widenings) spends them. Without escalation the repair fails; with it the attempts go on
    with 50, then 100 each, and the first widening is bridged. Where some attempt succeeds
    within its samples (seed 2), escalation changes nothing."""
    sc = gap_wall()
    run = lambda seed, esc: _run(sc, line(sc), ["bridge"], seed=seed, params={  # noqa: E731
        "bridge": {"max_samples": 25, "first_samples": 25, "escalate": esc}})[0]
    stuck, more = run(0, 0), run(0, 2)
    assert not stuck.accepted and "failed (25 samples)" in _segments(stuck)[0].note
    assert more.accepted and more.verdict.strict_valid
    note = _segments(more)[0].note
    assert "every attempt spent its samples: up to 50 each" in note and "widened to nodes" in note, note
    a, b = run(2, 0), run(2, 2)
    assert a.accepted and np.array_equal(a.path.states, b.path.states) and a.checks == b.checks


def test_a_segment_whose_every_attempt_failed_is_widened_further_first():
    """``more_widen`` (2 by default on triangle meshes): when every attempt has spent its
    samples, the segment is widened once more (its widening's attempts from the first round's
    budget) before the samples escalate. The cage's entering segment with no widening of its
    own (``widen`` 0) and no escalation: its only attempt, from inside the box, fails; one
    widening more (over the segment leaving the box) and it is bridged."""
    sc = cage()
    params = {"widen": 0, "max_samples": 50, "first_samples": 50, "escalate": 0, "time_limit": 3600}
    stuck, _ = _run(sc, line(sc), ["bridge"], params={"bridge": params})
    more, checker = _run(sc, line(sc), ["bridge"], params={"bridge": {**params, "more_widen": 1}})
    assert not stuck.accepted and "bridge over 28:43 failed (50 samples); not fixed" in _segments(stuck)[0].note
    assert more.accepted and strict_valid(more.path, checker)
    note = _segments(more)[0].note
    assert "every attempt spent its samples: widened 1 times; widened to nodes 28:73" in note, note


def test_a_repair_out_of_time_says_where_it_is_stuck():
    """Out of time, the repair returns the partial path and its reason names the segment it was
    stuck on (nodes and where they start) and what it had no time to try."""
    sc = closed_wall()
    states = line(sc)
    r, _ = _run(sc, states, ["bridge"], params={"bridge": {"time_limit": 3600}}, time_budget=0.2)
    (reason,) = [x for x in r.verdict.reasons if x.startswith("time budget")]
    seg = _segments(r)[0]
    assert f"stuck at nodes {seg.lo}:{seg.hi} near (" in reason, reason
    assert "the best partial path is returned (0 of 1 invalid segment(s) fixed)" in reason, reason


class WorkClock:
    """``time`` for pathmod's modules with ``monotonic()`` counting the states ``checker`` checked,
    ``dt`` seconds each: a deadline then falls after a known amount of work, however loaded the
    machine (everything else is the real ``time``)."""

    def __init__(self, checker, dt: float):
        self.checker, self.dt = checker, dt

    def monotonic(self) -> float:
        return self.checker.stats.states * self.dt

    def __getattr__(self, name):
        return getattr(time, name)


def test_bridge_respects_the_time_budget(monkeypatch):
    """The modifier's budget ends the bridge, not its own longer ``time_limit`` or its samples:
    on a wall with no gap, unbudgeted, it checks ~480k states (4 x 2000 samples); with a budget
    of 50k states' worth it stops after about that much work and says the time ran out."""
    sc = closed_wall()
    checker, dt = sc.checker(), 1e-5  # 0.5 s = 50k states; the bridge's 5 s = 500k
    clock = WorkClock(checker, dt)
    lookup("strategy", "bridge")  # its modules imported, so that they are given the clock
    for name, mod in list(sys.modules.items()):
        if name.startswith("pathmod") and getattr(mod, "time", None) is time:
            monkeypatch.setattr(mod, "time", clock)
    s = ModifierSettings(strategies=("bridge",), postprocess=(), params={"bridge": {"time_limit": 5.0}},
                         time_budget=0.5)
    r = modify(Path(line(sc), sc.space), checker, s, sc.start, sc.goal, scene=sc)
    assert not r.accepted and any("time budget" in x for x in r.verdict.reasons), r.verdict.reasons
    (seg,) = _segments(r)
    assert "out of time" in seg.note and "not fixed" in seg.note, seg.note
    # it worked until the deadline (50k), then only finished the sample in hand and judged the path
    assert 50_000 < r.checks < 60_000, r.checks


def _clocked(monkeypatch, checker, dt):
    """pathmod's modules given ``WorkClock(checker, dt)``: a machine ``dt`` seconds per state."""
    clock = WorkClock(checker, dt)
    lookup("strategy", "bridge")
    for name, mod in list(sys.modules.items()):
        if name.startswith("pathmod") and getattr(mod, "time", None) is time:
            monkeypatch.setattr(mod, "time", clock)


def test_a_repair_depends_on_its_seed_not_on_the_machines_speed(monkeypatch):
    """The default pipeline on a machine 10^4 times slower (each checked state 10 ms of the
    clock) gives the same path as on this one: no part stops on its own wall-clock limit (the
    bridge's 20 s and the stages' 10 s did: 2,000 and 1,000 states' worth here). The only
    wall-clock stop is the call's budget, and a result it cut says so."""
    sc = gap_wall()
    states = line(sc)
    settings = make_settings(seed=0)
    quick = repair(sc, Path(states, sc.space), settings, sc.checker())
    assert quick.accepted and quick.result.checks > 3000
    checker = sc.checker()
    with monkeypatch.context() as m:
        _clocked(m, checker, 1e-2)
        slow = repair(sc, Path(states, sc.space), settings, checker)
    assert slow.accepted and np.array_equal(slow.path.states, quick.path.states)
    assert slow.result.checks == quick.result.checks
    assert not any(r.get("cut") for r in slow.result.postprocess)
    # with a budget that runs out in post-processing, the records say which stages it cut
    checker = sc.checker()
    with monkeypatch.context() as m:
        _clocked(m, checker, 1e-2)
        budget = (quick.result.checks - sum(r["checks"] for r in quick.result.postprocess) // 2) * 1e-2 / 0.95
        cut = repair(sc, Path(states, sc.space), make_settings(seed=0, time_budget=budget), checker)
    assert cut.accepted and cut.result.verdict.strict_valid
    assert [r["cut"] for r in cut.result.postprocess if r.get("cut")], cut.result.postprocess


def test_bridge_over_a_bad_edge_between_valid_nodes():
    sc = gap_wall()
    states = np.array([sc.start, sc.goal])  # two valid nodes, one edge through the wall
    r, _ = _run(sc, states, ["bridge"])
    assert r.accepted and len(r.path) > 2
    seg = _segments(r)[0]
    assert seg.lo == seg.hi == 1  # the empty invalid segment of the bad edge


def test_bridge_solves_hook_rigid():
    sc = load_scene("hook_rigid")
    rep = repair(sc, sc.original_path(), make_settings(["bridge"], seed=0, postprocess=()))
    assert rep.accepted and rep.result.verdict.strict_valid


# --- retraction --------------------------------------------------------------------------
def test_retraction_frees_shallow_penetration():
    sc = side_wall()
    states = dip(sc)
    r, checker = _run(sc, states, ["retraction"])
    assert r.accepted, (r.verdict.reasons, [s.note for s in _segments(r)])
    assert r.verdict.strict_valid
    seg = _segments(r)[0]
    assert seg.fixed and "freed" in seg.note
    # the nodes moved only a little: out by the penetration plus the margin, sideways
    moved = np.abs(r.path.states[:, :3] - states[:, :3]).max(axis=0)
    assert moved[1] < 0.1 and moved[0] < 0.02


def test_retraction_reports_what_it_cannot_fix_and_leaves_it():
    sc = closed_wall()
    states = line(sc)
    r, _ = _run(sc, states, ["retraction"])
    assert not r.accepted
    seg = _segments(r)[0]
    assert seg.fixed is False and "left as it was" in seg.note
    assert np.array_equal(r.path.states, states)


def test_retraction_keep_partial_returns_freed_nodes():
    sc = closed_wall()
    r, checker = _run(sc, line(sc), ["retraction"], params={"retraction": {"keep_partial": True}})
    seg = _segments(r)[0]
    assert seg.fixed is False and "edge(s) still invalid" in seg.note
    assert r.verdict.metrics.colliding_nodes == 0  # every node pushed out, the wall still between


def test_a_checker_without_contacts_runs_the_default_pipeline_and_retraction():
    """A checker as docs/extending.md writes it declares no contact support: the default pipeline
    (bridge, whose contact-guided corrections need contacts) still repairs, and retraction says
    why it cannot retract instead of crashing (it used to raise AttributeError 'model')."""
    from plain_checker import PlainChecker
    sc = gap_wall()
    checker = PlainChecker(sc, sc.resolution)
    rep = repair(sc, Path(line(sc), sc.space), make_settings(seed=1), checker)
    assert rep.accepted and rep.result.verdict.strict_valid, rep.result.verdict.reasons
    assert not checker.supports_contacts
    sc = side_wall()
    r = modify(Path(dip(sc), sc.space), PlainChecker(sc, sc.resolution), ModifierSettings(strategies=("retraction",)),
               sc.start, sc.goal)
    assert not r.accepted and "reports no contacts" in _segments(r)[0].note


def test_a_checker_of_any_class_follows_a_path_that_leaves_model_derived_bounds():
    """Without explicit bounds, repair grows the scene to cover the path and rebuilds the checker
    on it: as the same class (it used to look the checker up by name in CHECKERS, so an
    unregistered checker failed with "unknown checker 'plain'")."""
    from plain_checker import PlainChecker
    from pathmod.scene import Scene
    sc = Scene.from_xml("""<mujoco><worldbody><geom type="box" pos="1 0 0" size="0.05 0.5 0.5"/>
      <body name="agent"><freejoint/><geom type="box" size="0.1 0.1 0.1"/></body></worldbody></mujoco>""",
                        name="unbounded")
    q = np.zeros((51, 7))
    q[:, 3] = 1
    q[:, 0] = np.linspace(-2.0, 0.5, 51)  # starts far outside the obstacle's box, ends before the wall
    rep = repair(sc, Path(q, sc.space), make_settings(["random-walk"]), PlainChecker(sc, sc.resolution))
    assert rep.accepted and rep.before.colliding_nodes == 0


def test_contact_support_is_declared_by_the_checkers_that_have_it():
    sc = side_wall()
    assert sc.checker("mujoco").supports_contacts and sc.checker("fcl").supports_contacts
    assert sc.checker("mujoco").contacts(dip(sc)[50])  # and it really reports them


def test_retraction_in_joint_space_uses_the_jacobian():
    sc = load_scene("arm_shelf")
    checker = sc.checker()
    q = sc.original_path().states
    bad = np.flatnonzero(~checker.valid_batch(q))
    strat = lookup("strategy", "retraction")({})
    from pathmod.strategies.retraction import Retractor, RetractionParams
    r = Retractor(checker, RetractionParams())
    freed = sum(r.free(q[i])[1] for i in bad[:10])
    assert freed >= 5  # shallow arm-board contacts are pushed out through the joints
    assert strat.name == "retraction"


# --- ordered random walk -----------------------------------------------------------------
def test_ordered_random_walk_moves_forward_only():
    sc = side_wall()
    r, _ = _run(sc, dip(sc), ["ordered-random-walk"],
                params={"ordered-random-walk": {"directions": 10, "step_size": 0.03}})
    assert r.accepted, [s.note for s in _segments(r)]
    x = r.path.states[:, 0]
    assert np.all(np.diff(x) > -0.05)  # no back-and-forth along the direction of travel


def test_ordered_random_walk_reports_failure():
    sc = closed_wall()
    r, _ = _run(sc, line(sc), ["ordered-random-walk"])
    assert not r.accepted
    seg = _segments(r)[0]
    assert seg.fixed is False and "not connected" in seg.note


def test_random_walk_faithful_baseline_still_registered():
    assert lookup("strategy", "random-walk").name == "random-walk"


# --- the default pipeline and trivial cases ---------------------------------------------
def test_default_chain():
    assert DEFAULT_METHODS == ("bridge",)


@pytest.mark.parametrize("name", ["narrow", "walls", "hook_rigid", "maze"])
def test_default_pipeline_repairs_builtin_scenes(name):
    sc = load_scene(name)
    rep = repair(sc, sc.original_path(), make_settings(seed=1))
    assert rep.accepted and rep.result.verdict.strict_valid, rep.result.verdict.reasons
    assert rep.after.colliding_nodes == 0 and rep.after.invalid_edges == 0


def test_empty_path():
    sc = gap_wall()
    r, _ = _run(sc, np.zeros((0, 7)), list(DEFAULT_METHODS))
    assert not r.accepted and "empty path" in r.verdict.reasons


def test_one_valid_node_at_start_and_goal():
    sc = gap_wall()
    r, _ = _run(sc, sc.start[None], list(DEFAULT_METHODS), start=sc.start, goal=sc.start)
    assert r.accepted and len(r.path) == 1


def test_all_valid_path_is_unchanged():
    sc = gap_wall()
    states = sc.space.interpolate(sc.start, np.array([0.5, 0, 0, 1, 0, 0, 0]), np.linspace(0, 1, 20))
    r, _ = _run(sc, states, list(DEFAULT_METHODS), goal=states[-1])
    assert r.accepted and np.array_equal(r.path.states, states)


def test_all_invalid_nodes_are_bridged_from_the_query():
    sc = gap_wall()
    inside = np.tile(np.array([1.0, 0, 0, 1, 0, 0, 0]), (5, 1))
    inside[:, 1] = np.linspace(-0.2, 0.2, 5)  # every node inside the wall
    r, _ = _run(sc, inside, list(DEFAULT_METHODS))
    assert r.accepted
    assert np.allclose(r.path.states[0], sc.start) and np.allclose(r.path.states[-1], sc.goal)


def test_all_invalid_with_the_path_as_query_cannot_be_fixed():
    sc = gap_wall()
    inside = np.tile(np.array([1.0, 0, 0, 1, 0, 0, 0]), (5, 1))
    r, _ = _run(sc, inside, ["bridge"], start=inside[0], goal=inside[-1])
    assert not r.accepted
    assert "invalid" in _segments(r)[0].note


@pytest.mark.parametrize("end", ["first", "last"])
def test_invalid_first_or_last_node(end):
    sc = gap_wall()
    states = line(sc)[:40] if end == "first" else line(sc)[60:]
    states = states.copy()
    k = 0 if end == "first" else -1
    states[k] = [1.0, 0, 0, 1, 0, 0, 0]  # inside the wall
    start = sc.start if end == "first" else states[0]
    goal = states[-1] if end == "first" else sc.goal
    r, _ = _run(sc, states, list(DEFAULT_METHODS), start=start, goal=goal)
    assert r.accepted, r.verdict.reasons
    assert np.allclose(r.path.states[0], start) and np.allclose(r.path.states[-1], goal)


def test_retraction_and_bridge_with_the_fcl_checker():
    sc = side_wall()
    checker = sc.checker("fcl")
    for method, states in (("retraction", dip(sc)), ("bridge", line(gap_wall()))):
        scene = sc if method == "retraction" else gap_wall()
        ck = checker if method == "retraction" else scene.checker("fcl")
        r = modify(Path(states, scene.space), ck, ModifierSettings(strategies=(method,)), scene.start, scene.goal,
                   scene=scene)
        assert r.accepted and r.verdict.strict_valid, (method, [s.note for s in _segments(r)])


@pytest.mark.parametrize("name,max_contacts", [("walls", 16), ("hook_rigid", 16), ("walls", 2)])
def test_retraction_steps_in_c_equal_the_numpy_ones(name, max_contacts):
    """A rigid agent's correction steps: in C up to the solve on the MuJoCo checker's C loop,
    else in numpy from the contacts state by state (no C compiler): the same displacements, bit
    for bit (with few contacts allowed, states with more go the numpy way, deepest first)."""
    from pathmod.strategies.retraction import Retractor, RetractionParams
    from pathmod.validity import cloop
    if cloop.load() is None:
        pytest.skip("no C loop here (no compiler)")
    sc = load_scene(name)
    c, py = sc.checker(), sc.checker(engine="loop")
    assert c.engine == "c" and py.c_loop is None and py.contacts_batch(sc.original_path().states[:2]) is None
    q = sc.original_path().states
    bad = np.concatenate([q[~c.valid_batch(q)][::3], q[:3]])
    rc, rp = Retractor(c, RetractionParams()), Retractor(py, RetractionParams())
    assert rc.c_loop is not None and rp.c_loop is None
    rc.max_contacts = rp.max_contacts = max_contacts
    got, want = rc.steps(bad), rp.steps(bad)
    assert sum(x is not None for x in got) == len(bad) - 3 + sum(not c.is_valid(x) for x in q[:3])
    for x, y in zip(got, want):
        assert (x is None) == (y is None)
        if x is not None:
            np.testing.assert_array_equal(x, y)
    flag, H, g = c.c_loop.rigid_steps(bad, rc._agent_flags, int(rc.m.jnt_bodyid[rc.free_joint]), rc.free_joint,
                                      rc.w, rc.margin, max_contacts)
    assert (flag == 2).any() == (max_contacts == 2)


def test_walls_repair_is_the_same_with_and_without_the_c_loop():
    """The default pipeline on Walls (bridge with contact-guided shifted hints): the C loop's
    contact batch and chain checks change nothing but the time; the repair is strict-valid."""
    from pathmod.validity import cloop
    if cloop.load() is None:
        pytest.skip("no C loop here (no compiler)")
    sc = load_scene("walls")
    path = sc.original_path()
    for seed in (0, 6):
        c, py = sc.checker(), sc.checker(engine="loop")
        a = repair(sc, path, make_settings(seed=seed), c)
        b = repair(sc, path, make_settings(seed=seed), py)
        assert a.accepted and a.result.verdict.strict_valid and strict_valid(a.path, sc.checker())
        np.testing.assert_array_equal(a.path.states, b.path.states)
