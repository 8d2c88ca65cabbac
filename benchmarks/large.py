"""``pathmod bench large``: repair on the large mesh problem against OMPL's simplifier.

The problem is the synthetic Apartment (``benchmarks.support.apartment``, written into a temporary
folder: the real Apartment is not installed here; ``--scenes FILE.cfg`` takes another problem): 3.9 MB of COLLADA, a piano among rooms, the
operator-like input ``noisy_path(scene, 0)`` (colliding nodes and invalid edges). Every method
gets the same input and the same checker (the scene's default: FCL at the default resolution):

- ``pathmod``: the default pipeline (``benchmarks.compare``), one run per seed;
- ``ompl-repair``: OMPL's ``PathSimplifier.simplify`` on the input (``benchmarks/support/ompl_runner.py``,
  one process per seed).

Targets (issue #9): pathmod's median time at most 2x OMPL's, its median length at most 1.05x,
every run accepted and strict-valid; the peak RSS of a whole ``pathmod repair`` (a fresh process:
load, rule, checker, repair) at most 500 MB.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

from benchmarks.support import common_args

TIME_RATIO, LENGTH_RATIO, RSS_MB = 2.0, 1.05, 500.0

#: the child: what ``pathmod repair`` does on the problem, then its peak RSS
_CHILD = r"""
import json, resource, sys, time
from pathmod.scenes import load_scene
from pathmod.repair import make_settings, repair
t0 = time.perf_counter()
s = load_scene(sys.argv[1])
rep = repair(s, s.original_path(), make_settings(seed=int(sys.argv[2])), s.checker())
print(json.dumps({"seconds": time.perf_counter() - t0, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "accepted": bool(rep.accepted)}))
"""


def peak_rss(cfg: str, seed: int = 0) -> dict:
    from services.net.procs import child_env
    r = subprocess.run([sys.executable, "-c", _CHILD, cfg, str(seed)], capture_output=True, text=True,
                       env=child_env(), timeout=900)
    if r.returncode != 0:
        return {"error": (r.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def add_args(p) -> None:
    common_args(p, seeds=5, scenes="the synthetic Apartment; or an OMPL.app .cfg")


def run(args) -> int:
    from benchmarks.compare import format_table, run_scene
    from benchmarks.support.apartment import write_apartment
    quick = getattr(args, "quick", False)
    seeds = 2 if quick else (getattr(args, "seeds", None) or 5)
    time_limit = 20.0
    with tempfile.TemporaryDirectory() as tmp:
        given = getattr(args, "scenes", None)  # the real Apartment.cfg, where it is at hand
        cfg = given.split(",")[0] if given else write_apartment(os.path.join(tmp, "apartment"))
        res = run_scene(cfg, seeds, time_limit, ("pathmod", "ompl-repair"), log=lambda s: print(s, flush=True))
        mem = peak_rss(cfg)
    print()
    print(format_table([res]))
    ours, ompl = res["summary"]["pathmod"], res["summary"]["ompl-repair"]
    t = ours["median_seconds"] / ompl["median_seconds"] if ours["median_seconds"] and ompl["median_seconds"] else None
    ln = ours["median_length"] / ompl["median_length"] if ours["median_length"] and ompl["median_length"] else None
    verdict = lambda ok: "met" if ok else "MISSED"
    print(f"pathmod / ompl-repair: median time x{t:.2f} (target <= {TIME_RATIO}: {verdict(t is not None and t <= TIME_RATIO)}), "
          f"median length x{ln:.3f} (target <= {LENGTH_RATIO}: {verdict(ln is not None and ln <= LENGTH_RATIO)}); "
          f"accepted {ours['accepted']}/{ours['runs']}" if t and ln else "pathmod / ompl-repair: no ratio (a side failed)")
    if "error" in mem:
        print(f"peak RSS: error {mem['error']}")
    else:
        print(f"peak RSS of load + repair (fresh process): {mem['peak_rss_mb']:.0f} MB "
              f"(target <= {RSS_MB:.0f} MB: {verdict(mem['peak_rss_mb'] <= RSS_MB)}), {mem['seconds']:.1f} s")
    print(f"load average {os.getloadavg()[0]:.1f}")
    out = getattr(args, "json", None) or "bench-large.json"
    with open(out, "w") as f:
        json.dump({"benchmark": "large", "result": res, "time_ratio": t, "length_ratio": ln, "peak_rss": mem,
                   "load_average": os.getloadavg()[0]}, f, indent=1)
    print(f"wrote {out}")
    return 0
