"""From an episode file to a path: ordered, de-duplicated, optionally resampled, with metadata.

Reading the file (not the recorder's memory) is deliberate: the stored path is exactly what was
made durable, whether the episode ended normally or was recovered after a crash.
"""

from __future__ import annotations

import numpy as np

from pathmod.path import Path, resample  # noqa: F401  (resample: one helper, in pathmod)
from pathmod.space import space_from_description

from . import episode_file as ef
from services.net import capture as messages


def load_episode(filename: str) -> dict:
    """Everything in an episode file: header, samples (sorted by seq, unique), events, gaps,
    recoveries, footer, and whether the tail was torn."""
    res = ef.read_records(filename)
    header, footer = None, None
    by_seq: dict[int, tuple] = {}
    events, gaps, recoveries = [], [], []
    bad = 0
    for kind, payload in res.records:
        if kind == ef.SAMPLE:
            try:
                m = messages.decode_sample(payload)
            except messages.ProtocolError:
                bad += 1  # cannot happen for files this recorder wrote; counted, never used
                continue
            by_seq.setdefault(m["seq"], (m["t_mono"], m["t_wall"], m["q"], m["buttons"], m.get("proxy")))
        elif kind == ef.HEADER:
            header = ef.unpack(payload)
        elif kind == ef.EVENT:
            events.append(ef.unpack(payload))
        elif kind == ef.GAP:
            gaps.append(ef.unpack(payload))
        elif kind == ef.RECOVERY:
            recoveries.append(ef.unpack(payload))
        elif kind == ef.FOOTER:
            footer = ef.unpack(payload)
    s1 = (footer or {}).get("s1")
    if isinstance(s1, int):  # a stop that came late (recorder.service.streams): what followed it is not the episode's
        by_seq = {s: v for s, v in by_seq.items() if s <= s1}
    seqs = np.array(sorted(by_seq), dtype=np.int64)
    dim = len(next(iter(by_seq.values()))[2]) if by_seq else 0
    states = np.array([by_seq[s][2] for s in seqs]).reshape(len(seqs), dim) if len(seqs) else np.zeros((0, 7))
    t_mono = np.array([by_seq[s][0] for s in seqs], dtype=np.int64)
    t_wall = np.array([by_seq[s][1] for s in seqs], dtype=np.int64)
    # the feedback's proxy stream, when every sample carries one (feedback is on or off per device)
    proxies = [by_seq[s][4] for s in seqs]
    proxy = np.array(proxies).reshape(len(seqs), dim) if len(seqs) and all(p is not None for p in proxies) else None
    return {"header": header, "footer": footer, "seqs": seqs, "states": states, "proxy": proxy, "t_mono": t_mono,
            "t_wall": t_wall, "events": events, "gaps": gaps, "recoveries": recoveries,
            "torn_bytes": res.torn_bytes, "problem": res.problem, "undecodable": bad}


def unfilled(gaps, seqs: np.ndarray) -> list[list[int]]:
    """The GAP records' ranges less the numbers the file holds: a sample declared lost can still
    come, late (recorder.service.streams), after its GAP record was written."""
    out = []
    for lo, hi in gaps:
        a = lo
        for s in seqs[np.searchsorted(seqs, lo):np.searchsorted(seqs, hi, side="right")].tolist():
            if s > a:
                out.append([a, s - 1])
            a = s + 1
        if a <= hi:
            out.append([a, hi])
    return out


def achieved_rate(t_mono: np.ndarray, seqs: np.ndarray | None = None) -> float:
    """Samples per second of device time, over consecutive sequence numbers only (so pauses and
    gaps do not count as slowness)."""
    if len(t_mono) < 2:
        return 0.0
    dt = np.diff(t_mono)
    if seqs is not None:
        dt = dt[np.diff(seqs) == 1]
    total = float(dt.sum())
    return len(dt) / (total / 1e9) if total > 0 else 0.0


def episode_path(ep: dict, spacing: float | None) -> tuple[Path, dict]:
    """The episode as a Path (resampled when ``spacing``) and its metadata."""
    header = ep["header"] or {}
    info = header.get("info") or {}
    space = space_from_description(info["space"])
    raw = ep["states"]
    states = resample(raw, space, spacing) if spacing else raw
    nominal = float(info.get("rate_hz") or 0.0)
    rate = achieved_rate(ep["t_mono"], ep["seqs"])
    footer = ep["footer"] or {}
    seqs = ep["seqs"]
    marks = [{"seq": e.get("seq"), "label": e.get("label", "")} for e in ep["events"] if e.get("event") == "mark"]
    gaps = unfilled([(g["from"], g["to"]) for g in ep["gaps"]], seqs)
    meta = {
        "episode": header.get("episode"), "scene": info.get("scene"), "device": info.get("device"),
        "device_kind": info.get("kind"), "operator": info.get("operator", ""),
        "rate_nominal_hz": nominal, "rate_achieved_hz": rate,
        "rate_ratio": rate / nominal if nominal else None,
        "samples": int(len(seqs)), "seq_first": int(seqs[0]) if len(seqs) else None,
        "seq_last": int(seqs[-1]) if len(seqs) else None,
        "gaps": gaps, "lost": int(sum(hi - lo + 1 for lo, hi in gaps)),
        "duplicates": footer.get("duplicates", 0), "out_of_order": footer.get("out_of_order", 0),
        "recovered": footer.get("recovered", 0),
        "interrupted": bool(ep["recoveries"]) or footer.get("status") == "interrupted",
        "recoveries": ep["recoveries"], "marks": marks,
        # why the device ended the episode short of its goal (its stop event's reason), or None
        "stop_reason": next((e["reason"] for e in ep["events"] if e.get("event") == "stop" and e.get("reason")), None),
        "resampled_spacing": spacing or None, "nodes": int(len(states)),
        "t_start_wall_ns": int(ep["t_wall"][0]) if len(seqs) else None,
        "duration_s": float((ep["t_mono"][-1] - ep["t_mono"][0]) / 1e9) if len(seqs) > 1 else 0.0,
    }
    return Path(states, space, meta), meta


def proxy_path(ep: dict, meta: dict) -> Path | None:
    """The episode's proxy stream (pathmod.feedback) as a Path, one node per sample; None when
    the device recorded without feedback. Not resampled: every proxy and every edge between two
    consecutive ones is valid by construction, and nodes interpolated across them would cut
    corners at the surfaces the proxy slid along."""
    if ep.get("proxy") is None:
        return None
    info = (ep["header"] or {}).get("info") or {}
    space = space_from_description(info["space"])
    return Path(ep["proxy"], space, {**meta, "kind": "proxy", "nodes": int(len(ep["proxy"])), "resampled_spacing": None})
