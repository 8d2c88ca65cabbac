"""Recorded scripted episodes (a real recorder and repair service on loopback zenoh): the timed
repair stored beside repaired.msgpack, checked independently; the exports read back by their
ecosystems' readers: MCAP's ROS 2 decoder (every message), the LeRobot v3 layout (a faithful
check with pyarrow of what LeRobot's loader reads), Foxglove's PosesInFrame."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from _recorder_net import recorder_net
from conftest import run_cli
from pathmod import trajectory as tj
from pathmod.scenes import load_scene
from recorder.devices import make_device
from recorder.finalize import load_episode
from recorder.teleop import teleop
from services.net.procs import wait_until
from test_trajectory import check_independently


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """A walls (SE(3)), an arm_shelf and a Jaco (dm_control's arm: joints) scripted episode,
    recorded and repaired."""
    store = str(tmp_path_factory.mktemp("store"))
    out = {}
    with recorder_net(store, repair_service=True, recovery_delay=0.01) as net:
        for name, dev in (("walls", "timed-walls"), ("arm_shelf", "timed.arm-1"), ("jaco_shelf", "timed-jaco")):
            # all with collision feedback; the Jaco is held at the shelf and gives up (its episode
            # never ended before: the operator stopped only at the goal)
            teleop(net["dev"], make_device("scripted", load_scene(name), seed=1, duration=3.0), dev, linger=0.3)

            def done(dev=dev):
                eps = [e for e in net["rec"].done.values() if e.get("device") == dev]
                return eps if eps and all(e.get("timed_repaired") and e.get("repaired") for e in eps) else None
            (ep,) = wait_until(done, 60) or pytest.fail(f"{dev}: no timed repair stored")
            out[name] = os.path.join(store, ep["episode"])
    return out


@pytest.mark.parametrize("name", ["walls", "arm_shelf"])
def test_recorder_stores_the_timed_repair(episodes, name):
    d = episodes[name]
    scene = load_scene(name)
    with open(os.path.join(d, "summary.json")) as f:
        summ = json.load(f)
    assert summ["timed_repaired"] == "timed_repaired.msgpack" and summ["timed"]["from"] == "repaired.msgpack"
    tr = tj.load_trajectory(os.path.join(d, "timed_repaired.msgpack"), scene.space)
    npz = tj.load_trajectory(os.path.join(d, "timed_repaired.npz"), scene.space)
    assert np.array_equal(tr.q, npz.q) and np.array_equal(tr.t, npz.t)
    assert tr.metadata["within_limits"] and tr.metadata["valid"]
    lim = tj.Limits(**{k: tuple(v) for k, v in tr.metadata["limits"].items() if k != "source"})
    check_independently(tr, lim, scene.checker())
    # the repaired path's own ends; the operator's clock where it follows (times within a sample)
    from pathmod.path import load_path
    rep = load_path(os.path.join(d, "repaired.msgpack"), scene.space).states
    assert np.allclose(tr.q[0], rep[0], atol=1e-9) and np.allclose(tr.q[-1], rep[-1], atol=1e-6)
    for s in tr.stretches:
        if s["kind"] == "operator" and s["kept_s"] >= s["operator_t"][1] - s["operator_t"][0] - 1e-9:
            assert abs((s["t"][1] - s["t"][0]) - (s["operator_t"][1] - s["operator_t"][0])) <= 1e-3
    # the recording's clock: the episode's own device stamps
    ep = load_episode(os.path.join(d, "episode.rec"))
    assert tr.metadata["operator_duration"] == pytest.approx((ep["t_mono"][-1] - ep["t_mono"][0]) / 1e9)


@pytest.mark.parametrize("name", ["walls", "arm_shelf"])
def test_mcap_ros2_export_reads_back_with_the_ros2_decoder(episodes, name, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    d = episodes[name]
    out = tmp_path / "ep.mcap"
    r = run_cli("recorder", "export", d, "--format", "mcap-ros2", "-o", out)
    assert r.returncode == 0, r.stderr
    scene = load_scene(name)
    ep = load_episode(os.path.join(d, "episode.rec"))
    tr = tj.load_trajectory(os.path.join(d, "timed_repaired.msgpack"), scene.space)
    topics: dict = {}
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        n_raw = sum(st.message_count for st in [reader.get_summary().statistics]) if reader.get_summary() else None
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            topics.setdefault(channel.topic, []).append((schema.name, message.log_time, decoded))
    total = sum(len(v) for v in topics.values())
    assert n_raw == total  # every message in the file decoded
    dev = "timed_walls" if name == "walls" else "timed_arm_1"
    kinds = ("raw", "proxy", "repaired")
    if name == "walls":
        for k in kinds:
            (typ,) = {m[0] for m in topics[f"/pathmod/{dev}/{k}/pose"]}
            assert typ == "geometry_msgs/msg/PoseStamped"
        raw = topics[f"/pathmod/{dev}/raw/pose"]
        assert len(raw) == len(ep["states"])
        p = raw[10][2].pose
        assert np.allclose([p.position.x, p.position.y, p.position.z, p.orientation.w, p.orientation.x],
                           ep["states"][10][:5])
        (mdt,) = topics[f"/pathmod/{dev}/repaired/multi_dof_joint_trajectory"]
        pts = mdt[2].points
        assert len(pts) == len(tr.t) and pts[-1].velocities[0].linear.x == pytest.approx(tr.qd[-1, 0])
    else:
        names = list(scene.space.names)
        for k in kinds:
            msgs = topics[f"/pathmod/{dev}/{k}/joint_states"]
            assert {m[0] for m in msgs} == {"sensor_msgs/msg/JointState"} and list(msgs[0][2].name) == names
        raw = topics[f"/pathmod/{dev}/raw/joint_states"]
        assert len(raw) == len(ep["states"]) and np.allclose(raw[5][2].position, ep["states"][5])
        assert [m[1] for m in raw] == [int(x) for x in ep["t_wall"]]  # at their recorded times
        rep = topics[f"/pathmod/{dev}/repaired/joint_states"]
        assert len(rep) == len(tr.t) and np.allclose(rep[-1][2].velocity, tr.qd[-1])
        dt_ns = np.diff([m[1] for m in rep])
        assert np.all(np.abs(dt_ns - np.diff(tr.t) * 1e9) <= 1)  # at the timed repair's times
        (jt,) = topics[f"/pathmod/{dev}/repaired/joint_trajectory"]
        assert jt[0] == "trajectory_msgs/msg/JointTrajectory" and list(jt[2].joint_names) == names
        pts = jt[2].points
        assert len(pts) == len(tr.t)
        last = pts[-1].time_from_start
        assert last.sec + last.nanosec * 1e-9 == pytest.approx(tr.t[-1] - tr.t[0], abs=1e-9)
        assert np.allclose(pts[100].accelerations, tr.qdd[100]) and np.allclose(pts[100].positions, tr.q[100])


def check_lerobot_v3(root: str) -> dict:
    """The published LeRobot v3.0 layout (lerobot/datasets/utils.py: INFO_PATH, DEFAULT_DATA_PATH,
    DEFAULT_EPISODES_PATH, DEFAULT_TASKS_PATH, DEFAULT_FEATURES; lerobot_dataset.py's loader and
    its timestamp check), read with pyarrow alone: returns info."""
    import pyarrow.parquet as pq
    with open(os.path.join(root, "meta/info.json")) as f:
        info = json.load(f)
    assert info["codebase_version"] == "v3.0"
    for k in ("robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size", "data_files_size_in_mb",
              "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features"):
        assert k in info, k
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    feats = info["features"]
    for k, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                     ("index", "int64"), ("task_index", "int64")):
        assert feats[k]["dtype"] == dtype and tuple(feats[k]["shape"]) == (1,)
    assert "observation.state" in feats and "action" in feats
    with open(os.path.join(root, "meta/stats.json")) as f:
        stats = json.load(f)
    tt = pq.read_table(os.path.join(root, "meta/tasks.parquet"))
    # LeRobot reads it with pandas.read_parquet: a frame indexed by the task string
    assert json.loads(tt.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    tasks = dict(zip(tt.column("task").to_pylist(), tt.column("task_index").to_pylist()))
    assert sorted(tasks.values()) == list(range(info["total_tasks"]))
    eps = pq.read_table(os.path.join(root, "meta/episodes/chunk-000/file-000.parquet")).to_pylist()
    assert len(eps) == info["total_episodes"] and info["splits"]["train"] == f"0:{len(eps)}"
    total = 0
    for e in eps:
        for k in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                  "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"):
            assert k in e, k
        data = pq.read_table(os.path.join(root, info["data_path"].format(
            chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])))
        assert set(feats) == set(data.column_names)
        rows = data.slice(e["dataset_from_index"], e["dataset_to_index"] - e["dataset_from_index"]).to_pydict()
        assert len(rows["index"]) == e["length"] and rows["index"] == list(range(e["dataset_from_index"], e["dataset_to_index"]))
        assert set(rows["episode_index"]) == {e["episode_index"]} and rows["frame_index"] == list(range(e["length"]))
        # the loader's check: timestamps are frame_index / fps within 1e-4 s
        ts = np.array(rows["timestamp"], np.float64)
        assert np.all(np.abs(ts - np.arange(e["length"]) / info["fps"]) < 1e-4)
        for k, ft in feats.items():
            col = data.schema.field(k).type
            if ft["shape"] == [1]:
                assert str(col) == ft["dtype"].replace("float32", "float"), (k, col)
            else:
                assert col.list_size == ft["shape"][0] and str(col.value_type) == "float", (k, col)
                assert len(ft["names"]) == ft["shape"][0]
                assert np.allclose(stats[k]["min"], np.min(np.array(rows[k]), axis=0), atol=1e-6)
        for task in e["tasks"]:
            assert task in tasks
        total += e["length"]
    assert total == info["total_frames"]
    return info


def test_lerobot_export_matches_the_v3_layout(episodes, tmp_path):
    out = tmp_path / "ds"
    r = run_cli("recorder", "export", episodes["arm_shelf"], "--format", "lerobot", "-o", out, "--fps", 50)
    assert r.returncode == 0, r.stderr
    info = check_lerobot_v3(str(out))
    assert info["fps"] == 50 and info["total_episodes"] == 1
    scene = load_scene("arm_shelf")
    import pyarrow.parquet as pq
    data = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pydict()
    tr = tj.load_trajectory(os.path.join(episodes["arm_shelf"], "timed_repaired.msgpack"), scene.space)
    # frame k is the timed repair at k / fps; action k is frame k + 1
    k = 20
    want = [np.interp(k / 50, tr.t - tr.t[0], tr.q[:, j]) for j in range(tr.q.shape[1])]
    assert np.allclose(data["observation.state"][k], want, atol=1e-6)  # float32
    assert np.allclose(data["action"][k], data["observation.state"][k + 1])
    assert info["features"]["observation.state"]["names"] == list(scene.space.names)
    # again into the same folder: refused, nothing overwritten
    r = run_cli("recorder", "export", episodes["arm_shelf"], "--format", "lerobot", "-o", out)
    assert r.returncode == 2 and "not empty" in r.stderr
    # two robots in one dataset: refused
    r = run_cli("recorder", "export", episodes["arm_shelf"], episodes["walls"], "--format", "lerobot", "-o", tmp_path / "x")
    assert r.returncode == 2 and "differ" in r.stderr


def test_foxglove_export_has_each_path_as_one_polyline(episodes, tmp_path):
    from mcap.reader import make_reader
    out = tmp_path / "fox.mcap"
    r = run_cli("recorder", "export", episodes["walls"], "--format", "mcap", "-o", out)
    assert r.returncode == 0, r.stderr
    paths = {}
    with open(out, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if schema.name == "foxglove.PosesInFrame":
                paths[channel.topic] = json.loads(msg.data)
    ep = load_episode(os.path.join(episodes["walls"], "episode.rec"))
    raw = paths["/pathmod/timed-walls/path/raw"]
    assert raw["frame_id"] == "world" and len(raw["poses"]) == len(ep["states"])
    assert set(paths) == {f"/pathmod/timed-walls/path/{k}" for k in ("raw", "proxy", "repaired")}
    r = run_cli("recorder", "export", str(tmp_path), "--format", "mcap-ros2", "-o", tmp_path / "x.mcap")
    assert r.returncode == 2 and "not an episode folder" in r.stderr


def test_foxglove_export_draws_a_jointed_arm_by_its_end_link(episodes, tmp_path):
    """A jointed agent (dm_control's Jaco): the raw and repaired paths as PosesInFrame
    polylines of its end link's world pose, and that pose per sample, equal to MuJoCo's forward
    kinematics computed here; ``--link`` picks another body; an unknown one is a clear error."""
    import mujoco
    from mcap.reader import make_reader
    from pathmod.path import load_path
    d = episodes["jaco_shelf"]
    scene = load_scene("jaco_shelf")
    m = scene.model
    data = mujoco.MjData(m)

    def fk(q, body):
        data.qpos[:] = scene.full_qpos(q)
        mujoco.mj_kinematics(m, data)
        return np.array(data.xpos[m.body(body).id]), np.array(data.xquat[m.body(body).id])

    def read(f):
        paths, poses, meta = {}, [], {}
        with open(f, "rb") as fh:
            for schema, channel, msg in make_reader(fh).iter_messages():
                if schema.name == "foxglove.PosesInFrame":
                    paths[channel.topic] = json.loads(msg.data)
                    meta[channel.topic] = dict(channel.metadata)
                elif schema.name == "foxglove.PoseInFrame":
                    poses.append(json.loads(msg.data)["pose"])
        return paths, poses, meta

    def same(pose, body, q):
        p, quat = fk(q, body)
        got_q = np.array([pose["orientation"][k] for k in "wxyz"])
        return np.allclose([pose["position"][k] for k in "xyz"], p, atol=1e-9) and \
            np.isclose(abs(got_q @ quat), 1.0, atol=1e-9)

    out = tmp_path / "jaco.mcap"
    r = run_cli("recorder", "export", d, "--format", "mcap", "-o", out)
    assert r.returncode == 0, r.stderr
    paths, poses, meta = read(out)
    ep = load_episode(os.path.join(d, "episode.rec"))
    rep = load_path(os.path.join(d, "repaired.msgpack"), scene.space).states
    topic = "/pathmod/timed-jaco/path/{}".format
    # recorded with feedback: the proxy's track beside the raw one
    assert set(paths) == {topic(k) for k in ("raw", "proxy", "repaired")} and ep.get("proxy") is not None
    with open(os.path.join(d, "summary.json")) as f:
        summ = json.load(f)
    # the operator gave up at the shelf, and the episode says so
    assert "the goal was not reached" in summ["stop_reason"] and summ["samples"] < 11_000, summ.get("stop_reason")
    assert all(v == {"link": "jaco/b_6"} for v in meta.values())
    raw, repaired = paths[topic("raw")]["poses"], paths[topic("repaired")]["poses"]
    assert len(raw) == len(ep["states"]) == len(poses) and len(repaired) == len(rep)
    for i in range(0, len(raw), 97):
        assert same(raw[i], "jaco/b_6", ep["states"][i]) and same(poses[i], "jaco/b_6", ep["states"][i])
    assert all(same(p, "jaco/b_6", q) for p, q in zip(repaired, rep))
    # the hand moves: the polyline is not a point
    xyz = np.array([[p["position"][k] for k in "xyz"] for p in raw])
    assert np.ptp(xyz, axis=0).max() > 0.05
    r = run_cli("recorder", "export", d, "--format", "mcap", "-o", tmp_path / "b3.mcap", "--link", "jaco/b_3")
    assert r.returncode == 0, r.stderr
    paths, _, meta = read(tmp_path / "b3.mcap")
    assert meta[topic("repaired")] == {"link": "jaco/b_3"}
    assert all(same(p, "jaco/b_3", q) for p, q in zip(paths[topic("repaired")]["poses"], rep))
    r = run_cli("recorder", "export", d, "--format", "mcap", "-o", tmp_path / "x.mcap", "--link", "jaco/nose")
    assert r.returncode == 2 and "no body named 'jaco/nose'" in r.stderr and not (tmp_path / "x.mcap").exists()
    r = run_cli("recorder", "export", d, "--format", "npy", "-o", tmp_path / "x.npy", "--link", "jaco/b_3")
    assert r.returncode == 2 and "--link is for --format mcap" in r.stderr
