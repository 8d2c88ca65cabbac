"""`pathmod bench load`'s phase table: a real `pathmod repair` stopped before its first check, every
loading step timed (no timing asserts: which steps ran, and what the cache changes)."""

from __future__ import annotations

import json
import os

from conftest import run_cli


def test_phase_table_times_each_loading_step_cold_and_warm(tmp_path, shared_dir):
    cfg = os.path.join(shared_dir, "scenes", "ompl_app", "cubicles.cfg")
    out = tmp_path / "load.json"
    r = run_cli("bench", "load", "--only", "phases", "--repeat", "1", "--scenes", cfg, "--json", out, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "before its first check" in r.stdout and "error" not in r.stdout
    (row,) = json.loads(out.read_text())["phases"]
    cold, warm = row["cold"], row["warm"]
    for k in ("imports", "COLLADA parse", "mesh conversion", "MuJoCo compile", "resolution rule", "BVH build",
              "canary", "C loop build"):
        assert k in cold["steps"], k
    # the warm run read the converted meshes from the cache the cold run filled: nothing parsed
    assert cold["steps"]["COLLADA parse"] > 0 and warm["steps"].get("COLLADA parse", 0.0) == 0.0
    from pathmod.validity import cbuild
    if all(cbuild.prebuilt(cbuild.SOURCES[s], s) for s in ("pathmod_collide", "pathmod_distance")):
        assert cold["cpu_children"] == 0 == warm["cpu_children"]  # built at install: no compiler ran
    else:  # an install that did not build them (or an edited source): compiled once, then cached
        assert cold["cpu_children"] > 0 and warm["cpu_children"] == 0
    assert cold["total"] >= sum(cold["steps"].values()) - 1e-9
