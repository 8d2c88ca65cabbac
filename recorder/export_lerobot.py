"""A LeRobot dataset (format v3.0, ``codebase_version: "v3.0"``) of recorded episodes, written with
pyarrow; lerobot itself (torch, datasets, video codecs) is not needed to write or to check it.

Each episode is its timed repair (recorder.timed) sampled at ``fps``: ``observation.state`` the
configuration at each frame, ``observation.velocity`` its velocity (joint velocities; SE(3): the
world twist), ``action`` the configuration at the next frame (the target a position-controlled
robot is sent; the last frame's is its own), ``timestamp`` = ``frame_index / fps`` exactly (as
LeRobot's loader checks, within 1e-4 s), one task (the scene and the operator).

The published v3 layout::

    meta/info.json                            codebase_version, fps, features, path templates, totals
    meta/stats.json                           per feature: min, max, mean, std, count, q01 ... q99
    meta/tasks.parquet                        task_index, indexed by the task string
    meta/episodes/chunk-000/file-000.parquet  per episode: length, tasks, dataset_from/to_index,
                                              data/chunk_index, data/file_index, stats/...
    data/chunk-000/file-000.parquet           one row per frame: the features above, frame_index,
                                              episode_index, index, task_index
"""

from __future__ import annotations

import json
import os

import numpy as np

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
DEFAULT_FPS = 100


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    out.update({k: np.quantile(x, q, axis=0) for k, q in QUANTILES.items()})
    return {k: v.tolist() for k, v in out.items()}


def _frames(traj, fps: int):
    """The trajectory at frame times k / fps from its start (positions interpolated on the space;
    velocities linearly)."""
    from pathmod.space import interpolate_pairs
    t = traj.t - traj.t[0]
    n = int(np.floor(t[-1] * fps + 1e-9)) + 1
    ts = np.arange(n) / fps
    i = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, len(t) - 2)
    f = np.clip((ts - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0)
    q = interpolate_pairs(traj.space, traj.q[i], traj.q[i + 1], f)
    qd = traj.qd[i] + f[:, None] * (traj.qd[i + 1] - traj.qd[i])
    return ts, q, qd


def export_lerobot(episode_dirs, out: str, fps: int = DEFAULT_FPS) -> str:
    """Write the dataset into ``out`` (a new or empty folder) from one or more episode folders."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise RuntimeError("LeRobot export needs pyarrow: pip install 'pathmod[lerobot]'") from None
    from .timed import timed_repair
    if isinstance(episode_dirs, str):
        episode_dirs = [episode_dirs]
    if not (isinstance(fps, int) and 0 < fps <= 10000):
        raise ValueError(f"fps must be a whole number of frames per second in 1..10000, got {fps!r}")
    if os.path.exists(out) and os.listdir(out):
        raise ValueError(f"{out} exists and is not empty: a LeRobot dataset is written into a new folder")
    eps = []
    for d in episode_dirs:
        tr = timed_repair(d)
        if tr is None:
            raise ValueError(f"{d}: no repaired path (repaired.msgpack or live_repaired.msgpack) to export")
        eps.append((d, tr))
    space = eps[0][1].space
    if any(tr.space.describe()["type"] != space.describe()["type"] or tr.q.shape[1] != space.dim for _, tr in eps):
        raise ValueError("the episodes' configuration spaces differ: one dataset holds one robot")
    se3 = space.kind == "se3"
    names = ["x", "y", "z", "qw", "qx", "qy", "qz"] if se3 else list(space.names) or [f"j{i}" for i in range(space.dim)]
    vnames = ["vx", "vy", "vz", "wx", "wy", "wz"] if se3 else [f"{n}.vel" for n in names]
    tasks: dict[str, int] = {}
    cols = {k: [] for k in ("observation.state", "observation.velocity", "action", "timestamp", "frame_index",
                            "episode_index", "index", "task_index")}
    ep_rows, index = [], 0
    for e, (d, tr) in enumerate(eps):
        ts, q, qd = _frames(tr, fps)
        action = np.concatenate([q[1:], q[-1:]])
        task = f"{tr.metadata.get('scene') or 'scene'}: the operator's motion, repaired and timed"
        ti = tasks.setdefault(task, len(tasks))
        n = len(ts)
        cols["observation.state"].append(q.astype(np.float32))
        cols["observation.velocity"].append(qd.astype(np.float32))
        cols["action"].append(action.astype(np.float32))
        cols["timestamp"].append(ts.astype(np.float32))
        cols["frame_index"].append(np.arange(n, dtype=np.int64))
        cols["episode_index"].append(np.full(n, e, np.int64))
        cols["index"].append(np.arange(index, index + n, dtype=np.int64))
        cols["task_index"].append(np.full(n, ti, np.int64))
        row = {"episode_index": e, "tasks": [task], "length": n, "data/chunk_index": 0, "data/file_index": 0,
               "dataset_from_index": index, "dataset_to_index": index + n,
               "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
               "pathmod/episode": os.path.basename(os.path.abspath(d))}
        for key in ("observation.state", "observation.velocity", "action", "timestamp", "frame_index", "episode_index",
                    "index", "task_index"):
            for stat, v in _stats(cols[key][-1]).items():
                row[f"stats/{key}/{stat}"] = v
        ep_rows.append(row)
        index += n
    data = {k: np.concatenate(v) for k, v in cols.items()}
    dim, vdim = space.dim, data["observation.velocity"].shape[1]
    features = {
        "observation.state": {"dtype": "float32", "shape": [dim], "names": names},
        "observation.velocity": {"dtype": "float32", "shape": [vdim], "names": vnames},
        "action": {"dtype": "float32", "shape": [dim], "names": names},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    tmp = out + ".tmp"
    for sub in ("meta/episodes/chunk-000", "data/chunk-000"):
        os.makedirs(os.path.join(tmp, sub), exist_ok=True)
    vec = lambda a: pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])  # noqa: E731
    table = pa.table({k: (vec(v) if v.ndim == 2 else pa.array(v)) for k, v in data.items()})
    pq.write_table(table, os.path.join(tmp, DATA_PATH.format(chunk_index=0, file_index=0)))
    pq.write_table(pa.Table.from_pylist(ep_rows), os.path.join(tmp, EPISODES_PATH.format(chunk_index=0, file_index=0)))
    # tasks.parquet as pandas writes a frame indexed by the task (LeRobot reads it with pandas)
    tt = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()), "task": pa.array(list(tasks))})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    tt = tt.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(tt, os.path.join(tmp, "meta/tasks.parquet"))
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": eps[0][1].metadata.get("scene"),
            "total_episodes": len(eps), "total_frames": int(index), "total_tasks": len(tasks),
            "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
            "splits": {"train": f"0:{len(eps)}"}, "data_path": DATA_PATH, "video_path": None, "features": features}
    with open(os.path.join(tmp, "meta/info.json"), "w") as f:
        json.dump(info, f, indent=4)
    with open(os.path.join(tmp, "meta/stats.json"), "w") as f:
        json.dump({k: _stats(v) for k, v in data.items()}, f, indent=4)
    if os.path.exists(out):
        os.rmdir(out)
    os.replace(tmp, out)
    return out
