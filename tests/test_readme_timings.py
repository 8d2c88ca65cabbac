"""README.md's timing of its first command is a measurement, not a guess (issue 21: it said
"about 10 s" of a demo that took 13 s): the figures it quotes are those of
benchmarks/results/first-command.json, which tools/time_first_command.sh writes from a fresh
clone; and that measured run shows what the first command promises."""

from __future__ import annotations

import json
import os
import re

from conftest import ROOT


def _text(name: str) -> str:
    with open(os.path.join(ROOT, name)) as f:
        return " ".join(f.read().split())


def test_the_readme_quotes_the_measured_first_command():
    with open(os.path.join(ROOT, "benchmarks", "results", "first-command.json")) as f:
        rec = json.load(f)
    readme = _text("README.md")
    # the command measured is the README's first command
    assert f"```sh {rec['command']} ```" in readme
    m = re.search(r"load ([0-9.]+)\): the README's first command took ([0-9]+) s, of it the install ([0-9]+) s "
                  r"and `pathmod demo` ([0-9]+) s, with repair_ready_ms ([0-9]+)-([0-9]+) ms", readme)
    assert m, "README.md no longer quotes the first command's measurement"
    load, total, install, demo, lo, hi = float(m[1]), *map(int, m.groups()[1:])
    assert load == round(rec["load_start"], 1)
    assert (total, install, demo) == (round(rec["total_seconds"]), round(rec["install_seconds"]),
                                      round(rec["demo_seconds"]))
    ready = [e["repair_ready_ms"] for e in rec["demo"]["episodes"]]
    assert (lo, hi) == (round(min(ready)), round(max(ready)))
    assert f"{round(rec['demo_seconds'])} s on a fresh clone at load {round(rec['load_start'], 1)}" in \
        _text("docs/recorder.md")
    # and the measured run did what the README says the demo does
    assert rec["scenes_exit"] == 0 and rec["demo"]["failures"] == []
    eps = rec["demo"]["episodes"]
    assert sorted((e["scene"], e["feedback"]) for e in eps) == [("hook_rigid", False), ("hook_rigid", True),
                                                                ("walls", False), ("walls", True)]
    for e in eps:
        p = e["paths"]
        assert p["raw"]["colliding_nodes"] > 0 and e["lost"] == 0
        assert all(p[k]["colliding_nodes"] == p[k]["invalid_edges"] == 0 for k in p if k != "raw")
        assert ("proxy" in p) == e["feedback"]
