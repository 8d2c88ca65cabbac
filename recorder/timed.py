"""An episode's timed repair: its repaired path as a trajectory (pathmod.trajectory) that keeps the
operator's timing where the repaired path follows the recording.

The recording's times are the device's monotonic stamps in ``episode.rec`` (seconds from the
first sample); the stream the repair was made from (``repair_source`` in the summary: the proxy
or the raw one) is the recording whose timing is kept. The repaired path is the repair service's
``repaired.msgpack`` when it answered, else the live repair's ``live_repaired.msgpack``. The
result is stored beside them as ``timed_repaired.msgpack`` and ``.npz`` (docs/path-format.md).
"""

from __future__ import annotations

import os

import numpy as np

from pathmod import trajectory as tj
from pathmod.path import Path

from .finalize import load_episode

TIMED = "timed_repaired.msgpack"
REPAIRED = ("repaired.msgpack", "live_repaired.msgpack")


def repaired_file(d: str) -> str | None:
    for name in REPAIRED:
        if os.path.exists(os.path.join(d, name)):
            return name
    return None


def recording(d: str, ep: dict | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """(times in seconds from the first sample, the repaired stream's states, the episode)."""
    ep = ep or load_episode(os.path.join(d, "episode.rec"))
    from .episode_file import read_summary
    summ = read_summary(d) or {}
    states = ep["proxy"] if (summ.get("repair_source") == "proxy.msgpack" and ep.get("proxy") is not None) else ep["states"]
    t = (ep["t_mono"] - ep["t_mono"][0]) / 1e9 if len(ep["t_mono"]) else np.zeros(0)
    keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
    return t[keep], states[keep], ep


def timed_repair(d: str, scene=None, limits: tj.Limits | None = None, store: bool = True,
                 ep: dict | None = None) -> tj.Trajectory | None:
    """The episode's timed repair: read from ``timed_repaired.msgpack`` when it is there (and
    ``limits`` is None), else made (and, with ``store``, written); None without a repaired path."""
    out = os.path.join(d, TIMED)
    rep = repaired_file(d)
    if rep is None:
        return None
    with open(os.path.join(d, rep), "rb") as f:
        path = Path.from_msgpack(f.read())
    if limits is None and os.path.exists(out):
        tr = tj.load_trajectory(out, path.space)
        if tr.metadata.get("repaired") == rep:
            return tr
    t, states, ep = recording(d, ep)
    if scene is None:
        from pathmod.scenes import load_scene
        scene = load_scene(path.metadata.get("scene") or ((ep["header"] or {}).get("info") or {}).get("scene"))
    limits = limits or tj.limits_for(scene)
    checker = scene.covering(np.concatenate([path.states, states])).checker()
    rate = float(((ep["header"] or {}).get("info") or {}).get("rate_hz") or 0.0)
    settings = tj.RetimeSettings(dt=1.0 / rate if rate > 0 else None)  # the device's own rate
    tr = tj.retime(path.space, path.states, limits, operator=(t, states) if len(t) > 1 else None, checker=checker,
                   settings=settings)
    tr.metadata.update({"repaired": rep, "episode": path.metadata.get("episode"), "scene": scene.name,
                        "t_start_wall_ns": int(ep["t_wall"][0]) if len(ep["t_wall"]) else None})
    if store:
        tr.save(out)
        tr.save(out[:-len(".msgpack")] + ".npz")
    return tr


def summary_fields(tr: tj.Trajectory) -> dict:
    """What the episode's summary says of its timed repair."""
    m = tr.metadata
    return {"timed_repaired": TIMED, "timed_error": None, "timed": {
        "from": m["repaired"], "duration_s": m["duration"], "operator_duration_s": m.get("operator_duration"),
        "within_limits": m["within_limits"], "valid": m.get("valid"), "limits": m["limits"],
        "operator_s": sum(s["kept_s"] for s in tr.stretches if s["kind"] == "operator"),
        "stretches": len(tr.stretches)}}


def main(argv=None) -> int:
    """``python -m recorder.timed EPISODE_DIR SCENE``: the recorder's child process (its GIL
    and CPU are its own, so the recorder's writer never waits on a retiming): stores the timed
    repair and prints the summary's fields as one JSON line."""
    import json
    import sys
    argv = sys.argv[1:] if argv is None else argv
    d, scene_ref = argv[0], argv[1]
    try:
        from pathmod.scenes import load_scene
        tr = timed_repair(d, scene=load_scene(scene_ref))
        out = summary_fields(tr) if tr is not None else {"timed_error": "no repaired path"}
    except Exception as e:  # reported in the summary, never fatal
        out = {"timed_error": f"{type(e).__name__}: {e}"}
    print(json.dumps(out, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
