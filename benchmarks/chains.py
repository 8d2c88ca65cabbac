"""``pathmod bench chains``: which fallback chain should ``pathmod repair`` run by default?

Runs candidate strategy chains (same post-processing) on every built-in scene and prints accepted
runs (strict re-check included), median validity checks (machine-independent), median time and
median length. The numbers behind ``repair.DEFAULT_METHODS`` (docs/strategies.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from benchmarks.support import common_args

CHAINS = (("bridge",), ("retraction", "bridge"), ("ordered-random-walk", "bridge"), ("retraction",),
          ("ordered-random-walk",))


def add_args(p) -> None:
    common_args(p, seeds=5, scenes="every built-in scene")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.chains")
    add_args(ap)
    return run(ap.parse_args(argv))


def run(args) -> int:
    from pathmod.standard_parts import strict_valid
    from pathmod.repair import DEFAULT_POSTPROCESS, make_settings, repair
    from pathmod.scenes import BUILTIN, load_scene
    names = args.scenes.split(",") if args.scenes else list(BUILTIN)
    seeds = 1 if args.quick else args.seeds
    if args.quick and not args.scenes:
        names = names[:2]
    rows, out = [], []
    for name in names:
        sc = load_scene(name)
        checker = sc.checker()
        path = sc.original_path()
        checker.valid_batch(path.states)
        for chain in CHAINS:
            runs = []
            for seed in range(seeds):
                c0, t0 = checker.stats.states, time.perf_counter()
                rep = repair(sc, path, make_settings(list(chain), seed=seed, postprocess=DEFAULT_POSTPROCESS), checker)
                dt, checks = time.perf_counter() - t0, checker.stats.states - c0
                ok = rep.accepted and strict_valid(rep.path, checker)
                runs.append({"seed": seed, "accepted": ok, "seconds": dt, "checks": checks,
                             "length": rep.after.length if ok else None})
            acc = [r for r in runs if r["accepted"]]
            row = {"scene": name, "chain": "+".join(chain), "accepted": len(acc), "runs": len(runs),
                   "median_checks": float(np.median([r["checks"] for r in runs])),
                   "median_seconds": float(np.median([r["seconds"] for r in runs])),
                   "median_length": float(np.median([r["length"] for r in acc])) if acc else None,
                   "original_length": path.length()}
            rows.append(row)
            out.append({**row, "runs_detail": runs})
            ln = "-" if row["median_length"] is None else f"{row['median_length']:.2f}"
            print(f"{name:<11}{row['chain']:<30}{row['accepted']:>3}/{row['runs']:<3}{row['median_checks']:>10.0f}"
                  f"{row['median_seconds']:>9.3f}{ln:>10}", flush=True)
    with open(args.json or "bench-chains.json", "w") as f:
        json.dump({"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "postprocess": list(DEFAULT_POSTPROCESS),
                   "rows": out}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
