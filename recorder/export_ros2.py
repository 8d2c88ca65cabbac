"""MCAP with ROS 2 messages (CDR, ``ros2msg`` schemas, profile ``ros2``), as ``ros2 bag`` reads
it: an episode's raw, proxy and repaired motion, and its timed repair.

Topics (``<dev>``: the device id made a valid ROS name, ``[A-Za-z0-9_]``; frame ``world``):

- joint spaces: ``/pathmod/<dev>/{raw,proxy,repaired}/joint_states`` (``sensor_msgs/msg/JointState``,
  one per sample at its time: raw and proxy at the recorded wall-clock stamps, repaired at the
  timed repair's times, with its velocities), ``/pathmod/<dev>/repaired/joint_trajectory``
  (``trajectory_msgs/msg/JointTrajectory``: the whole timed repair, one message, positions,
  velocities, accelerations and ``time_from_start``);
- SE(3) agents: ``/pathmod/<dev>/{raw,proxy,repaired}/pose`` (``geometry_msgs/msg/PoseStamped``)
  and ``/pathmod/<dev>/repaired/multi_dof_joint_trajectory``
  (``trajectory_msgs/msg/MultiDOFJointTrajectory``: transforms, twists, accelerations).

The timed repair is the episode's ``timed_repaired.msgpack`` (made now, from the scene's limits,
when the recorder has not stored one).
"""

from __future__ import annotations

import os
import re

import numpy as np

from .finalize import load_episode

_SEP = "=" * 80 + "\n"
_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_VEC = "float64 x\nfloat64 y\nfloat64 z\n"
_QUAT = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"


def _msgdef(main: str, deps: dict) -> str:
    return main + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps.items())


JOINT_STATE = _msgdef("std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
                      {"std_msgs/Header": _HEADER, "builtin_interfaces/Time": _TIME})
JOINT_TRAJECTORY = _msgdef(
    "std_msgs/Header header\nstring[] joint_names\nJointTrajectoryPoint[] points\n",
    {"std_msgs/Header": _HEADER, "builtin_interfaces/Time": _TIME,
     "trajectory_msgs/JointTrajectoryPoint": "float64[] positions\nfloat64[] velocities\nfloat64[] accelerations\n"
                                             "float64[] effort\nbuiltin_interfaces/Duration time_from_start\n",
     "builtin_interfaces/Duration": _TIME})
POSE_STAMPED = _msgdef("std_msgs/Header header\nPose pose\n",
                       {"std_msgs/Header": _HEADER, "builtin_interfaces/Time": _TIME,
                        "geometry_msgs/Pose": "Point position\nQuaternion orientation\n",
                        "geometry_msgs/Point": _VEC, "geometry_msgs/Quaternion": _QUAT})
MULTI_DOF_TRAJECTORY = _msgdef(
    "std_msgs/Header header\nstring[] joint_names\nMultiDOFJointTrajectoryPoint[] points\n",
    {"std_msgs/Header": _HEADER, "builtin_interfaces/Time": _TIME,
     "trajectory_msgs/MultiDOFJointTrajectoryPoint": "geometry_msgs/Transform[] transforms\n"
                                                     "geometry_msgs/Twist[] velocities\ngeometry_msgs/Twist[] accelerations\n"
                                                     "builtin_interfaces/Duration time_from_start\n",
     "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation\n",
     "geometry_msgs/Vector3": _VEC, "geometry_msgs/Quaternion": _QUAT,
     "geometry_msgs/Twist": "Vector3 linear\nVector3 angular\n",
     "builtin_interfaces/Duration": _TIME})


def ros_name(s: str) -> str:
    """A valid ROS 2 topic name token: letters, digits and underscores, not starting with a digit."""
    out = re.sub(r"[^A-Za-z0-9_]", "_", s or "device")
    return out if not out[0].isdigit() else "d_" + out


