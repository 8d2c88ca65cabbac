"""The comparison benchmark's own logic (our side only: OMPL runs are a benchmark, not a test)."""

from __future__ import annotations

import numpy as np

from benchmarks.compare import format_table, run_scene, summarise


def test_run_scene_and_table():
    res = run_scene("narrow", 2, 1.0, ("pathmod", "random-walk"), log=lambda s: None)
    s = res["summary"]["pathmod"]
    assert s["runs"] == 2 and s["accepted"] == 2  # strict re-check included
    assert s["median_length"] <= 1.1 * res["original"]["length"]
    assert all(r["colliding_nodes"] == 0 and r["invalid_edges"] == 0 for r in res["runs"]["pathmod"])
    table = format_table([res])
    assert "pathmod" in table and "random-walk" in table and "narrow" in table


def test_summarise_counts_only_accepted_lengths():
    runs = [{"accepted": True, "seconds": 1.0, "length": 2.0, "colliding_nodes": 0, "invalid_edges": 0, "checks": 5},
            {"accepted": False, "seconds": 3.0, "length": 9.0, "colliding_nodes": 4, "invalid_edges": 4, "checks": 7}]
    s = summarise(runs)
    assert s["accepted"] == 1 and s["success"] == 0.5
    assert s["median_length"] == 2.0 and s["median_seconds"] == 2.0 and s["median_colliding_nodes"] == 2.0
    assert np.isclose(s["median_checks"], 6)
