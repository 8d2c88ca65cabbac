"""A timed motion: :class:`Trajectory` (t, q, qd, qdd) and its files.

Joints: ``qd``/``qdd`` per joint; SE(3): the world-frame twist ``(v, omega)`` and its derivative,
so they have 6 columns for a 7-column ``q``. Stored as ``.npz`` (arrays t, q, qd, qdd) or
``.msgpack`` (``format: pathmod.trajectory``, with the space, the stretches and the metadata:
docs/path-format.md); :func:`load_timed` also reads a recording to retime. Made by
pathmod.trajectory.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field

import msgpack
import numpy as np

from .codec import CodecError, check_depth, decode_array, encode_array, to_plain, unpack_limited
from .path import PathError, validate_states
from .space import space_from_description

FORMAT = "pathmod.trajectory"
VERSION = 1



class TrajectoryError(ValueError):
    """A trajectory that cannot be made or loaded (one-line message)."""


@dataclass
class Trajectory:
    """Samples of a timed motion: ``t`` (N), ``q`` (N x D), ``qd``/``qdd`` (N x D', D' = D for
    joints, 6 for SE(3): the world-frame twist). ``stretches``: what timed each part."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    space: object
    metadata: dict = field(default_factory=dict)
    stretches: list = field(default_factory=list)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0

    def arrays(self) -> dict:
        return {"t": self.t, "q": self.q, "qd": self.qd, "qdd": self.qdd}

    def to_msgpack(self) -> bytes:
        return msgpack.packb(self.to_plain(), use_bin_type=True)

    def to_plain(self) -> dict:
        """The message form (arrays through pathmod.codec), as a reply carries it."""
        return {"format": FORMAT, "version": VERSION, "space": self.space.describe(),
                **{k: encode_array(v) for k, v in self.arrays().items()}, "stretches": self.stretches,
                "metadata": to_plain(self.metadata)}

    @classmethod
    def from_plain(cls, m) -> "Trajectory":
        if not isinstance(m, dict) or m.get("format") != FORMAT:
            raise TrajectoryError("not a pathmod trajectory (missing format 'pathmod.trajectory')")
        if m.get("version") != VERSION:
            raise TrajectoryError(f"unsupported trajectory version {m.get('version')!r} (this reads {VERSION})")
        try:
            check_depth(m, what="trajectory")
            space = space_from_description(m.get("space"))
            t = decode_array(m.get("t"), ndim=1)
            arrs = [validate_states(decode_array(m.get(k), ndim=2), d)
                    for k, d in (("q", space.dim), ("qd", tangent_dim(space)), ("qdd", tangent_dim(space)))]
        except (CodecError, ValueError) as e:
            raise TrajectoryError(f"bad trajectory: {e}") from None
        _check_lengths(t, *arrs)
        meta = m.get("metadata") or {}
        stretches = m.get("stretches") or []
        if not isinstance(meta, dict) or not isinstance(stretches, list):
            raise TrajectoryError("bad trajectory: metadata must be a map and stretches a list")
        return cls(t.astype(float), *arrs, space=space, metadata=meta, stretches=stretches)

    @classmethod
    def from_msgpack(cls, blob: bytes) -> "Trajectory":
        try:
            m = unpack_limited(blob, 100_000, 10_000, raw=False)
        except Exception as e:
            raise TrajectoryError(f"not a msgpack trajectory file: {e}") from None
        return cls.from_plain(m)

    def save(self, filename: str) -> str:
        """``.npz`` (arrays t, q, qd, qdd) or ``.msgpack`` (docs/path-format.md); written to a
        temporary name and renamed."""
        ext = os.path.splitext(filename)[1].lower()
        tmp = filename + ".tmp"
        if ext == ".npz":
            buf = io.BytesIO()
            np.savez(buf, **self.arrays())
            data = buf.getvalue()
        elif ext == ".msgpack":
            data = self.to_msgpack()
        else:
            raise TrajectoryError(f"unknown trajectory file type {ext!r} (use .npz or .msgpack)")
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, filename)
        return filename


def tangent_dim(space) -> int:
    return 6 if space.kind == "se3" else space.dim


def _check_lengths(t, q, qd, qdd) -> None:
    if not (len(t) == len(q) == len(qd) == len(qdd)):
        raise TrajectoryError(f"t, q, qd, qdd have different lengths ({len(t)}, {len(q)}, {len(qd)}, {len(qdd)})")
    if len(t) and (not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0)):
        raise TrajectoryError("times must be finite and strictly increasing")


def load_trajectory(filename: str, space) -> Trajectory:
    """A ``.npz`` or ``.msgpack`` trajectory; ``space`` is authoritative for ``.npz``."""
    if not os.path.exists(filename):
        raise TrajectoryError(f"no such file: {filename}")
    ext = os.path.splitext(filename)[1].lower()
    if ext == ".msgpack":
        with open(filename, "rb") as f:
            return Trajectory.from_msgpack(f.read())
    if ext != ".npz":
        raise TrajectoryError(f"unknown trajectory file type {ext!r} (use .npz or .msgpack)")
    try:
        with np.load(filename, allow_pickle=False) as z:
            t, q, qd, qdd = (np.asarray(z[k], float) for k in ("t", "q", "qd", "qdd"))
    except (KeyError, ValueError, OSError) as e:
        raise TrajectoryError(f"cannot read {filename}: {e}") from None
    try:
        q = validate_states(q, space.dim)
        qd, qdd = (validate_states(a, tangent_dim(space)) for a in (qd, qdd))
    except PathError as e:
        raise TrajectoryError(str(e)) from None
    _check_lengths(t, q, qd, qdd)
    return Trajectory(t, q, qd, qdd, space)


def load_timed(filename: str, space) -> tuple[np.ndarray | None, np.ndarray]:
    """A recording to retime: ``.npz`` with ``t`` (N) and ``q`` (N x D) (a trajectory file is
    one), a ``.msgpack`` trajectory, or a bare path (``.npy``/``.msgpack`` path: times None)."""
    from .path import load_path
    ext = os.path.splitext(filename)[1].lower()
    if not os.path.exists(filename):
        raise TrajectoryError(f"no such file: {filename}")
    if ext == ".npz":
        try:
            with np.load(filename, allow_pickle=False) as z:
                t, q = np.asarray(z["t"], float), np.asarray(z["q"], float)
        except (KeyError, ValueError, OSError) as e:
            raise TrajectoryError(f"cannot read {filename} (an .npz needs arrays t and q): {e}") from None
        q = validate_states(q, space.dim)
        if t.shape != (len(q),):
            raise TrajectoryError(f"t has shape {t.shape}, q has {len(q)} rows")
        _check_lengths(t, q, q, q)
        return t, q
    if ext == ".msgpack":
        with open(filename, "rb") as f:
            blob = f.read()
        try:
            tr = Trajectory.from_msgpack(blob)
            return tr.t, validate_states(tr.q, space.dim)
        except TrajectoryError as e:
            if "missing format" not in str(e):
                raise
    return None, load_path(filename, space).states