def _stamp(ns: int) -> dict:
    return {"sec": int(ns // 10**9), "nanosec": int(ns % 10**9)}


def _pose(q) -> dict:
    return {"position": dict(zip("xyz", map(float, q[:3]))),
            "orientation": {"w": float(q[3]), "x": float(q[4]), "y": float(q[5]), "z": float(q[6])}}


def export_mcap_ros2(episode_file: str, out: str) -> str:
    try:
        from mcap_ros2.writer import Writer
    except ImportError:
        raise RuntimeError("MCAP ROS 2 export needs mcap-ros2-support: pip install 'pathmod[mcap]'") from None
    from pathmod.space import space_from_description
    from .timed import timed_repair
    d = os.path.dirname(os.path.abspath(episode_file))
    ep = load_episode(episode_file)
    header = ep["header"] or {}
    info = header.get("info") or {}
    space = space_from_description(info["space"])
    dev = ros_name(header.get("device", "device"))
    se3 = space.kind == "se3"
    names = list(space.names) if not se3 else ["agent"]
    traj = timed_repair(d, ep=ep)
    t_wall = ep["t_wall"].astype(np.int64)
    t0 = int(t_wall[0]) if len(t_wall) else int(header.get("created_wall_ns", 0))
    tmp = out + ".tmp"
    with open(tmp, "wb") as f:
        w = Writer(f)
        js = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE)
        ps = w.register_msgdef("geometry_msgs/msg/PoseStamped", POSE_STAMPED)

        def track(kind, times_ns, qs, qds=None):
            topic = f"/pathmod/{dev}/{kind}/" + ("pose" if se3 else "joint_states")
            for k, (tn, q) in enumerate(zip(times_ns, qs)):
                tn = int(tn)
                hdr = {"stamp": _stamp(tn), "frame_id": "world"}
                if se3:
                    w.write_message(topic, ps, {"header": hdr, "pose": _pose(q)}, tn, tn, k)
                else:
                    w.write_message(topic, js, {"header": hdr, "name": names, "position": [float(v) for v in q],
                                                "velocity": [] if qds is None else [float(v) for v in qds[k]],
                                                "effort": []}, tn, tn, k)

        track("raw", t_wall, ep["states"])
        if ep.get("proxy") is not None:
            track("proxy", t_wall, ep["proxy"])
        if traj is not None:
            tn = t0 + np.round((traj.t - traj.t[0]) * 1e9).astype(np.int64)
            track("repaired", tn, traj.q, None if se3 else traj.qd)
            hdr = {"stamp": _stamp(t0), "frame_id": "world"}
            dur = [{"sec": int(x // 1), "nanosec": int(round((x % 1) * 1e9)) % 10**9} for x in (traj.t - traj.t[0])]
            if se3:
                mt = w.register_msgdef("trajectory_msgs/msg/MultiDOFJointTrajectory", MULTI_DOF_TRAJECTORY)
                vec = lambda v: dict(zip("xyz", map(float, v)))  # noqa: E731
                pts = [{"transforms": [{"translation": vec(q[:3]), "rotation": _pose(q)["orientation"]}],
                        "velocities": [{"linear": vec(v[:3]), "angular": vec(v[3:])}],
                        "accelerations": [{"linear": vec(a[:3]), "angular": vec(a[3:])}], "time_from_start": ts}
                       for q, v, a, ts in zip(traj.q, traj.qd, traj.qdd, dur)]
                w.write_message(f"/pathmod/{dev}/repaired/multi_dof_joint_trajectory", mt,
                                {"header": hdr, "joint_names": names, "points": pts}, t0, t0, 0)
            else:
                jt = w.register_msgdef("trajectory_msgs/msg/JointTrajectory", JOINT_TRAJECTORY)
                pts = [{"positions": q.tolist(), "velocities": v.tolist(), "accelerations": a.tolist(), "effort": [],
                        "time_from_start": ts} for q, v, a, ts in zip(traj.q, traj.qd, traj.qdd, dur)]
                w.write_message(f"/pathmod/{dev}/repaired/joint_trajectory", jt,
                                {"header": hdr, "joint_names": names, "points": pts}, t0, t0, 0)
        w.finish()
    os.replace(tmp, out)
    return out
