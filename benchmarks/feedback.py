"""``pathmod bench feedback``: the feedback step's cost (benchmarks/support/feedback_loop.py), then the
scripted operator with and without force feedback.

The operator part runs each seeded operator (``--seeds``, default 5; 4 s routes as in the demo)
on walls, hook_rigid and the jointed arm arm_shelf (joint-space waypoints, a leader arm's
operator) twice, in process and in simulated time (the teleop loop's order: read, feedback,
feel), and counts colliding nodes: in the raw stream without feedback, in the raw stream with
it, and in the recorded proxy stream (plus its invalid edges). Targets (issue #10):
0 colliding proxy nodes; raw colliding nodes with feedback at most 10% of those without.
"""

from __future__ import annotations

import numpy as np

from benchmarks.support.feedback_loop import run_cost
from pathmod.feedback import Feedback
from pathmod.scenes import load_scene

from recorder.devices import make_device

from benchmarks.support import common_args

TARGET_RAW_RATIO = 0.10
SCENES = ("walls", "hook_rigid", "arm_shelf")


def drive(scene, dev, feedback: bool = True, limit: int | None = None):
    """Run ``dev`` in the teleop loop's order (read, feedback, feel) without the network, until it
    is done or ``limit`` ticks: (raw states, proxy states or None)."""
    fb = Feedback(scene) if feedback else None
    raw, proxy = [], []
    with dev:
        for _ in range(limit or 10 ** 9):
            c = dev.read()
            raw.append(c.q)
            if fb is not None:
                r = fb.step(c.q)
                dev.feel(r)
                proxy.append(r.proxy)
            if c.done:
                break
    return np.array(raw), (np.array(proxy) if fb is not None else None)


def operate(scene, seed: int, duration: float, feedback: bool):
    """One scripted episode (a stuck operator cannot hang the benchmark: 20x its duration at most)."""
    dev = make_device("scripted", scene, seed=seed, duration=duration)
    return drive(scene, dev, feedback, int(20 * duration * dev.rate_hz))


def operator_table(seeds: int, duration: float = 4.0) -> list[dict]:
    rows = []
    for name in SCENES:
        scene = load_scene(name)
        checker = scene.checker()
        r = {"scene": name, "seeds": seeds, "raw_without": 0, "raw_with": 0, "proxy_nodes": 0, "proxy_edges": 0,
             "ticks_without": 0, "ticks_with": 0, "reached_goal": 0}
        for seed in range(seeds):
            raw0, _ = operate(scene, seed, duration, False)
            raw1, proxy = operate(scene, seed, duration, True)
            r["raw_without"] += int((~checker.valid_batch(raw0)).sum())
            r["raw_with"] += int((~checker.valid_batch(raw1)).sum())
            r["proxy_nodes"] += int((~checker.valid_batch(proxy)).sum())
            r["proxy_edges"] += int((~checker.edges_valid(proxy)).sum())
            r["ticks_without"] += len(raw0)
            r["ticks_with"] += len(raw1)
            r["reached_goal"] += int(scene.space.distance(proxy[-1], scene.goal) <= scene.space.distance(raw0[-1], scene.goal)
                                     + 0.05 * scene.bounding_radius)
        r["raw_ratio"] = r["raw_with"] / r["raw_without"] if r["raw_without"] else 0.0
        r["target_met"] = r["proxy_nodes"] == 0 and r["raw_ratio"] <= TARGET_RAW_RATIO
        rows.append(r)
    return rows


def format_operator(rows: list[dict]) -> str:
    lines = [f"scripted operator, 4 s routes, colliding nodes summed over seeds (targets: proxy 0, raw with "
             f"feedback <= {100 * TARGET_RAW_RATIO:.0f}% of without)",
             f"{'scene':<12}{'seeds':>6}{'raw without':>13}{'raw with':>10}{'ratio':>8}{'proxy nodes':>13}"
             f"{'proxy edges':>13}{'longer':>8}{'at goal':>9}  target"]
    for r in rows:
        lines.append(f"{r['scene']:<12}{r['seeds']:>6}{r['raw_without']:>13}{r['raw_with']:>10}{100 * r['raw_ratio']:>7.1f}%"
                     f"{r['proxy_nodes']:>13}{r['proxy_edges']:>13}{r['ticks_with'] / r['ticks_without']:>7.2f}x"
                     f"{r['reached_goal']:>5}/{r['seeds']:<3}  {'met' if r['target_met'] else 'NOT met'}")
    return "\n".join(lines)


def add_args(p) -> None:
    common_args(p, seeds=5, scenes="walls,hook_rigid,arm_shelf",
                seconds="the feedback step's run per scene (default 30; --quick 3)")


def run(args) -> int:
    seeds = 2 if args.quick else (args.seeds or 5)
    rows = operator_table(seeds)
    code = run_cost(args, extra={"operator": rows})
    print()
    print(format_operator(rows))
    return code
