"""`pathmod bench tick`, short: the table's structure and sane values (never timings)."""

from __future__ import annotations

import json

from conftest import ROOT, run_cli
from benchmarks.support.tick_measure import PHASES


def test_bench_tick_quick_against_a_checkout(tmp_path):
    out = tmp_path / "t.json"
    # 300 frames of walls on this code and on a checkout's folder (this same one: the --against path)
    r = run_cli("bench", "tick", "--quick", "--scenes", "walls", "--seconds", "0.3", "--against", ROOT, "--json", out)
    assert r.returncode == 0, r.stdout + r.stderr
    for text in ("walls:", "whole step", "put sample", "floor missed", "step's own share", "router received"):
        assert text in r.stdout
    data = json.loads(out.read_text())
    by_code = data["results"]["walls"]
    assert list(by_code) == ["this", ROOT]
    for s in by_code.values():
        # the ticks that passed before a loop (or its floor's process) was ready are skipped, as
        # many as the machine's load makes them (beside two busy loops the floor lost 127 of 300)
        assert 0 < s["frames"] <= 300 and 0 < s["floor_frames"] <= 300
        ph = s["phases"]
        assert set(ph) == set(PHASES)
        for name, p in ph.items():
            assert 0 < p["p50"] <= p["p99"] <= p["max"], name
            # every phase is part of the step, frame by frame, so each of its percentiles is too
            assert all(p[k] <= ph["step"][k] for k in p), name
        for part in ("put_sample", "put_feedback"):  # parts of the puts, frame by frame
            assert all(ph[part][k] <= ph["puts"][k] for k in ph["puts"])
        assert ph["step"]["p50"] < 1000  # a step is well under its period on any machine that runs the suite
        assert 0 <= s["missed_share"] <= 1 and 0 <= s["floor_share"] <= 1
        assert 0 <= s["shared"] <= s["missed"]
        # every sample published (BLOCK) reached the router in the other process, warm-up included
        assert s["received"] == s["published"] > s["frames"]
