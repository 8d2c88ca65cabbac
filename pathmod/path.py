"""A path: an N x D float64 array of configurations plus the space they live in.

Files: ``.npy`` (the bare array) or ``.msgpack`` (array, space and metadata; schema in
docs/path-format.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import msgpack
import numpy as np

from .codec import CodecError, check_depth, decode_array, encode_array, unpack_limited
from .space import Space, space_from_description

FORMAT = "pathmod.path"
VERSION = 1
#: maps and lists, and entries in them, a path file may hold (metadata: a recording's gaps,
#: marks...; an hour at 1 kHz with a gap every 10 samples is about 360 000 lists and a million
#: entries); a bound, so a hostile file cannot unpack to an unbounded number of objects
MAX_FILE_CONTAINERS, MAX_FILE_ITEMS = 1_000_000, 2_000_000


class PathError(ValueError):
    """A path that cannot be loaded or does not fit its space."""


def validate_states(states, dim: int) -> np.ndarray:
    """N x dim finite float64 array, or a PathError saying what is wrong."""
    a = np.asarray(states)
    if a.ndim == 1 and a.size == 0:
        a = a.reshape(0, dim)
    if a.ndim != 2:
        raise PathError(f"a path is an N x {dim} array, got shape {a.shape}")
    if a.shape[1] != dim:
        raise PathError(f"configurations have dimension {a.shape[1]}, the space needs {dim}")
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):  # complex too
        raise PathError(f"path values must be numbers, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        bad = int(np.argwhere(~np.all(np.isfinite(a), axis=1))[0, 0])
        raise PathError(f"path has NaN or infinite values (first at node {bad})")
    return a


def arc_lengths(states, space=None) -> np.ndarray:
    """Length along the path up to each node (0 at the first): in the space's distance, or
    Euclidean without a space (e.g. a polyline of positions). The one arc-length helper."""
    q = np.asarray(states, float)
    if len(q) < 2:
        return np.zeros(len(q))
    d = space.distance_many(q[:-1], q[1:]) if space is not None else np.linalg.norm(np.diff(q, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(d)])


def locate(cum: np.ndarray, s) -> tuple[np.ndarray, np.ndarray]:
    """Where arc lengths ``s`` fall on a path with cumulative lengths ``cum`` (``arc_lengths``):
    (edge index, fraction in [0, 1] along that edge), vectorised; a zero-length edge gives 0."""
    s = np.asarray(s, float)
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, max(len(cum) - 2, 0))
    span = cum[i + 1] - cum[i]
    t = np.where(span > 0, (s - cum[i]) / np.where(span > 0, span, 1.0), 0.0)
    return i, np.clip(t, 0.0, 1.0)


def resample(states: np.ndarray, space, spacing: float) -> np.ndarray:
    """Nodes every ``spacing`` (in the space's distance) along the path, both ends kept exactly."""
    states = np.asarray(states, float)
    if len(states) < 2 or not spacing or spacing <= 0:
        return states.copy()
    cum = arc_lengths(states, space)
    total = cum[-1]
    if total <= spacing:
        return states[[0, -1]].copy()
    targets = np.append(np.arange(0.0, total, spacing), total)
    idx, t = locate(cum, targets)
    out = np.array([space.interpolate(states[i], states[i + 1], float(f)) for i, f in zip(idx, t)])
    out[0], out[-1] = states[0], states[-1]
    return out


@dataclass
class Path:
    states: np.ndarray
    space: Space
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        self.states = validate_states(self.states, self.space.dim)

    def __len__(self) -> int:
        return len(self.states)

    @property
    def nodes(self) -> int:
        return len(self.states)

    def edge_lengths(self) -> np.ndarray:
        if len(self.states) < 2:
            return np.zeros(0)
        return self.space.distance_many(self.states[:-1], self.states[1:])

    def length(self) -> float:
        return float(self.edge_lengths().sum())

    def arc_lengths(self) -> np.ndarray:
        return arc_lengths(self.states, self.space)

    def copy(self) -> "Path":
        return Path(self.states.copy(), self.space, dict(self.metadata))

    # --- files -----------------------------------------------------------------------
    def to_msgpack(self) -> bytes:
        return msgpack.packb({"format": FORMAT, "version": VERSION, "array": encode_array(self.states),
                              "space": self.space.describe(), "metadata": self.metadata}, use_bin_type=True)

    @classmethod
    def from_msgpack(cls, blob: bytes) -> "Path":
        try:
            m = unpack_limited(blob, MAX_FILE_ITEMS, MAX_FILE_CONTAINERS, raw=False)
        except Exception as e:
            raise PathError(f"not a msgpack path file: {e}") from None
        if not isinstance(m, dict) or m.get("format") != FORMAT:
            raise PathError("not a pathmod path (missing format 'pathmod.path')")
        try:
            check_depth(m, what="path file")
        except CodecError as e:
            raise PathError(str(e)) from None
        if m.get("version") != VERSION:
            raise PathError(f"unsupported path file version {m.get('version')!r} (this reads {VERSION})")
        try:
            space = space_from_description(m.get("space"))
            states = decode_array(m.get("array"), ndim=2)
        except (CodecError, ValueError) as e:
            raise PathError(str(e)) from None
        meta = m.get("metadata") or {}
        if not isinstance(meta, dict):
            raise PathError("metadata must be a map")
        return cls(states, space, meta)

    def save(self, filename: str) -> None:
        ext = os.path.splitext(filename)[1].lower()
        tmp = filename + ".tmp"
        if ext == ".npy":
            with open(tmp, "wb") as f:
                np.save(f, self.states)
        elif ext == ".msgpack":
            with open(tmp, "wb") as f:
                f.write(self.to_msgpack())
        else:
            raise PathError(f"unknown path file type {ext!r} (use .npy or .msgpack)")
        os.replace(tmp, filename)  # never leave a half-written file behind


def load_path(filename: str, space: Space) -> Path:
    """Load ``.npy`` or ``.msgpack``; the states must fit ``space`` (a msgpack file's own space
    description is kept in metadata but the caller's space is authoritative)."""
    ext = os.path.splitext(filename)[1].lower()
    if not os.path.exists(filename):
        raise PathError(f"no such file: {filename}")
    if ext == ".npy":
        try:
            a = np.load(filename, allow_pickle=False)
        except Exception as e:
            raise PathError(f"cannot read {filename}: {e}") from None
        return Path(validate_states(a, space.dim), space)
    if ext == ".msgpack":
        with open(filename, "rb") as f:
            p = Path.from_msgpack(f.read())
        return Path(validate_states(p.states, space.dim), space, p.metadata)
    raise PathError(f"unknown path file type {ext!r} (use .npy or .msgpack)")
