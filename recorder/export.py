"""Episode exports: MCAP (JSON channels, opens in Foxglove) and .npy.

MCAP topics, all JSON-encoded with JSON Schemas:

- ``/pathmod/<device>/pose``: ``foxglove.PoseInFrame`` (frame ``world``), one per sample, so
  Foxglove's 3D panel shows the agent moving;
- ``/pathmod/<device>/sample``: ``pathmod.Sample`` (seq, monotonic and wall ns, configuration,
  buttons), the exact recorded data;
- ``/pathmod/<device>/events``: ``pathmod.Event`` (start, stop, mark, ..., gaps, recoveries);
- ``/pathmod/<device>/path/{raw,proxy,repaired}``: ``foxglove.PosesInFrame``, each path in one
  message, so Foxglove's 3D panel draws it as one polyline: SE(3), the agent's poses; a jointed
  agent, the world poses of its end link (``pathmod.links``: MuJoCo forward kinematics of the
  scene the episode names; ``link`` picks another body; the channel's metadata says which),
  which ``/pathmod/<device>/pose`` then shows moving. A scene that does not load here leaves
  them out, said on stderr.

``mcap-ros2`` (recorder/export_ros2.py) writes ROS 2 messages instead, as ``ros2 bag`` reads them.

Log time is the sample's wall-clock time. ``.npy`` export is the N x D configurations in
sequence order (the same as a path file); ``<name>.timestamps.npy`` beside it holds
(seq, t_mono_ns, t_wall_ns) per row.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

from .finalize import load_episode, unfilled

POSE_SCHEMA = {"type": "object", "title": "foxglove.PoseInFrame", "properties": {
    "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
    "frame_id": {"type": "string"},
    "pose": {"type": "object", "properties": {
        "position": {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}},
        "orientation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}}}}}
POSES_SCHEMA = {"type": "object", "title": "foxglove.PosesInFrame", "properties": {
    "timestamp": POSE_SCHEMA["properties"]["timestamp"], "frame_id": {"type": "string"},
    "poses": {"type": "array", "items": POSE_SCHEMA["properties"]["pose"]}}}
SAMPLE_SCHEMA = {"type": "object", "title": "pathmod.Sample", "properties": {
    "seq": {"type": "integer"}, "t_mono_ns": {"type": "integer"}, "t_wall_ns": {"type": "integer"},
    "q": {"type": "array", "items": {"type": "number"}}, "buttons": {"type": "integer"}}}
EVENT_SCHEMA = {"type": "object", "title": "pathmod.Event", "properties": {
    "event": {"type": "string"}, "seq": {"type": "integer"}, "label": {"type": "string"}}}


def _pose(q) -> dict:
    return {"position": dict(zip("xyz", map(float, q[:3]))),
            "orientation": {"w": float(q[3]), "x": float(q[4]), "y": float(q[5]), "z": float(q[6])}}


def _repaired_states(d: str):
    """The episode's repaired path (the service's, else the live repair's), or None."""
    from pathmod.path import Path
    for name in ("repaired.msgpack", "live_repaired.msgpack"):
        f = os.path.join(d, name)
        if os.path.exists(f):
            with open(f, "rb") as fh:
                return Path.from_msgpack(fh.read()).states
    return None


def _link_poses(header: dict, tracks: list, link: str | None):
    """(link name, {kind: N x 7 poses}) of a jointed agent's ``link`` along each track, or
    (None, {}) with the reason on stderr when the episode's scene does not load here."""
    from pathmod.links import LinkError, end_link, link_poses
    from pathmod.scenes import load_scene
    ref = (header.get("info") or {}).get("scene")
    try:
        scene = load_scene(ref)
        name = link or end_link(scene)
        return name, {kind: link_poses(scene, states, name) for kind, states in tracks}
    except LinkError:
        raise
    except Exception as e:  # a scene of another machine, a robot package not installed here
        print(f"mcap export: no link poses (scene {ref!r} does not load here: {e})", file=sys.stderr)
        return None, {}


