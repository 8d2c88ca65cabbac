"""``pathmod demo``: router, recorder, repair service and scripted operators, end to end."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
from PIL import Image

from conftest import ROOT, child_env
from pathmod.metrics import evaluate
from pathmod.path import Path, resample
from pathmod.scenes import load_scene
from recorder.devices import make_device


def test_demo_records_repairs_and_draws(tmp_path):
    out = tmp_path / "demo"
    env = child_env()
    r = subprocess.run([sys.executable, "-m", "pathmod.cli", "demo", "--out", str(out), "--duration", "2"],
                       capture_output=True, text=True, timeout=180, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    for scene in ("walls", "hook_rigid"):
        rec, rep = np.load(out / f"{scene}.recorded.npy"), np.load(out / f"{scene}.repaired.npy")
        assert rec.shape[1] == 7 and rep.shape[1] == 7 and len(rec) > 10
        # the repaired path is valid, re-checked here with the scene's own checker: no colliding
        # node, no invalid edge, from the recorded start to the recorded goal
        sc = load_scene(scene)
        m = evaluate(Path(rep, sc.space), sc.checker(), rec[0], rec[-1])
        assert (m.colliding_nodes, m.invalid_edges, m.components, m.connects) == (0, 0, 1, True), (scene, m)
        # the operator recorded with collision feedback (the default): its hand collided far less
        # than the same seeded operator's planned motion (what it does without feedback) does
        with make_device("scripted", sc, seed=1, duration=2.0) as d:
            planned = resample(np.array([d.read().q for _ in range(d.ticks)]), sc.space, sc.resolution)
        without = evaluate(Path(planned, sc.space), sc.checker()).colliding_nodes
        assert without > 0 and evaluate(Path(rec, sc.space), sc.checker()).colliding_nodes <= 0.5 * without
        # the live loop: the proxy stream (one node per sample) never collides, and the live
        # repaired path is valid from the proxy's start to its goal
        proxy, live = np.load(out / f"{scene}.proxy.npy"), np.load(out / f"{scene}.live_repaired.npy")
        assert len(proxy) > len(rec) and not (~sc.checker().valid_batch(proxy)).any()
        m = evaluate(Path(live, sc.space), sc.checker(), proxy[0], proxy[-1])
        assert (m.colliding_nodes, m.invalid_edges, m.components, m.connects) == (0, 0, 1, True), (scene, m)
        png = (out / f"{scene}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
        # the picture drew the raw, proxy and live repaired paths (its text chunk says what it drew)
        with Image.open(out / f"{scene}.png") as im:
            drawn = im.text["Description"]
        assert drawn == f"paths: raw: {len(rec)} nodes; proxy: {len(proxy)} nodes; repaired: {len(live)} nodes"
        assert f"== {scene}: episode demo-" in r.stdout
    assert r.stdout.count("Colliding nodes") == 2 and "0 lost" in r.stdout
    # repair_ready_ms printed beside each table, a number of ms
    ready = re.findall(r"repair_ready_ms +([0-9.]+)", r.stdout)
    assert len(ready) == 2 and all(float(x) > 0 for x in ready), r.stdout
    assert "collision feedback on" in r.stdout and r.stdout.count("live repair      accepted, strict-valid") == 2


def test_demo_fails_cleanly_on_a_bad_scene(tmp_path):
    env = child_env()
    r = subprocess.run([sys.executable, "-m", "pathmod.cli", "demo", "--out", str(tmp_path / "d"), "--scenes", "atlantis"],
                       capture_output=True, text=True, timeout=60, env=env, cwd=ROOT)
    assert r.returncode == 2 and "unknown scene 'atlantis'" in r.stderr
