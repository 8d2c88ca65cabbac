"""``pathmod bench compare``: repair methods side by side (also ``python -m benchmarks.compare``).

(About 460 lines: the methods, the per-stage and per-segment check counts and the targets
table read the same runs; split, each part would re-run or re-pass them.)

On each scene, the same input path (the scene's operator-like original) and the same validity
checker (the scene's default checker at the scene's resolution) for every method:

- ``pathmod``: our default pipeline (``repair.DEFAULT_METHODS`` then ``DEFAULT_POSTPROCESS``);
- ``random-walk``: the paper's Random Walk with the paper's parameters for that scene;
- ``ompl-repair``: OMPL's ``PathSimplifier`` on the input: simplifyMax's loop (which runs
  ``checkAndRepair``) bounded by the time limit (``simplify(path, maxTime)``);
- ``ompl-rrtconnect``: OMPL's RRTConnect from the start and goal alone, then ``simplifyMax``,
  with a time limit.

A run is *accepted* when our checker finds it starts at the start, ends at the goal, has no
colliding node and no invalid edge, and passes the strict (4x finer) re-check. OMPL runs one
process per seed (its RNG can only be seeded before the first draw, and not with 0, so our seed k is
OMPL's k + 1): ``benchmarks/support/ompl_runner.py``.
On the OMPL.app problems (``.cfg``) each seed ``k`` repairs its own operator path,
``noisy_path(scene, k)`` (the input row shows seed 0's), for every method alike: ten seeds are
ten noisy paths, as a user's recordings would be. Our runs also record where their checks went
(``checks_by_stage``, ``pathmod.modifier.stage_checks``), printed as a second table of medians,
and per modified segment (``checks_by_segment``, in the JSON).
On jointed arms (arm_shelf, jaco_shelf, pusher_table) OMPL plans in a ``RealVectorStateSpace``
over the joints' bounds with the same checker and motion resolution: the joint-space peer.
With ``--end-to-end``, each OMPL.app seed's repair also runs as a user runs it, ``pathmod repair``
in a process of its own (imports, the scene's load, the repair, the file written), its wall time
against OMPL's repair time plus 1 s (issue 19), and OMPL's whole process (ompl's imports and the
scene's load through pathmod's loader: OMPL.app's own loader is not in the pip package) beside it.
Prints one table per scene, then issue 19's targets, each judged from this run's medians
(``target_table``: the paper's scenes' median times, the OMPL.app problems against OMPL's repair,
the arms against RRTConnect), and writes JSON (every run).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

from services.net.procs import ROOT, child_env

from benchmarks.support import common_args

METHODS = ("pathmod", "random-walk", "ompl-repair", "ompl-rrtconnect")


def _evaluate(scene, checker, states, seconds, checks, clearance, extra=None) -> dict:
    from pathmod.metrics import evaluate
    from pathmod.standard_parts import strict_valid
    from pathmod.path import Path
    from pathmod.quality import smoothness
    if states is None or len(states) == 0:
        return {"accepted": False, "strict": False, "seconds": seconds, "checks": checks, "length": None,
                "nodes": 0, "colliding_nodes": None, "invalid_edges": None, **(extra or {})}
    path = Path(np.asarray(states, float), scene.space)
    s0 = checker.stats.snapshot()  # our evaluation is not counted as the method's checks
    m = evaluate(path, checker, scene.start, scene.goal)
    strict = strict_valid(path, checker)
    c = clearance.of(path)
    checker.stats = s0
    return {"accepted": bool(m.connects and strict), "strict": bool(strict), "seconds": seconds, "checks": checks,
            "length": m.length, "nodes": m.nodes, "colliding_nodes": m.colliding_nodes,
            "invalid_edges": m.invalid_edges, "smoothness": smoothness(path), "clearance": c["min"],
            **(extra or {})}


def _ompl(scene_name: str, path_file: str, seed: int, time_limit: float,
          runs=("ompl-repair", "ompl-rrtconnect")) -> dict | None:
    env = child_env()
    limit = 3 * time_limit + 120  # both OMPL runs are bounded by time_limit; this is for hangs
    try:
        # OMPL's RNG takes no seed 0 (it warns and uses 1): our seed k is OMPL's k + 1
        r = subprocess.run([sys.executable, "-m", "benchmarks.support.ompl_runner", scene_name, path_file, str(seed + 1),
                            str(time_limit), ",".join(runs)], capture_output=True, text=True, cwd=ROOT, env=env,
                           timeout=limit)
    except subprocess.TimeoutExpired:
        sys.stderr.write(f"ompl run timed out ({scene_name}, seed {seed}) after {limit:.0f} s\n")
        return {"ompl-repair": {"seconds": limit, "timeout": True}, "ompl-rrtconnect": {"seconds": limit, "timeout": True}}
    lines = [x for x in r.stdout.splitlines() if x.startswith("{")]
    if r.returncode != 0 or not lines:
        sys.stderr.write(f"ompl run failed ({scene_name}, seed {seed}): {r.stderr[-500:]}\n")
        return None
    return json.loads(lines[-1])


def _cold_repair(scene_name: str, path_file: str, seed: int, out_file: str) -> dict:
    """``pathmod repair`` as a user runs it, in a process of its own (imports, the scene's load
    with its mesh cache, the repair, the output written): its wall seconds and the sha1 of the
    states it wrote (the in-process repair's, when the command gives the same path)."""
    import hashlib
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pathmod", "repair", scene_name, path_file, "-o", out_file,
                        "--seed", str(seed)], capture_output=True, text=True, cwd=ROOT, env=child_env(), timeout=600)
    wall = time.perf_counter() - t0
    if r.returncode not in (0, 1) or not os.path.isfile(out_file):  # 1: written, not accepted
        sys.stderr.write(f"pathmod repair failed ({scene_name}, seed {seed}): {r.stderr[-500:]}\n")
        return {"wall_with_load": None}
    states = np.ascontiguousarray(np.load(out_file, allow_pickle=False), float)
    return {"wall_with_load": wall, "sha1": hashlib.sha1(states.tobytes()).hexdigest()}


