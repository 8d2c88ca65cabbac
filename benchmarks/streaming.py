"""``pathmod bench streaming``: how soon after stop the repaired path is ready, against batch repair.

Per scene, ``--episodes`` (5) episodes of ``--seconds`` (60) at 1 kHz are recorded by a recorder
running as its own process (``pathmod serve recorder``, live repair on, ``--repair-source``
proxy by default): the scripted operator with collision feedback on walls, hook_rigid, the
jointed arm arm_shelf and the two-arm rig two_jacos (two dm_control Jacos, one 12-D space,
benchmarks.support.cells; its episodes last at most ``TWO_ARM_SECONDS``, 6 s: its route through
the arms' contact is 13 rad) (seeds 1..N). Each operator is its own ``pathmod teleop`` process, paced
as that command paces it by default (realtime: SCHED_FIFO where permitted, the collector off),
except that it sleeps to each tick without spinning the last 200 us and is not pinned, as three
share 2 CPUs (benchmarks.support.operators: the spins starved the live worker),
publishing over loopback zenoh, as a real session runs; the three scenes' operators record at
the same time, so the recorder's live worker takes 3 kHz. (Stepped in one loop of this process,
three operators with feedback kept no 1 kHz: 60 s recorded in 81-102 s.) Each operator's loop
numbers are printed beside the recording: its wall time, achieved rate and late ticks (started
over one period behind), and the samples the recorder lost.
Per episode: ``repair_ready_ms`` (from the device's stop sample to the live-repaired path
written and published, from ``summary.json``) and the live repair's own ``finish`` time; then, in
this process, the batch repair (``pathmod.repair.repair``, default settings, ``query="path"``) of
the same recording as the recorder publishes it for repair (``summary["repair_source"]``: the
proxy stream, one node per sample, or the raw one resampled at the scene's resolution) and the
length ratio. Both paths are re-checked here with the strict path evaluator. Then, offline, OMPL.app's
Easy problem (``easy_rows``: no operator drives it; its noisy paths fed as the worker is fed).
Targets (issue
#10): repair_ready_ms p50 <= 50 and max <= 100 on walls and hook_rigid; strict-valid; length <=
1.1x batch.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from services.net.procs import child_env, free_port, wait_until

from recorder.service.live import PHASES

from benchmarks.support import common_args
from benchmarks.support.summaries import episode_summary

SCENES = ("walls", "hook_rigid", "arm_shelf", "two_jacos")
TARGET_P50_MS, TARGET_MAX_MS = 50.0, 100.0
#: the two-arm rig's episodes (benchmarks.support.cells.two_jacos: start, the arms' contact, goal;
#: 13 rad over 12 joints): 6 s is about 0.6 rad/s a joint, the Jaco's joint speed limit
TWO_ARM_SECONDS = 6.0


def _scene_ref(name: str, scene_dir: str | None) -> str:
    """What an operator and this process load ``name`` by: the two-arm rig's file reference."""
    if name == "two_jacos":
        from benchmarks.support.cells import two_jacos
        return two_jacos(scene_dir)
    return name


def _strict(scene, path) -> bool:
    from pathmod.modifier import Context
    from pathmod.standard_parts import strict_path
    if len(path) == 0:
        return False
    ctx = Context(scene.checker(), np.random.default_rng(0), path.states[0], path.states[-1])
    return strict_path(path, ctx).accepted


@contextlib.contextmanager
def recorder_bus(store: str, source: str = "proxy", scene_dir: str | None = None):
    """A zenoh router in this process on a free loopback port (yielded) and a recorder on it as
    its own process (``pathmod serve recorder --store STORE``, live repair on, ``--repair-source
    SOURCE``), up once its liveliness token is seen; the recorder is stopped on leaving."""
    import zenoh
    from services.net.zenoh_config import loopback_config
    from recorder.client import wait_for_recorder
    port = free_port()
    rec = subprocess.Popen([sys.executable, "-m", "pathmod.cli", "serve", "recorder", "--store", store,
                            "--repair-source", source, "-m", "peer", "-e", f"tcp/127.0.0.1:{port}",
                            "--no-multicast-scouting", *(["--scene-dir", scene_dir] if scene_dir else [])],
                           stdout=subprocess.DEVNULL, env=child_env())
    try:
        with zenoh.open(loopback_config(port, listen=True, mode="router")) as session:
            if not wait_for_recorder(session, "pathmod", "main", 60):
                raise RuntimeError("the recorder did not come up")
            yield port
    finally:
        rec.terminate()
        rec.wait(10)