def export_mcap(episode_file: str, out: str, link: str | None = None) -> str:
    """The episode as MCAP (module docstring); ``link``: the body whose poses a jointed agent's
    path tracks show (default: the end of its chain)."""
    try:
        from mcap.writer import Writer
    except ImportError:
        raise RuntimeError("MCAP export needs the mcap package: pip install 'pathmod[mcap]'") from None
    ep = load_episode(episode_file)
    header = ep["header"] or {}
    dev = header.get("device", "device")
    space_kind = ((header.get("info") or {}).get("space") or {}).get("type")
    t0 = int(ep["t_wall"][0]) if len(ep["t_wall"]) else int(header.get("created_wall_ns", 0))
    tracks = [("raw", ep["states"])] + ([("proxy", ep["proxy"])] if ep.get("proxy") is not None else [])
    rep = _repaired_states(os.path.dirname(os.path.abspath(episode_file)))
    if rep is not None:
        tracks.append(("repaired", rep))
    if space_kind == "se3" and link is None:
        link_name, poses = None, dict(tracks)
    else:
        link_name, poses = _link_poses(header, tracks, link)
    with open(out + ".tmp", "wb") as f:
        w = Writer(f)
        w.start(profile="", library="pathmod-recorder")
        reg = lambda name, schema: w.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())  # noqa: E731
        ch_pose = w.register_channel(topic=f"/pathmod/{dev}/pose", message_encoding="json",
                                     schema_id=reg("foxglove.PoseInFrame", POSE_SCHEMA))
        ch_s = w.register_channel(topic=f"/pathmod/{dev}/sample", message_encoding="json",
                                  schema_id=reg("pathmod.Sample", SAMPLE_SCHEMA))
        ch_e = w.register_channel(topic=f"/pathmod/{dev}/events", message_encoding="json",
                                  schema_id=reg("pathmod.Event", EVENT_SCHEMA))
        raw_poses = poses.get("raw")
        for i, (seq, tm, tw, q) in enumerate(zip(ep["seqs"], ep["t_mono"], ep["t_wall"], ep["states"])):
            tw = int(tw)
            w.add_message(ch_s, log_time=tw, publish_time=tw, sequence=int(seq) & 0xFFFFFFFF, data=json.dumps(
                {"seq": int(seq), "t_mono_ns": int(tm), "t_wall_ns": tw, "q": [float(v) for v in q]}).encode())
            if raw_poses is not None:
                pose = {"timestamp": {"sec": tw // 10**9, "nsec": tw % 10**9}, "frame_id": "world",
                        "pose": _pose(raw_poses[i])}
                w.add_message(ch_pose, log_time=tw, publish_time=tw, sequence=int(seq) & 0xFFFFFFFF, data=json.dumps(pose).encode())
        if poses:  # each path as one polyline: foxglove.PosesInFrame, one message a track
            schema = reg("foxglove.PosesInFrame", POSES_SCHEMA)
            meta = {"link": link_name} if link_name else {}
            for kind, _ in tracks:
                ch = w.register_channel(topic=f"/pathmod/{dev}/path/{kind}", message_encoding="json",
                                        schema_id=schema, metadata=meta)
                w.add_message(ch, log_time=t0, publish_time=t0, data=json.dumps(
                    {"timestamp": {"sec": t0 // 10**9, "nsec": t0 % 10**9}, "frame_id": "world",
                     "poses": [_pose(q) for q in poses[kind]]}).encode())
        seq_time = dict(zip(map(int, ep["seqs"]), map(int, ep["t_wall"])))
        extra = [{"event": "gap", "seq": lo, "label": f"lost {lo}..{hi}"}
                 for lo, hi in unfilled([(g["from"], g["to"]) for g in ep["gaps"]], ep["seqs"])]
        extra += [{"event": "recovery", "seq": r.get("last_seq") or 0, "label": f"recovered after a crash, {r.get('dropped_bytes', 0)} torn bytes dropped"}
                  for r in ep["recoveries"]]
        for e in ep["events"] + extra:
            t = seq_time.get(int(e.get("seq") or 0), e.get("t_wall_ns", t0))
            w.add_message(ch_e, log_time=int(t), publish_time=int(t), data=json.dumps(
                {"event": e.get("event"), "seq": int(e.get("seq") or 0), "label": str(e.get("label", ""))}).encode())
        w.finish()
    os.replace(out + ".tmp", out)
    return out


def export_npy(episode_file: str, out: str) -> str:
    ep = load_episode(episode_file)
    np.save(out, ep["states"])
    base = out[:-4] if out.endswith(".npy") else out
    np.save(base + ".timestamps.npy", np.stack([ep["seqs"], ep["t_mono"], ep["t_wall"]], axis=1))
    return out if out.endswith(".npy") else out + ".npy"


def export_mcap_ros2(episode_file: str, out: str) -> str:
    from .export_ros2 import export_mcap_ros2 as ros2
    return ros2(episode_file, out)


EXPORTERS = {"mcap": export_mcap, "mcap-ros2": export_mcap_ros2, "npy": export_npy}


def export_episode(episode_file: str, out: str, fmt: str = "mcap", link: str | None = None) -> str:
    if fmt not in EXPORTERS:
        raise ValueError(f"unknown export format {fmt!r} ({', '.join(EXPORTERS)})")
    if link is not None:
        if fmt != "mcap":
            raise ValueError(f"--link is for --format mcap (its path tracks), not {fmt}")
        return export_mcap(episode_file, out, link=link)
    return EXPORTERS[fmt](episode_file, out)