def run_scene(name: str, seeds: int, time_limit: float, methods, log=print, budget: float | None = 60.0,
              end_to_end: bool = False) -> dict:
    """One scene's runs; ``budget``: our repairs' time budget (``pathmod repair``'s default, 60 s:
    what a user gets; the hard OMPL.app puzzles can take that long)."""
    from pathmod.metrics import evaluate
    from pathmod.quality import Clearance, quality
    from pathmod.repair import make_settings, repair
    from pathmod.scenes import load_scene
    from benchmarks.support.cells import CELLS, cell_original
    from pathmod.path import Path
    cell_dir, target = None, name
    if name in CELLS:  # built now from pip-installed models, in a folder kept for the run
        cell_dir = tempfile.mkdtemp(prefix=f"pathmod-{name}-")
        target = CELLS[name](cell_dir)  # the OMPL process loads the same file
        scene = load_scene(target)
        path = Path(cell_original(scene), scene.space, {"scene": scene.name, "kind": "original"})
    else:
        scene = load_scene(name)
        path = scene.original_path()
    checker = scene.checker()
    per_seed = name.endswith(".cfg")  # OMPL.app: one noisy operator path per seed
    if per_seed:
        from pathmod.scenes.ompl_app import noisy_path
    checker.valid_batch(path.states)  # build the batch checker once, outside every timing
    if getattr(checker, "supports_distance", False):  # ... and what its first capped distance builds
        checker.distances(path.states[:1], 1.0)  # (the FCL mesh body's coal BVHs: 0.1 s on spirelli)
    clearance = Clearance(scene, checker=checker)
    original = {**evaluate(path, checker, scene.start, scene.goal).as_dict(), **quality(scene, path, clearance)}
    paper = scene.paper or {}
    rw_params = {k: paper[k] for k in ("directions", "max_steps", "step_size") if k in paper}
    runs = {m: [] for m in methods}
    with tempfile.TemporaryDirectory() as tmp:
        path_file = os.path.join(tmp, "input.npy")
        np.save(path_file, path.states)
        for seed in range(seeds):
            if per_seed:
                path = noisy_path(scene, seed)
                np.save(path_file, path.states)
            if "pathmod" in runs:
                c0, t0, u0 = checker.stats.states, time.perf_counter(), time.process_time()
                rep = repair(scene, path, make_settings(seed=seed, time_budget=budget), checker)
                dt, checks = time.perf_counter() - t0, checker.stats.states - c0
                if end_to_end and per_seed:
                    import hashlib
                    cold = _cold_repair(target, path_file, seed, os.path.join(tmp, "out.npy"))
                    cold["same_path"] = cold.get("sha1") == hashlib.sha1(
                        np.ascontiguousarray(rep.path.states).tobytes()).hexdigest()
                else:
                    cold = {}
                runs["pathmod"].append(_evaluate(scene, checker, rep.path.states, dt, checks, clearance,
                                                 {**cold, "seed": seed, "strategy": rep.result.strategy,
                                                  "cpu_seconds": time.process_time() - u0,
                                                  "checks_by_stage": rep.checks_by_stage(),
                                                  "checks_by_segment": segment_checks(rep)}))
            if "random-walk" in runs:
                c0, t0 = checker.stats.states, time.perf_counter()
                rep = repair(scene, path, make_settings(["random-walk"], {"random-walk": rw_params}, seed=seed,
                                                        postprocess=()), checker)
                dt, checks = time.perf_counter() - t0, checker.stats.states - c0
                runs["random-walk"].append(_evaluate(scene, checker, rep.path.states, dt, checks, clearance,
                                                     {"seed": seed}))
            if "ompl-repair" in runs or "ompl-rrtconnect" in runs:
                t0 = time.perf_counter()
                out = _ompl(target, path_file, seed, time_limit,
                            tuple(m for m in ("ompl-repair", "ompl-rrtconnect") if m in runs))
                process = time.perf_counter() - t0  # its process: ompl's imports, the scene's load, the runs
                for key in ("ompl-repair", "ompl-rrtconnect"):
                    if key not in runs:
                        continue
                    o = (out or {}).get(key) or {}
                    runs[key].append(_evaluate(scene, checker, o.get("states"), o.get("seconds"), o.get("checks"),
                                               clearance, {"seed": seed, "solved": o.get("solved"),
                                                           "cpu_seconds": o.get("cpu_seconds"),
                                                           "process_seconds": process}))
            log(f"  {name} seed {seed}: " + ", ".join(
                f"{m} {'ok' if r[-1]['accepted'] else 'FAIL'} {r[-1]['seconds'] or 0:.2f}s" for m, r in runs.items()))
    if cell_dir is not None:
        import shutil
        shutil.rmtree(cell_dir, ignore_errors=True)
    return {"scene": name, "original": original, "inputs": "noisy_path(scene, seed)" if per_seed else ("support.cells.cell_original(scene)" if cell_dir else "original_path()"), "params": {"random-walk": rw_params, "time_limit": time_limit},
            "runs": runs, "summary": {m: summarise(r) for m, r in runs.items()}}


