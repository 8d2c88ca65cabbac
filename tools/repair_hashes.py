"""Hashes of repaired paths, to prove a refactor changed nothing: ``python tools/repair_hashes.py``.

Repairs every built-in scene's original path with seeds 1..3 for each chain below and prints
one line per run: scene, chain, seed, node count, sha256 of the repaired states' bytes. Run it
before and after a change and ``diff`` the outputs (identical lines: identical paths).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys

# measure this checkout's code, not whatever pathmod is installed (an editable install elsewhere)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

#: (label, methods, params, checker kind): methods None is the default pipeline (default chain and
#: default post-processing); checker None is the scene's default checker. The FCL runs cover the
#: contact code paths of a second checker (retraction and bridge's contact-guided corrections).
CHAINS = (("default", None, {}, None),
          ("random-walk", ["random-walk"], {}, None),
          ("retraction", ["retraction"], {"retraction": {"keep_partial": True}}, None),
          ("ordered-random-walk", ["ordered-random-walk"], {}, None),
          ("retraction+bridge", ["retraction", "bridge"], {}, None),
          ("default-fcl", None, {}, "fcl"),
          ("retraction-fcl", ["retraction"], {"retraction": {"keep_partial": True}}, "fcl"))


#: the parts whose ``time_limit`` is a safety net: lifted, so that a loaded machine cannot end a
#: search early and the hashes depend on the code and the seed only
TIMED = ("bridge", "shortcut", "partial-shortcut", "reduce-vertices", "smooth", "resample")


def main(argv=None) -> int:
    from pathmod.repair import make_settings, repair
    from pathmod.scenes import builtin_names, load_scene
    ap = argparse.ArgumentParser(prog="python tools/repair_hashes.py")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--scenes", help="comma-separated (default: every built-in scene)")
    ap.add_argument("--chains", help="comma-separated labels (default: all of " +
                    ", ".join(c[0] for c in CHAINS) + ")")
    ap.add_argument("--time-limits", action="store_true",
                    help="keep the parts' time limits (default: lifted, see TIMED)")
    args = ap.parse_args(argv)
    names = args.scenes.split(",") if args.scenes else list(builtin_names())
    chains = [c for c in CHAINS if not args.chains or c[0] in args.chains.split(",")]
    for name in names:
        scene = load_scene(name)
        path = scene.original_path()
        for label, methods, params, kind in chains:
            checker = scene.checker(kind) if kind else None
            for seed in range(1, args.seeds + 1):
                given = dict(params) if args.time_limits else {**{n: {"time_limit": 3600} for n in TIMED}, **params}
                rep = repair(scene, path, make_settings(methods, given, seed=seed), checker)
                h = hashlib.sha256(rep.path.states.astype("<f8").tobytes()).hexdigest()
                print(f"{name:<12} {label:<20} seed {seed} nodes {len(rep.path):>5} "
                      f"accepted {int(rep.accepted)} {h}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
