"""Default repairs re-checked finer: ``python tools/fine_recheck.py SCENE [--seeds 36] [--factor 10]``.

For each seed k: the operator-like input ``noisy_path(scene, k)`` (OMPL.app problems; the scene's
original path for other scenes), the default repair with seed k, then every node and edge of the
repaired path checked at ``resolution / factor``. Prints one line per seed (accepted, strict,
the edges that collide at the finer resolution, seconds) and the count of repairs with such an
edge: what docs/benchmarks.md reports for cubicles and Easy ("Grazing between checked states").
"""

from __future__ import annotations

import argparse
import os
import sys
import time

# measure this checkout's code, not whatever pathmod is installed (an editable install elsewhere)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main() -> int:
    import numpy as np
    from pathmod.repair import make_settings, repair
    from pathmod.scenes import load_scene
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", help="a built-in scene's name or a scene file (e.g. an OMPL.app .cfg)")
    ap.add_argument("--seeds", type=int, default=36)
    ap.add_argument("--factor", type=float, default=10.0, help="how much finer the re-check is")
    args = ap.parse_args()
    s = load_scene(args.scene)
    checker, fine = s.checker(), s.checker(resolution=s.resolution / args.factor)
    print(s.resolution_rule.text())
    bad, times = 0, []
    for seed in range(args.seeds):
        if s.source and s.source.endswith(".cfg"):
            from pathmod.scenes.ompl_app import noisy_path
            q = noisy_path(s, seed)
        else:
            q = s.original_path()
        t0 = time.perf_counter()
        rep = repair(s, q, make_settings(seed=seed), checker)
        times.append(time.perf_counter() - t0)
        P = rep.path.states
        nodes = fine.valid_batch(P)
        edges = np.flatnonzero(~fine.edges_valid(P, nodes=nodes))
        bad += bool(len(edges) or not nodes.all())
        print(f"seed {seed}: accepted {rep.accepted} strict {rep.result.verdict.strict_valid} nodes {len(P)} "
              f"colliding nodes {int((~nodes).sum())} edges colliding {edges.tolist()} {times[-1]:.2f} s", flush=True)
    print(f"repairs with a node or edge invalid at 1/{args.factor:g} of the resolution: {bad}/{args.seeds}; "
          f"median repair {np.median(times):.3f} s, total {sum(times):.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