def segment_checks(rep) -> list:
    """Where the strategies' segment checks went: [strategy, lo, hi, checks, seconds, fixed,
    note] per modified segment (``SegmentReport``), in the order they ran (the ``--json`` file
    only: spirelli's few widened bridges hold most of its checks)."""
    return [[a.strategy, s.lo, s.hi, int(s.checks), round(float(s.seconds), 4), s.fixed, s.note]
            for a in rep.result.attempts for s in a.segments if s.decision == "modify"]


def _median(vals):
    vals = [v for v in vals if v is not None]
    return float(np.median(vals)) if vals else None


def stage_medians(runs: list[dict]) -> dict | None:
    """The median checks of each stage over the runs that report them (None if none does)."""
    runs = [r["checks_by_stage"] for r in runs if r.get("checks_by_stage")]
    if not runs:
        return None
    names = list(dict.fromkeys(k for r in runs for k in r))
    return {k: float(np.median([r.get(k, 0) for r in runs])) for k in names}


def summarise(runs: list[dict]) -> dict:
    ok = [r for r in runs if r["accepted"]]
    return {"median_checks_by_stage": stage_medians(runs),"runs": len(runs), "accepted": len(ok), "success": len(ok) / len(runs) if runs else 0.0,
            "median_seconds": _median([r["seconds"] for r in runs]),
            # this process's CPU alone: on a machine shared with other jobs, wall time is mostly
            # theirs (Walls 0.09 s at load 5-7, 0.75 s at load 12); None where not measured
            "median_cpu_seconds": _median([r.get("cpu_seconds") for r in runs]),
            # ``--end-to-end``: a cold ``pathmod repair`` process, load included; OMPL's process
            "median_wall_with_load": _median([r.get("wall_with_load") for r in runs]),
            "median_process_seconds": _median([r.get("process_seconds") for r in runs]),
            "median_length": _median([r["length"] for r in ok]),
            "median_colliding_nodes": _median([r["colliding_nodes"] for r in runs]),
            "median_invalid_edges": _median([r["invalid_edges"] for r in runs]),
            "median_checks": _median([r["checks"] for r in runs]),
            "median_smoothness": _median([r.get("smoothness") for r in ok]),
            "median_clearance": _median([r.get("clearance") for r in ok])}


