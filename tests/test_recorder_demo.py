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
                       capture_output=True, text=True, timeout=240, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    for scene in ("walls", "hook_rigid"):
        sc = load_scene(scene)
        for stem, feedback in ((scene, True), (f"{scene}.nofeedback", False)):
            rec, rep = np.load(out / f"{stem}.recorded.npy"), np.load(out / f"{stem}.repaired.npy")
            assert rec.shape[1] == 7 and rep.shape[1] == 7 and len(rec) > 10
            # the demo's point (issue 21): the raw device stream collides, with feedback on too
            # (the operator reacts late, so its hand overshoots into the walls)
            raw = evaluate(Path(rec, sc.space), sc.checker())
            assert raw.colliding_nodes > 0 and raw.invalid_edges > 0, (stem, raw)
            # the repaired path is valid, re-checked here with the scene's own checker: no colliding
            # node, no invalid edge, from the recorded start to the recorded goal
            m = evaluate(Path(rep, sc.space), sc.checker(), rec[0], rec[-1])
            assert (m.colliding_nodes, m.invalid_edges, m.components, m.connects) == (0, 0, 1, True), (stem, m)
            live = np.load(out / f"{stem}.live_repaired.npy")
            labels = ["raw", "proxy", "live repair", "service repair"] if feedback else ["raw", "live repair",
                                                                                         "service repair"]
            if feedback:
                # the proxy stream (one node per sample) never collides, and the live repaired path is
                # valid from the proxy's start to its goal
                proxy = np.load(out / f"{stem}.proxy.npy")
                assert len(proxy) > len(rec) and not (~sc.checker().valid_batch(proxy)).any()
                a, b = proxy[0], proxy[-1]
                counts = [len(rec), len(proxy), len(live), len(rep)]
            else:
                assert not (out / f"{stem}.proxy.npy").exists()
                a, b = rec[0], rec[-1]
                counts = [len(rec), len(live), len(rep)]
            m = evaluate(Path(live, sc.space), sc.checker(), a, b)
            assert (m.colliding_nodes, m.invalid_edges, m.components, m.connects) == (0, 0, 1, True), (stem, m)
            png = (out / f"{stem}.png").read_bytes()
            assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
            # the picture drew every path, marked the raw path's colliding nodes (and none on the
            # others) and the agent's body at poses along the raw and live repaired paths (its text
            # chunk says what it drew)
            with Image.open(out / f"{stem}.png") as im:
                drawn = im.text["Description"]
            paths, marked, bodies, ticks = drawn.split(" | ")
            assert ticks == "tick labels overlapping: 0"
            assert paths == "paths: " + "; ".join(f"{k}: {n} nodes" for k, n in zip(labels, counts))
            assert marked == "colliding nodes marked: " + ", ".join(
                f"{k} {raw.colliding_nodes if k == 'raw' else 0}" for k in labels)
            assert bodies.startswith("body boxes drawn: raw ") and ", live repair " in bodies
        assert f"== {scene} (collision feedback on, the operator reacting 40 ms late): episode demo-" in r.stdout
        assert f"== {scene} (collision feedback off): episode demo-" in r.stdout
    assert r.stdout.count("Colliding nodes") == 4 and r.stdout.count("Invalid edges") == 4 and "0 lost" in r.stdout
    # repair_ready_ms printed beside each table, a number of ms
    ready = re.findall(r"repair_ready_ms +([0-9.]+)", r.stdout)
    assert len(ready) == 4 and all(float(x) > 0 for x in ready), r.stdout
    assert r.stdout.count("live repair      accepted, strict-valid") == 4


def test_a_late_reacting_operator_overshoots_into_obstacles_and_its_proxy_does_not():
    # the scripted operator with feedback, as the demo runs it: reacting 40 ms late its hand (the
    # raw stream) sinks into the walls before the force pushes it back; at once (the default) it
    # does not; the proxy stays out either way
    from pathmod.feedback import Feedback
    sc = load_scene("walls")
    got = {}
    for ms in (0.0, 40.0):
        fb, raw, proxy = Feedback(sc), [], []
        with make_device("scripted", sc, seed=1, duration=4.0, reaction_ms=ms) as d:
            while True:
                c = d.read()
                raw.append(c.q)
                d.feel(fb.step(c.q))
                proxy.append(fb.proxy.copy())
                if c.done:
                    break
        raw = resample(np.array(raw), sc.space, sc.resolution)
        got[ms] = (evaluate(Path(raw, sc.space), sc.checker()).colliding_nodes,
                   int(np.sum(~sc.checker().valid_batch(np.array(proxy)))))
    assert got[0.0] == (0, 0) and got[40.0][0] >= 10 and got[40.0][1] == 0, got


def test_demo_fails_cleanly_on_a_bad_scene(tmp_path):
    env = child_env()
    r = subprocess.run([sys.executable, "-m", "pathmod.cli", "demo", "--out", str(tmp_path / "d"), "--scenes", "atlantis"],
                       capture_output=True, text=True, timeout=60, env=env, cwd=ROOT)
    assert r.returncode == 2 and "unknown scene 'atlantis'" in r.stderr


def test_pictures_have_readable_ticks_units_and_the_body(tmp_path):
    # issue 21: the old 3D view's y tick labels ran into one another (24 overlapping pairs on
    # walls); the picture counts its own overlapping tick labels, and that count can be nonzero
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from recorder.plot import plot_paths, tick_overlaps
    fig, ax = plt.subplots(figsize=(2, 2))
    ax.set_yticks(np.linspace(0, 1, 60))
    assert tick_overlaps(fig) > 0
    plt.close(fig)
    for name in ("walls", "hook_rigid"):
        sc = load_scene(name)
        q = sc.original_path().states
        bad = ~sc.checker().valid_batch(q)
        png = tmp_path / f"{name}.png"
        plot_paths(sc, {"raw": q}, str(png), name, {"raw": bad}, {"raw": evaluate(Path(q, sc.space), sc.checker())})
        with Image.open(png) as im:
            parts = im.text["Description"].split(" | ")
        assert parts[0] == f"paths: raw: {len(q)} nodes" and parts[1] == f"colliding nodes marked: raw {bad.sum()}"
        assert parts[2].startswith("body boxes drawn: raw ") and parts[-1] == "tick labels overlapping: 0"
