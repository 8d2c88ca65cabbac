"""``pathmod bench paper``: the paper's Tables 1-3 on our scenes.

For each scene: the original path, then Random Walk with the paper's parameters (d, m, s) over
several seeds (mean and standard deviation), beside the paper's own numbers.
"""

from __future__ import annotations

import json
import platform
import time

import numpy as np

from pathmod.metrics import evaluate
from pathmod.modifier import ModifierSettings, modify
from pathmod.scenes import BUILTIN, load_scene

from benchmarks.support import common_args

COLS = ("length", "nodes", "colliding_nodes", "invalid_edges", "components")


def run_scene(name: str, seeds: int) -> dict:
    scene = load_scene(name)
    paper = scene.paper
    checker = scene.checker()
    path = scene.original_path()
    original = evaluate(path, checker, scene.start, scene.goal).as_dict()
    params = {"directions": paper["directions"], "max_steps": paper["max_steps"], "step_size": paper["step_size"]}
    runs = []
    for seed in range(seeds):
        s = ModifierSettings(strategies=("random-walk",), params={"random-walk": params}, seed=seed)
        t = time.perf_counter()
        r = modify(path, checker, s, scene.start, scene.goal, scene=scene)
        runs.append({**r.verdict.metrics.as_dict(), "seed": seed, "accepted": r.accepted,
                     "seconds": time.perf_counter() - t, "checks": r.checks})
    stats = {c: {"mean": float(np.mean([r[c] for r in runs])), "std": float(np.std([r[c] for r in runs]))}
             for c in COLS + ("seconds", "checks")}
    return {"scene": name, "table": paper["table"], "params": params, "original": original,
            "random_walk": {"runs": runs, "stats": stats, "solved": sum(r["connects"] for r in runs)},
            "paper": {"original": paper["original"], "random_walk": paper["random_walk"]}}


def format_scene(res: dict) -> str:
    p, o, st = res["params"], res["original"], res["random_walk"]["stats"]
    pp = res["paper"]
    head = f"{'Path':<26}{'Dirs':>6}{'Steps':>7}{'Step':>7}{'Length':>18}{'Nodes':>14}{'Collisions':>13}{'Invalid edges':>15}{'Solved':>9}"
    def ms(c, fmt="{:.1f}"):
        return f"{fmt.format(st[c]['mean'])} ± {fmt.format(st[c]['std'])}"
    n = len(res["random_walk"]["runs"])
    rows = [
        f"Table {res['table']}: {res['scene']}",
        head,
        f"{'Original path':<26}{'N/A':>6}{'N/A':>7}{'N/A':>7}{o['length']:>18.2f}{o['nodes']:>14d}{o['colliding_nodes']:>13d}{o['invalid_edges']:>15d}{'no' if not o['connects'] else 'yes':>9}",
        f"{'Random Walk (ours, ' + str(n) + ' seeds)':<26}{p['directions']:>6}{p['max_steps']:>7}{p['step_size']:>7g}{ms('length'):>18}{ms('nodes', '{:.0f}'):>14}{ms('colliding_nodes'):>13}{ms('invalid_edges'):>15}{str(res['random_walk']['solved']) + '/' + str(n):>9}",
        f"{'Paper: original':<26}{'':>6}{'':>7}{'':>7}{pp['original']['length']:>18g}{pp['original']['nodes']:>14d}{pp['original']['collisions']:>13d}{pp['original']['invalid_edges']:>15d}",
        f"{'Paper: Random Walk':<26}{p['directions']:>6}{p['max_steps']:>7}{p['step_size']:>7g}{pp['random_walk']['length']:>18g}{pp['random_walk']['nodes']:>14d}{pp['random_walk']['collisions']:>13d}{pp['random_walk']['invalid_edges']:>15d}",
    ]
    return "\n".join(rows)


def add_args(p) -> None:
    common_args(p, seeds=5, scenes="the paper's scenes")


def run(args) -> int:
    names = args.scenes.split(",") if args.scenes else [n for n in BUILTIN if BUILTIN[n].get("paper")]
    seeds = 2 if args.quick else args.seeds
    results = []
    for name in names:
        res = run_scene(name, seeds)
        results.append(res)
        print(format_scene(res))
        print()
    out = args.json or "bench-paper.json"
    with open(out, "w") as f:
        json.dump({"benchmark": "paper", "date": time.strftime("%Y-%m-%d"), "machine": platform.platform(),
                   "seeds": seeds, "results": results}, f, indent=1)
    print(f"wrote {out}")
    return 0
