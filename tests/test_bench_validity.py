"""`pathmod bench validity` runs, and every engine's answers equal the Python loop's (no timing asserts)."""

from __future__ import annotations

import json

from conftest import run_cli


def test_bench_validity_quick(tmp_path):
    out = tmp_path / "v.json"
    r = run_cli("bench", "validity", "--quick", "--scenes", "walls", "--json", out)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "mujoco C loop" in r.stdout and "fcl valid_batch" in r.stdout
    data = json.loads(out.read_text())
    rows = data["results"][0]["rows"]
    assert {row["method"] for row in rows} >= {"mujoco Python loop", "mujoco C loop", "mujoco.batch", "fcl is_valid()"}
    assert all(row["same_as_loop"] for row in rows if row["rate"] is not None)
    assert all(row["rate"] > 0 for row in rows if row["rate"] is not None)
    assert "mujoco C loop, mj_collision" in {row["method"] for row in rows}
    # the per-call table: this code with its pair test and with mj_collision, every call timed
    calls = data["calls"]
    assert [c["code"] for c in calls] == ["this", "this, C loop on mj_collision"]
    for c in calls:
        names = {row["call"] for row in c["rows"]}
        assert {"is_valid", "valid_batch(1000)", "edge_valid", "motion_valid", "edges_valid(path)"} <= names
        assert all(row["us_per_call"] > 0 and row["states"] > 0 for row in c["rows"] if row["call"] != "segments (per edge)")
    assert "CPU microseconds per call" in r.stdout