def _table_rows(results: list[dict]):
    """One list of formatted cells per row (the input path first, then each method), shared by
    the terminal table and the Markdown one so the two always say the same."""
    f = lambda v, fmt: "-" if v is None else fmt.format(v)
    for res in results:
        o = res["original"]
        yield [os.path.basename(res["scene"]), "(input)", "-", "-", f"{o['length']:.2f}", "1.00",
               f"{o['colliding_nodes']:d}", f"{o['invalid_edges']:d}", "-", f(o["smoothness"], "{:.3g}"),
               f(o["clearance_min"], "{:.3f}")]
        for m, s in res["summary"].items():
            ratio = None if s["median_length"] is None else s["median_length"] / o["length"]
            yield ["", m, f"{s['accepted']}/{s['runs']}", f(s["median_seconds"], "{:.3f}"),
                   f(s["median_length"], "{:.2f}"), f(ratio, "{:.2f}"), f(s["median_colliding_nodes"], "{:.0f}"),
                   f(s["median_invalid_edges"], "{:.0f}"), f(s["median_checks"], "{:.0f}"),
                   f(s["median_smoothness"], "{:.3g}"), f(s["median_clearance"], "{:.3f}")]


#: (terminal header, width, Markdown header) per column; the first two are left-aligned
_COLUMNS = (("scene", -12, "scene"), ("method", -17, "method"), ("accepted", 10, "accepted"),
            ("time s", 9, "median time s"), ("length", 10, "median length"), ("x orig", 8, "x original"),
            ("coll", 6, "colliding nodes"), ("inv", 6, "invalid edges"), ("checks", 10, "validity checks"),
            ("smooth", 10, "smoothness"), ("clear", 8, "clearance"))


def stage_table(results: list[dict], markdown: bool = False) -> str:
    """Our runs' median checks per stage, one row per scene (the stages as columns, in the order
    they ran; a strategy's fallback or a strict re-run adds its own), beside OMPL's whole repair
    (``ompl-repair``: simplifyMax on the same inputs) when it ran."""
    rows = [(os.path.basename(r["scene"]), r["summary"]["pathmod"].get("median_checks_by_stage") or {},
             (r["summary"].get("ompl-repair") or {}).get("median_checks"), r["summary"]["pathmod"]["median_checks"])
            for r in results if "pathmod" in r["summary"]]
    if not rows:
        return ""
    stages = list(dict.fromkeys(k for _, st, _, _ in rows for k in st))
    head = ["scene", *stages, "pathmod total", "ompl-repair"]
    cell = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
    body = [[name, *(cell(st.get(k)) for k in stages), cell(total), cell(ompl)] for name, st, ompl, total in rows]
    if markdown:
        line = lambda c: "| " + " | ".join(c) + " |"  # noqa: E731
        return "\n".join([line(head), "|---" * len(head) + "|", *(line(b) for b in body)])
    w = [max(len(str(x)) for x in col) + 2 for col in zip(head, *body)]
    fmt = lambda c: "".join(f"{x:<{w[0]}}" if i == 0 else f"{x:>{w[i]}}" for i, x in enumerate(c))  # noqa: E731
    return "\n".join([fmt(head), *(fmt(b) for b in body)])


#: issue 19's time targets for pathmod's median repair on the paper's scenes, in seconds
PAPER_TARGETS = {"narrow": 0.05, "walls": 0.05, "hook_rigid": 0.25}


def _quartiles(vals) -> str:
    vals = [v for v in vals if v is not None]
    return "-" if not vals else "{:.3f}-{:.3f}".format(*np.percentile(vals, [25, 75]))


