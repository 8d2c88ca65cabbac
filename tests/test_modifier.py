"""The generic modifier's five steps, fallback and trivial cases, on the Walls scene."""

import numpy as np
import pytest

from pathmod.modifier import ModifierSettings, SegmentOutcome, Strategy, modify, register
from pathmod.modifier import NodeReport, lookup
from pathmod.parts import REGISTRY
from pathmod.standard_parts import invalid_runs, invalid_runs_and_edges
from pathmod.path import Path
from pathmod.scenes import load_scene


@pytest.fixture(scope="module")
def walls():
    return load_scene("walls")


def free_line(scene, n=20, x0=0.2, x1=2.0):
    q = np.zeros((n, 7)); q[:, 0] = np.linspace(x0, x1, n); q[:, 3] = 1
    return Path(q, scene.space)


def test_segmentation_carries_bounding_valid_nodes():
    rep = NodeReport(np.array([1, 1, 0, 0, 1, 0, 1], bool))
    segs = invalid_runs(rep, None)
    assert [(s.kind, s.lo, s.hi, s.before, s.after) for s in segs] == [
        ("valid", 0, 2, None, None), ("invalid", 2, 4, 1, 4), ("valid", 4, 5, None, None),
        ("invalid", 5, 6, 4, 6), ("valid", 6, 7, None, None)]
    # invalid first and last nodes: no anchor on that side
    segs = invalid_runs(NodeReport(np.array([0, 1, 0], bool)), None)
    assert (segs[0].before, segs[0].after) == (None, 1) and (segs[-1].before, segs[-1].after) == (1, None)


def test_bad_edges_become_empty_invalid_segments():
    rep = NodeReport(np.array([1, 1, 1, 0, 1], bool), np.array([True, False, False, False]))
    segs = invalid_runs_and_edges(rep, None)
    kinds = [(s.kind, s.lo, s.hi, s.before, s.after) for s in segs]
    assert ("invalid", 2, 2, 1, 2) in kinds  # the bad edge 1-2 between valid nodes
    assert ("invalid", 3, 4, 2, 4) in kinds


def test_all_valid_path_is_returned_unchanged(walls):
    p = free_line(walls)
    r = modify(p, walls.checker(), ModifierSettings())
    assert r.accepted and r.strategy == "random-walk"
    assert np.array_equal(r.path.states, p.states)
    assert all(s.decision == "keep" for s in r.attempts[0].segments)


def test_empty_and_single_node_paths(walls):
    c = walls.checker()
    r = modify(Path(np.zeros((0, 7)), walls.space), c)
    assert not r.accepted and "empty path" in r.verdict.reasons
    one = free_line(walls, n=1)
    r = modify(one, c)
    assert r.accepted and r.path.nodes == 1


def test_all_invalid_path_is_not_accepted(walls):
    q = np.zeros((5, 7)); q[:, 0] = 2.5; q[:, 3] = 1  # all inside the first wall
    p = Path(q, walls.space)
    r = modify(p, walls.checker(), ModifierSettings(params={"random-walk": {"step_size": 0.001, "max_steps": 1}}),
               start=q[0], goal=q[-1])
    assert not r.accepted
    assert any("start" in x or "colliding" in x or "empty" in x for x in r.verdict.reasons)


class _Straight(Strategy):
    """Test strategy: replace an invalid run with nothing (join the anchors directly)."""
    name = "test-drop"

    def modify(self, segment, ctx):
        return SegmentOutcome(np.zeros((0, ctx.space.dim)), fixed=False, note="dropped")


def test_fallback_applies_the_next_strategy(walls):
    register("strategy", "test-drop")(_Straight)
    try:
        p = walls.original_path()
        # test-drop joins nodes across the walls: rejected (invalid edges); random walk then runs
        s = ModifierSettings(strategies=("test-drop", "random-walk"), seed=1)
        r = modify(p, walls.checker(), s, walls.start, walls.goal)
        assert [a.strategy for a in r.attempts] == ["test-drop", "random-walk"]
        assert not r.attempts[0].verdict.accepted
        assert r.attempts[0].nodes_out == p.nodes - 157
        # the second strategy repaired the first one's output (fallback_input="previous")
        assert r.attempts[1].nodes_in == r.attempts[0].nodes_out
        seg_reports = [s for s in r.attempts[0].segments if s.decision == "modify"]
        assert len(seg_reports) == 5 and all(s.note == "dropped" and s.fixed is False for s in seg_reports)
    finally:
        REGISTRY["strategy"].pop("test-drop")


def test_a_strategy_sees_the_spans_its_earlier_segments_replaced(walls):
    """``Context.replaced``: before each segment, the (lo, hi) of the replacements made so far
    in this strategy's pass (a widening bridge must not start inside one)."""
    seen = []

    class Record(Strategy):
        name = "test-replaced"

        def modify(self, segment, ctx):
            seen.append(list(ctx.replaced))
            return SegmentOutcome(ctx.states[segment.lo:segment.hi], False, "kept")
    register("strategy", "test-replaced")(Record)
    try:
        p = walls.original_path()
        r = modify(p, walls.checker(), ModifierSettings(strategies=("test-replaced",)))
        spans = [(s.lo, s.hi) for s in r.attempts[0].segments if s.decision == "modify"]
        assert len(spans) == 5 and seen == [spans[:i] for i in range(5)]
    finally:
        REGISTRY["strategy"].pop("test-replaced")