def record(port, store, scenes, seeds, seconds, log, refs=None, two_arm_seconds=TWO_ARM_SECONDS):
    """Record one episode per scene at once for each seed, each scene's scripted operator a
    ``pathmod teleop`` process of its own (benchmarks.support.operators); per scene, the summaries,
    each with the operator's loop numbers under ``"operator"``."""
    from benchmarks.support.operators import OperatorRun, run_operators
    out = {s: [] for s in scenes}
    for seed in seeds:
        # paced as teleop paces by default, but sleeping to each tick instead of spinning the
        # last 200 us (OperatorRun.spin_us: three spins here starved the live worker)
        refs = refs or {}
        runs = [OperatorRun(refs.get(name, name), f"bench-{name.replace('_', '-')}-{seed}",
                            options=(("seed", seed), ("duration", min(seconds, two_arm_seconds) if name == "two_jacos"
                                                      else seconds)), spin_us=0) for name in scenes]
        t0 = time.monotonic()
        ops = run_operators(runs, port, store + "-operators", timeout=3 * seconds + 120)
        for name, run, op in zip(scenes, runs, ops):
            summ = wait_until(lambda: _summary(store, run.device_id), 120, 0.05)
            if summ is None:
                raise RuntimeError(f"no live repair result for {run.device_id}")
            out[name].append({**summ, "operator": op})
        log(f"  seed {seed} ({time.monotonic() - t0:.0f} s with the processes' start): " + "; ".join(
            f"{n} {op['samples']} samples in {op['seconds']:.1f} s ({op['rate_hz']:.1f} Hz, {op['late_ticks']} late "
            f"ticks, {out[n][-1].get('lost', 0)} lost), ready {out[n][-1].get('repair_ready_ms', float('nan')):.0f} ms"
            for n, op in zip(scenes, ops)))
    return out


def _summary(store, device):
    return episode_summary(store, device, lambda s: s.get("device") == device and s.get("recorded") and (
        "repair_ready_ms" in s or "error" in (s.get("live_repair") or {})))


def _batch(name, summ, seed, ref=None):
    from pathmod.path import Path
    from pathmod.repair import make_settings, repair
    from pathmod.scenes import load_scene
    scene = load_scene(ref or name)
    with open(os.path.join(summ["dir"], summ.get("repair_source") or "recorded.msgpack"), "rb") as f:
        rec = Path.from_msgpack(f.read())  # the stream the recorder publishes for repair
    with open(os.path.join(summ["dir"], "live_repaired.msgpack"), "rb") as f:
        live = Path.from_msgpack(f.read())
    t0 = time.perf_counter()
    b = repair(scene, Path(rec.states, scene.space), make_settings(seed=seed), query="path")
    t = time.perf_counter() - t0
    return {"batch_s": t, "batch_ok": _strict(scene, b.path) and b.accepted, "live_ok": _strict(scene, live),
            "ratio": live.length() / b.path.length() if b.accepted and b.path.length() > 0 else None,
            "batch_nodes_in": len(rec), "live_nodes": len(live), "samples": summ.get("samples")}