def target_rows(results: list[dict]):
    """(scene, target, pathmod's figure, the peer's or the limit, met?) per target that these
    results can judge (issue 19): the paper's scenes' median times (``PAPER_TARGETS``, with
    pathmod's p25-p75); on the OMPL.app problems checks and time at most ``ompl-repair``'s and
    valid wherever it is; elsewhere, against ``ompl-rrtconnect`` where it ran (the arms): time
    at most 0.5x and length at most 1.1x."""
    f = lambda v: "-" if v is None else (f"{v:.3f}" if abs(v) < 100 else f"{v:,.0f}")  # noqa: E731
    for res in results:
        name, summ = os.path.basename(res["scene"]), res["summary"]
        ours = summ.get("pathmod")
        if not ours:
            continue
        t, runs = ours["median_seconds"], res["runs"]["pathmod"]
        cpu = lambda s: "" if s.get("median_cpu_seconds") is None else f", CPU {f(s['median_cpu_seconds'])}"  # noqa: E731
        key = os.path.splitext(name)[0]
        if key in PAPER_TARGETS:
            limit = PAPER_TARGETS[key]
            yield [name, f"median time <= {limit} s",
                   f"{f(t)} (p25-p75 {_quartiles([r['seconds'] for r in runs])}{cpu(ours)})",
                   f"{limit}", "yes" if t is not None and t <= limit else "no"]
        peer = summ.get("ompl-repair") if name.endswith(".cfg") else summ.get("ompl-rrtconnect")
        if not peer:
            continue
        label = "ompl-repair" if name.endswith(".cfg") else "ompl-rrtconnect"
        pt, pc, pl = peer["median_seconds"], peer["median_checks"], peer["median_length"]
        if name.endswith(".cfg"):
            c = ours["median_checks"]
            yield [name, f"checks <= {label}'s", f(c), f(pc), "yes" if None not in (c, pc) and c <= pc else "no"]
            yield [name, f"time <= {label}'s", f"{f(t)}{cpu(ours)}", f"{f(pt)}{cpu(peer)}",
                   "yes" if None not in (t, pt) and t <= pt else "no"]
            wl = ours.get("median_wall_with_load")
            if wl is not None and pt is not None:
                same = sum(bool(r.get("same_path")) for r in runs)
                yield [name, f"wall time, load included <= {label}'s + 1 s",
                       f"{f(wl)} (pathmod repair, {same}/{len(runs)} the same path)",
                       f"{f(pt + 1.0)} (its process: {f(peer.get('median_process_seconds'))})",
                       "yes" if wl <= pt + 1.0 else "no"]
            mine = {r["seed"]: r["accepted"] for r in runs}
            theirs = {r["seed"]: r["accepted"] for r in res["runs"][label]}
            fine = all(mine.get(k, False) for k, v in theirs.items() if v)
            yield [name, "valid wherever OMPL's is, and where not", f"{ours['accepted']}/{ours['runs']}",
                   f"{peer['accepted']}/{peer['runs']}", "yes" if fine and ours["accepted"] == ours["runs"] else "no"]
        else:
            ratio = None if None in (t, pt) or not pt else t / pt
            yield [name, f"time <= 0.5x {label}'s", f"{f(t)} ({f(ratio)}x{cpu(ours)})", f"{f(pt)}{cpu(peer)}",
                   "yes" if ratio is not None and ratio <= 0.5 else "no"]
            lr = None if None in (ours["median_length"], pl) or not pl else ours["median_length"] / pl
            yield [name, f"length <= 1.1x {label}'s", f"{f(ours['median_length'])} ({f(lr)}x)", f(pl),
                   "yes" if lr is not None and lr <= 1.1 else "no"]


def target_table(results: list[dict], markdown: bool = False) -> str:
    """``target_rows`` as a table ("" when no target applies)."""
    body = list(target_rows(results))
    if not body:
        return ""
    head = ["scene", "target", "pathmod", "peer / limit", "met?"]
    if markdown:
        line = lambda c: "| " + " | ".join(c) + " |"  # noqa: E731
        return "\n".join([line(head), "|---" * len(head) + "|", *(line(b) for b in body)])
    w = [max(len(str(x)) for x in col) + 2 for col in zip(head, *body)]
    return "\n".join("".join(f"{x:<{w[i]}}" for i, x in enumerate(c)) for c in [head, *body])


def format_table(results: list[dict]) -> str:
    def line(cells):
        return "".join(f"{c:<{-w}}" if w < 0 else f"{c:>{w}}" for c, (_, w, _) in zip(cells, _COLUMNS))
    head = line([h for h, _, _ in _COLUMNS])
    return "\n".join([head, "-" * len(head), *(line(r) for r in _table_rows(results))])


# ../shared beside the checkout (or beside the worktrees' parent)
OMPL_APP = next((d for d in (os.path.join(os.path.dirname(ROOT), "shared", "scenes", "ompl_app"),
                             os.path.join(os.path.dirname(os.path.dirname(ROOT)), "shared", "scenes", "ompl_app"))
                 if os.path.isdir(d)), "")


def markdown_table(results: list[dict]) -> str:
    """The same table as ``format_table``, as Markdown (docs/benchmarks.md)."""
    def line(cells):
        return "|" + "|".join(f" {c} " if c else " " for c in cells) + "|"
    rows = [line([h for _, _, h in _COLUMNS]), "|---" * len(_COLUMNS) + "|"]
    return "\n".join(rows + [line(r) for r in _table_rows(results)])