def test_widened_segment_replaces_its_neighbours(walls):
    class Widen(Strategy):
        name = "test-widen"

        def modify(self, segment, ctx):
            # replace everything from two nodes before to two after with one node
            lo, hi = max(0, segment.lo - 2), min(len(ctx.states), segment.hi + 2)
            return SegmentOutcome(ctx.states[lo:lo + 1], False, "widened", widened_to=(lo, hi))
    register("strategy", "test-widen")(Widen)
    try:
        p = walls.original_path()
        r = modify(p, walls.checker(), ModifierSettings(strategies=("test-widen",)))
        # five invalid runs (157 nodes) each widened by 2 + 2 valid nodes, each replaced by one node
        assert r.attempts[0].nodes_out == p.nodes - (157 + 5 * 4) + 5
    finally:
        REGISTRY["strategy"].pop("test-widen")


def test_a_wider_replacement_keeps_the_fixes_left_of_it(walls):
    """Three invalid runs A, B, C: A is fixed alone, B's bridge is widened over A and B
    (superseding A's fix), then C's is widened back over B and C only. B's wide replacement
    goes, and A's own fix must come back: before, A's colliding nodes were returned as they
    were (spirelli seed 8: 2 colliding nodes, 3 invalid edges in an 'all fixed' repair)."""
    marks = {}

    class Layered(Strategy):
        name = "test-layered"

        def modify(self, segment, ctx):
            runs = [g for g in ctx.segments if g.kind == "invalid"]
            k = next(i for i, g in enumerate(runs) if g.lo == segment.lo)
            node = ctx.states[segment.lo:segment.lo + 1].copy()
            node[0, 1] = -100.0 - k  # a marker: which run's replacement this is
            marks[k] = node[0, 1]
            if k == 1:
                return SegmentOutcome(node, True, "over A and B", widened_to=(runs[0].lo, segment.hi))
            if k == 2:
                return SegmentOutcome(node, True, "over B and C", widened_to=(runs[1].lo, segment.hi))
            return SegmentOutcome(node, True, "alone")
    register("strategy", "test-layered")(Layered)
    try:
        p = walls.original_path()
        r = modify(p, walls.checker(), ModifierSettings(strategies=("test-layered",)))
        y = r.path.states[:, 1]
        a, b, c = [g for g in r.attempts[0].segments if g.kind == "invalid"][:3]
        assert marks[0] in y and marks[2] in y and marks[1] not in y  # A's fix back, B's wide one gone
        # A's nodes replaced by its one node, in A's place; B to C's by C's one node, after it
        assert list(np.flatnonzero(y == marks[0])) == [a.lo]
        assert list(np.flatnonzero(y == marks[2])) == [a.lo + 1 + (b.lo - a.hi)]
    finally:
        REGISTRY["strategy"].pop("test-layered")


def test_unknown_parts_are_clear_errors():
    with pytest.raises(ValueError, match="unknown strategy 'nope'"):
        ModifierSettings(strategies=("nope",))
    with pytest.raises(ValueError, match="unknown path evaluator"):
        ModifierSettings(path_evaluator="nope")
    with pytest.raises(ValueError, match="unknown parameter"):
        lookup("strategy", "random-walk")({"dirs": 3})


@pytest.mark.parametrize("params,msg", [
    ({"shortcut": {"bogus": 1}}, "shortcut: unknown parameter"),  # a stage, even one not in the chain
    ({"smooth": {"max_steps": 1, "nope": 2}}, "smooth: unknown parameter"),
    ({"bridge": {"max_samples": 0}}, "max_samples"),  # a bad value, not only a bad name
    ({"random-walk": {"directions": "many"}}, "random-walk"),
    ({"shortcutt": {"max_steps": 1}}, "'shortcutt', which is no part"),  # a misspelt part name
    ({"valid": {"x": 1}}, "valid: takes no parameters"),
    ({"bridge": 5}, "bridge: parameters must be a mapping"),
])
def test_parameters_are_validated_when_settings_are_made(params, msg):
    """Before: make_settings accepted these and the repair raised after the strategies had run
    (or ignored a misspelt part name)."""
    from pathmod.repair import make_settings
    with pytest.raises(ValueError, match=msg):
        make_settings(params=params)
    with pytest.raises(ValueError, match=msg):
        ModifierSettings(strategies=("bridge",), params=params)
    with pytest.raises(ValueError, match="unknown segmenter"):
        ModifierSettings(segmenter="nope")