def _ompl_easy():
    """OMPL.app's Easy.cfg in ../shared beside the checkout (or beside the worktrees' parent), or None."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for up in (os.path.dirname(root), os.path.dirname(os.path.dirname(root))):
        f = os.path.join(up, "shared", "scenes", "ompl_app", "Easy.cfg")
        if os.path.isfile(f):
            return f
    return None


#: noisy paths (seeds 0..N-1) of the offline Easy row at least: its lengths vary from seed to seed
#: (batch's alone 200-350), so five told little
EASY_SEEDS = 10


def easy_rows(episodes: int) -> dict | None:
    """OMPL.app Easy (SE(3) meshes, FCL), offline: no operator can drive it, so each seed's noisy
    path (``pathmod.scenes.ompl_app.noisy_path``, its large turns of the body while it drifts),
    densified to 3000 nodes, is fed to a ``StreamingRepairer`` in 64-node batches as the worker
    is fed; ``finish`` timed; batch repair of the same nodes with the same seed."""
    cfg = _ompl_easy()
    if cfg is None:
        return None
    from pathmod.path import Path, arc_lengths, resample
    from pathmod.repair import make_settings, repair
    from pathmod.scenes import load_scene
    from pathmod.scenes.ompl_app import noisy_path
    from pathmod.streaming import StreamingSettings, stream_repair
    scene = load_scene(cfg)
    eps = []
    for seed in range(episodes):
        q = noisy_path(scene, seed).states
        q = resample(q, scene.space, arc_lengths(q, scene.space)[-1] / 2999)
        t0 = time.perf_counter()
        b = repair(scene, Path(q, scene.space), make_settings(seed=seed), query="path")
        tb = time.perf_counter() - t0
        r = stream_repair(scene, q, StreamingSettings(seed=seed), batch=64)
        eps.append({"finish_ms": 1e3 * r.finish_seconds, "stream_s": r.stream_seconds, "batch_s": tb,
                    "live_ok": r.accepted and _strict(scene, r.path), "batch_ok": b.accepted and _strict(scene, b.path),
                    "ratio": r.path.length() / b.path.length() if b.accepted else None})
    ratios = [e["ratio"] for e in eps if e["ratio"] is not None]
    return {"episodes": episodes, "finish_p50_ms": float(np.median([e["finish_ms"] for e in eps])),
            "finish_max_ms": float(max(e["finish_ms"] for e in eps)),
            "stream_p50_s": float(np.median([e["stream_s"] for e in eps])),
            "batch_p50_s": float(np.median([e["batch_s"] for e in eps])),
            "live_strict_valid": sum(e["live_ok"] for e in eps), "batch_strict_valid": sum(e["batch_ok"] for e in eps),
            "ratio_p50": float(np.median(ratios)) if ratios else None, "ratio_max": max(ratios) if ratios else None,
            "episodes_detail": eps}


def add_args(p) -> None:
    common_args(p, scenes=",".join(SCENES), seconds="each episode's length (default 60)")
    p.add_argument("--episodes", type=int, help="episodes per scene (default 5; --quick 1)")
    p.add_argument("--repair-source", choices=("proxy", "raw"),
                   help="the stream the recorder repairs (default: proxy, the recorder's own)")


def run(args) -> int:
    seconds = args.seconds or 60.0
    source = getattr(args, "repair_source", None) or "proxy"
    episodes = getattr(args, "episodes", None) or (1 if args.quick else 5)
    scenes = [s for s in (args.scenes.split(",") if args.scenes else SCENES) if s]
    store = tempfile.mkdtemp(prefix="pathmod-bench-streaming-")
    scene_dir = os.path.join(store + "-scenes")
    refs = {n: _scene_ref(n, scene_dir) for n in scenes}
    load0 = os.getloadavg()
    log = lambda m: print(m, flush=True)  # noqa: E731
    try:
        with recorder_bus(store, source, scene_dir if os.path.isdir(scene_dir) else None) as port:
            log(f"streaming repair: {episodes} episode(s) x {seconds:g} s at 1 kHz per scene ({', '.join(scenes)}), "
                f"one operator per scene at once, each its own `pathmod teleop` process (realtime pacing, no spin, feedback "
                f"on), the {source} stream repaired; recorder and its live worker in their own processes")
            record(port, store, scenes, [900], 1.0, lambda m: None, refs)  # warm-up: the worker loads the scenes
            got = record(port, store, scenes, range(1, episodes + 1), seconds, log, refs)
    finally:
        shutil.rmtree(store + "-operators", ignore_errors=True)
    rows, table = {}, []
    for name in scenes:
        eps = got[name]
        batch = [_batch(name, s, seed, refs[name]) for seed, s in enumerate(eps, 1)]
        ready = np.array([s.get("repair_ready_ms", np.nan) for s in eps], float)
        fin = np.array([(s.get("live_repair") or {}).get("finish_ms", np.nan) for s in eps], float)
        ratios = np.array([b["ratio"] if b["ratio"] is not None else np.nan for b in batch], float)
        row = {"episodes": len(eps), "device": sorted({str(s.get("device_kind")) for s in eps}), "ready_p50_ms": float(np.nanmedian(ready)), "ready_max_ms": float(np.nanmax(ready)),
               "finish_p50_ms": float(np.nanmedian(fin)), "batch_p50_s": float(np.median([b["batch_s"] for b in batch])),
               "batch_max_s": float(max(b["batch_s"] for b in batch)),
               "live_strict_valid": sum(b["live_ok"] for b in batch), "batch_strict_valid": sum(b["batch_ok"] for b in batch),
               "ratio_p50": float(np.nanmedian(ratios)) if np.isfinite(ratios).any() else None,
               "ratio_max": float(np.nanmax(ratios)) if np.isfinite(ratios).any() else None,
               "samples": [s.get("samples") for s in eps], "episodes_detail": [{**b, "repair_ready_ms": r}
                                                                             for b, r in zip(batch, ready.tolist())]}
        ops = [s["operator"] for s in eps]
        row["operators"] = [{"samples": o["samples"], "recorded_s": o["samples"] / o["nominal_hz"], "loop_s": o["seconds"],
                             "rate_hz": o["rate_hz"], "late_ticks": o["late_ticks"], "ticks": o["ticks"],
                             "process_s": o["process_s"], "stored": s.get("samples"), "lost": s.get("lost"),
                             "realtime": o.get("realtime")} for o, s in zip(ops, eps)]
        phases = [(s.get("live_repair") or {}).get("phases_ms") or {} for s in eps]
        row["phases_p50_ms"] = {k: float(np.median([p[k] for p in phases if k in p])) for k in PHASES
                                if any(k in p for p in phases)}
        row["phases_max_ms"] = {k: float(max(p[k] for p in phases if k in p)) for k in row["phases_p50_ms"]}
        rows[name] = row
        target = "" if name in ("arm_shelf", "two_jacos") else ("  ok" if row["ready_p50_ms"] <= TARGET_P50_MS and
                                                 row["ready_max_ms"] <= TARGET_MAX_MS else "  MISSES")
        fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        table.append(f"{name:11s} {row['ready_p50_ms']:8.1f} {row['ready_max_ms']:8.1f} {row['finish_p50_ms']:9.1f} "
                     f"{row['batch_p50_s']:9.2f} {row['batch_max_s']:9.2f} {row['live_strict_valid']}/{len(eps)}"
                     f"{'':5s}{row['batch_strict_valid']}/{len(eps)}{'':5s}{fmt(row['ratio_p50']):>6s} "
                     f"{fmt(row['ratio_max']):>6s}{target}")
    print()
    print("scene       ready_ms ready_ms finish_ms  batch_s   batch_s  strict-valid     length live/batch")
    print("                 p50      max       p50      p50       max  live   batch        p50    max")
    print("\n".join(table))
    print(f"targets: repair_ready_ms p50 <= {TARGET_P50_MS:g}, max <= {TARGET_MAX_MS:g} (walls, hook_rigid); "
          "strict-valid; length <= 1.1x batch. batch = pathmod.repair, in this process, on the stream the recorder "
          "publishes for repair (summary repair_source).")
    print("devices: " + ", ".join(f"{n} {'/'.join(rows[n]['device'])}" for n in scenes))
    print()
    print("the operators, each a `pathmod teleop` process (per episode: samples at 1 kHz, the device loop's wall time, "
          "ticks started over 1 ms late):")
    print("scene       recorded_s  loop_s p50   max  rate_hz min  late ticks p50   max  of ticks  lost")
    for name in scenes:
        o = rows[name]["operators"]
        late = [x["late_ticks"] for x in o]
        print(f"{name:11s} {np.median([x['recorded_s'] for x in o]):10.1f} {np.median([x['loop_s'] for x in o]):11.1f} "
              f"{max(x['loop_s'] for x in o):5.1f} {min(x['rate_hz'] for x in o):12.1f} {np.median(late):14.0f} "
              f"{max(late):5d} {sum(x['ticks'] for x in o):9d} {sum(x['lost'] or 0 for x in o):5d}")
    print(f"paced as: {rows[scenes[0]]['operators'][0]['realtime'] or 'plain sleeps'}; load average "
          f"{load0[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end ({os.cpu_count()} CPUs)")
    print()
    print("where repair_ready_ms goes, p50 (max) per phase, ms (recorder/service/live.py PHASES):")
    print("scene       " + " ".join(f"{k:>13s}" for k in PHASES))
    for name in scenes:
        p50, mx = rows[name]["phases_p50_ms"], rows[name]["phases_max_ms"]
        print(f"{name:11s} " + " ".join(f"{p50[k]:6.1f} ({mx[k]:4.0f})" if k in p50 else f"{'-':>13s}" for k in PHASES))
    easy = easy_rows(max(episodes, EASY_SEEDS))
    if easy is not None:
        fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        print()
        print(f"OMPL.app Easy, offline ({easy['episodes']} noisy paths, 3000 nodes, fed in 64-node batches): finish "
              f"p50 {easy['finish_p50_ms']:.1f} ms, max {easy['finish_max_ms']:.1f} ms (while streaming "
              f"{easy['stream_p50_s']:.2f} s p50); batch {easy['batch_p50_s']:.2f} s p50; strict-valid "
              f"{easy['live_strict_valid']}/{easy['episodes']} live, {easy['batch_strict_valid']}/{easy['episodes']} "
              f"batch; length live/batch p50 {fmt(easy['ratio_p50'])}, max {fmt(easy['ratio_max'])}")
    out = args.json or os.path.join("benchmarks", "results", "streaming.json")
    if os.path.isdir(os.path.dirname(out) or "."):
        with open(out, "w") as f:
            json.dump({"seconds": seconds, "episodes": episodes, "repair_source": source, "scenes": rows,
                       "ompl_easy_offline": easy, "cpus": os.cpu_count(), "load_average_start": load0, "load_average": os.getloadavg()}, f, indent=1)
        print(f"numbers in {out}")
    shutil.rmtree(store, ignore_errors=True)
    shutil.rmtree(scene_dir, ignore_errors=True)
    return 0