def default_scenes() -> list[str]:
    """Every built-in scene, the cells built from pip-installed models (``support.cells``: when
    their package is installed), then the OMPL.app problems beside the checkout, if present."""
    from benchmarks.support.cells import CELLS, UR5
    from pathmod.scenes import BUILTIN
    import importlib.util
    have = {"ur5_cell": os.path.isfile(UR5), "two_jacos": importlib.util.find_spec("dm_control") is not None}
    cells = [c for c in CELLS if have.get(c, True)]
    extra = [os.path.join(OMPL_APP, f) for f in ("Easy.cfg", "cubicles.cfg", "alpha-1.5.cfg", "spirelli.cfg")
             if os.path.isfile(os.path.join(OMPL_APP, f))]
    return list(BUILTIN) + cells + extra


def add_args(p) -> None:
    common_args(p, seeds=20, scenes="every built-in scene, then the OMPL.app problems beside the checkout")
    p.add_argument("--time-limit", type=float, help="OMPL RRTConnect time limit in seconds (default 10; --quick 2)")
    p.add_argument("--methods", help=f"comma-separated subset of {','.join(METHODS)}")
    p.add_argument("--render", metavar="FILE", help="print a saved result file as a Markdown table and exit")
    p.add_argument("--end-to-end", action="store_true",
                   help="on the OMPL.app problems also time each seed's `pathmod repair` in a process of its "
                        "own, load included (issue 19's wall-time target)")


def run(args) -> int:
    """Entry point for ``pathmod bench compare`` and ``python -m benchmarks.compare``."""
    if getattr(args, "render", None):
        return render(args.render)
    quick = getattr(args, "quick", False)
    seeds = 2 if quick else (args.seeds if getattr(args, "seeds", None) else 20)
    time_limit = getattr(args, "time_limit", None) or (2.0 if quick else 10.0)
    names = args.scenes.split(",") if getattr(args, "scenes", None) else default_scenes()
    methods = tuple(getattr(args, "methods", None).split(",")) if getattr(args, "methods", None) else METHODS
    try:
        import ompl  # noqa: F401
    except ImportError:
        print("ompl is not installed (pip install 'pathmod[bench]'): OMPL columns skipped", file=sys.stderr)
        methods = tuple(m for m in methods if not m.startswith("ompl"))
    results = []
    out = getattr(args, "json", None) or "bench-compare.json"
    for name in names:
        print(f"scene {name}: {seeds} seed(s)", flush=True)
        results.append(run_scene(name, seeds, time_limit, methods, log=lambda s: print(s, flush=True),
                                 end_to_end=getattr(args, "end_to_end", False)))
        _write(out, seeds, time_limit, methods, results)  # after every scene: a long run keeps what it has
    print()
    print(format_table(results))
    print()
    print("pathmod's validity checks per stage (medians over seeds):")
    print(stage_table(results))
    targets = target_table(results)
    if targets:
        print()
        print("issue 19's targets (medians; times on this machine, in this run):")
        print(targets)
    print("accepted: start to goal, no colliding node, no invalid edge, strict 4x re-check passed (our checker); "
          "time, checks: medians over all runs; length, smoothness, clearance: medians over accepted runs")
    print(f"wrote {out}")
    return 0


def _write(out, seeds, time_limit, methods, results) -> None:
    with open(out + ".tmp", "w") as f:
        json.dump({"benchmark": "compare", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                   "machine": f"{platform.platform()}, {os.cpu_count()} cores, {platform.processor() or ''}",
                   "seeds": seeds, "time_limit": time_limit, "methods": list(methods), "results": results}, f,
                  indent=1)
    os.replace(out + ".tmp", out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.compare", description=__doc__.split("\n")[0])
    add_args(ap)
    return run(ap.parse_args(argv))


def render(file: str) -> int:
    with open(file) as f:
        data = json.load(f)
    print(f"{data['date']}, {data['machine']}; {data['seeds']} seeds, RRTConnect limit {data['time_limit']} s")
    print()
    print(markdown_table(data["results"]))
    stages = stage_table(data["results"], markdown=True)
    if stages:
        print()
        print(stages)
    targets = target_table(data["results"], markdown=True)
    if targets:
        print()
        print(targets)
    return 0


if __name__ == "__main__":
    sys.exit(main())