def test_path_evaluators(walls):
    c = walls.checker()
    p = walls.original_path()
    from pathmod.modifier import Context
    ctx = Context(c, np.random.default_rng(0), walls.start, walls.goal)
    v = lookup("path_evaluator", "valid")(p, ctx)
    assert not v.accepted and v.strict_valid is False
    assert any("colliding" in x for x in v.reasons) and any("invalid edge" in x for x in v.reasons)
    ok = free_line(walls)
    ctx2 = Context(c, np.random.default_rng(0), ok.states[0], ok.states[-1])
    assert lookup("path_evaluator", "strict")(ok, ctx2).accepted
    ctx3 = Context(c, np.random.default_rng(0), walls.start, walls.goal)
    assert "does not start at the start" in lookup("path_evaluator", "valid")(ok, ctx3).reasons


def test_every_numeric_parameter_of_a_built_in_part_has_a_range():
    """No request can ask for unbounded work: each int or float parameter of the built-in parts is
    declared with ``param(default, lo, hi)``; out of range, of the wrong type or not finite, it is
    refused when settings are made, naming the part."""
    import dataclasses
    from pathmod.parts import KINDS, REGISTRY, check_params
    from pathmod.repair import make_settings  # noqa: F401  (registers the built-ins)
    checked = 0
    for kind in KINDS:
        for name, part in REGISTRY[kind].items():
            cls = getattr(part, "Params", None)
            if cls is None or not getattr(part, "__module__", "").startswith("pathmod."):
                continue  # the built-ins only (tests and the guide's examples register their own)
            for f in dataclasses.fields(cls):
                if f.type in ("bool", bool):
                    continue
                assert "range" in f.metadata, f"{name}.{f.name} has no range"
                lo, hi = f.metadata["range"]
                assert lo <= f.default <= hi, f"{name}.{f.name}: default outside its range"
                for bad in (hi * 2 + 1, lo - 1, float("nan"), "3", None):
                    with pytest.raises(ValueError, match=f"{name}: {f.name} must be"):
                        check_params({name: {f.name: bad}})
                checked += 1
    assert checked >= 20


def test_max_steps_of_2_63_is_refused():
    from pathmod.repair import make_settings
    with pytest.raises(ValueError, match=r"random-walk: max_steps must be an integer in 1..1,000, got 9223372036854775808"):
        make_settings(["random-walk"], {"random-walk": {"max_steps": 2 ** 63}})
    with pytest.raises(ValueError, match="shortcut: max_steps must be an integer"):
        make_settings(None, {"shortcut": {"max_steps": 2 ** 63}})


def test_checks_by_stage_add_up_to_the_repair_and_name_every_stage():
    """Where a default repair's checks go: the input's metrics, the strategy's node evaluation,
    segments and verdict, each post-processing stage, the final verdict; together they are
    every check the repair made."""
    from pathmod.repair import DEFAULT_POSTPROCESS, make_settings, repair
    scene = load_scene("narrow")
    checker = scene.checker()
    c0 = checker.stats.states
    rep = repair(scene, scene.original_path(), make_settings(seed=2), checker)
    by_stage = rep.checks_by_stage()
    assert list(by_stage) == ["input metrics", "bridge: nodes", "bridge: segments", "bridge: verdict",
                              *DEFAULT_POSTPROCESS, "final verdict"]
    assert sum(by_stage.values()) == checker.stats.states - c0
    assert sum(v for k, v in by_stage.items() if k != "input metrics") == rep.result.checks
    assert by_stage["bridge: segments"] == sum(s.checks for s in rep.result.attempts[0].segments)
    assert rep.summary().to_plain()["checks_by_stage"] == by_stage


def test_the_node_evaluation_reuses_the_inputs_answers():
    """The strict node evaluation on states whose answers at the checker's resolution are known
    (``Context.prior``: the input's metrics) gives the same nodes and edges as checking from
    scratch, and checks only the strict grid of the edges valid at the checker's resolution."""
    from pathmod.metrics import evaluate
    from pathmod.parts import Context
    scene = load_scene("walls")
    checker = scene.checker()
    path = scene.original_path()
    ev = lookup("node_evaluator", "collision-and-strict-edges")
    s0 = checker.stats.states
    fresh = ev(path.states, Context(checker, np.random.default_rng(0)))
    c0 = checker.stats.states
    prior = {}
    evaluate(path, checker, keep=prior)
    c1 = checker.stats.states
    again = ev(path.states, Context(checker, np.random.default_rng(0), prior=prior))
    assert np.array_equal(again.nodes, fresh.nodes) and np.array_equal(again.edges, fresh.edges)
    assert (~fresh.edges).any() and (~fresh.nodes).any()  # the input has both kinds to get right
    # the input's metrics and the second evaluation together cost what the first did alone
    assert checker.stats.states - c0 <= c0 - s0
    # other states than the prior's: checked from scratch, the same answers
    other = ev(path.states[1:], Context(checker, np.random.default_rng(0), prior=prior))
    assert np.array_equal(other.edges, fresh.edges[1:])
