"""A robot's velocity and acceleration limits: where they come from, and how much a motion uses.

:class:`Limits` holds them (joints: one value per joint; SE(3): the linear and the angular
norm); :func:`limits_for` takes the given values first, then the model's (:func:`model_limits`:
a URDF's ``<limit velocity=>``, an MJCF's ``pathmod_vmax``/``pathmod_amax`` numerics), then the
defaults below. :func:`exceeds`, :func:`use_per_sample` and :func:`usage` measure a timed
motion against them (pathmod.trajectory retimes within them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .timed_motion import TrajectoryError

#: defaults when neither the model nor the command line gives limits (rad or m per s, per s^2)
DEFAULT_JOINT_V, DEFAULT_JOINT_A = 1.0, 4.0
DEFAULT_LIN_V, DEFAULT_LIN_A = 0.5, 2.0
DEFAULT_ANG_V, DEFAULT_ANG_A = 2.0, 8.0


@dataclass(frozen=True)
class Limits:
    """Velocity and acceleration limits. Joints: one value per joint. SE(3): (linear, angular)."""

    vmax: tuple[float, ...]
    amax: tuple[float, ...]
    source: str = "default"

    def __post_init__(self):
        for name in ("vmax", "amax"):
            v = np.asarray(getattr(self, name), float)
            if v.ndim != 1 or not len(v) or not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise TrajectoryError(f"{name} must be positive numbers, got {getattr(self, name)}")

    def describe(self) -> dict:
        return {"vmax": list(map(float, self.vmax)), "amax": list(map(float, self.amax)), "source": self.source}


def _expand(values, n: int, name: str) -> tuple[float, ...]:
    v = [float(x) for x in values]
    if len(v) == 1:
        v = v * n
    if len(v) != n:
        raise TrajectoryError(f"{name} takes 1 or {n} values, got {len(v)}")
    return tuple(v)


def model_limits(scene) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Joint velocity/acceleration limits the model states: a URDF's ``<limit velocity=>``, or an
    MJCF's ``<custom><numeric name="pathmod_vmax"/"pathmod_amax">`` (one value or one per joint;
    MJCF itself has no joint velocity limit). None where the model says nothing."""
    v = a = None
    m = scene.model
    for name in ("pathmod_vmax", "pathmod_amax"):
        try:
            data = np.array(m.numeric(name).data, float)
        except (KeyError, IndexError, ValueError):
            continue
        if name.endswith("vmax"):
            v = data
        else:
            a = data
    src = getattr(scene, "source", None)
    if v is None and src and src.lower().endswith(".urdf") and scene.space.kind == "joints":
        import xml.etree.ElementTree as ET
        try:
            root = ET.parse(src).getroot()
        except (ET.ParseError, OSError):
            return v, a
        by_name = {}
        for j in root.iter("joint"):
            lim = j.find("limit")
            if lim is not None and lim.get("velocity"):
                by_name[j.get("name")] = float(lim.get("velocity"))
        names = scene.space.names
        if names and all(n in by_name for n in names):
            v = np.array([by_name[n] for n in names])
    return v, a


def limits_for(scene_or_space, vmax=None, amax=None) -> Limits:
    """The limits to respect: given values (``--vmax/--amax``: one value, or one per joint;
    SE(3): linear and angular) win, then the model's (:func:`model_limits`), then the defaults."""
    space = getattr(scene_or_space, "space", scene_or_space)
    n = space.dim if space.kind == "joints" else 2
    mv = ma = None
    if hasattr(scene_or_space, "model"):
        mv, ma = model_limits(scene_or_space)
    dv = (DEFAULT_JOINT_V,) * n if space.kind == "joints" else (DEFAULT_LIN_V, DEFAULT_ANG_V)
    da = (DEFAULT_JOINT_A,) * n if space.kind == "joints" else (DEFAULT_LIN_A, DEFAULT_ANG_A)
    sources = []

    def pick(given, model, default, label):
        # given beats the model beats the default; the source is named in Limits.source
        if given is not None:
            sources.append(f"{label} given")
            return _expand(np.atleast_1d(given), n, f"--{label}")
        if model is not None:
            sources.append(f"{label} from the model")
            return _expand(model, n, f"model {label}")
        return default

    v = pick(vmax, mv, dv, "vmax")
    a = pick(amax, ma, da, "amax")
    return Limits(v, a, ", ".join(sources) or "default")


def exceeds(space, limits: Limits, qd: np.ndarray, qdd: np.ndarray, slack: float = 1e-6) -> np.ndarray:
    """Per sample: True where a velocity or acceleration limit is broken."""
    if space.kind == "se3":
        vl, va = np.linalg.norm(qd[:, :3], axis=1), np.linalg.norm(qd[:, 3:], axis=1)
        al, aa = np.linalg.norm(qdd[:, :3], axis=1), np.linalg.norm(qdd[:, 3:], axis=1)
        v, a = limits.vmax, limits.amax
        return (vl > v[0] * (1 + slack)) | (va > v[1] * (1 + slack)) | (al > a[0] * (1 + slack)) | (aa > a[1] * (1 + slack))
    return np.any(np.abs(qd) > np.asarray(limits.vmax) * (1 + slack), axis=1) | \
        np.any(np.abs(qdd) > np.asarray(limits.amax) * (1 + slack), axis=1)


def use_per_sample(space, limits: Limits, qd: np.ndarray, qdd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, the largest fraction of the velocity and of the acceleration limits used."""
    if space.kind == "se3":
        n = lambda x: np.sqrt(np.einsum("ij,ij->i", x, x))  # noqa: E731
        v, a = limits.vmax, limits.amax
        return (np.maximum(n(qd[:, :3]) / v[0], n(qd[:, 3:]) / v[1]),
                np.maximum(n(qdd[:, :3]) / a[0], n(qdd[:, 3:]) / a[1]))
    return (np.max(np.abs(qd) / np.asarray(limits.vmax), axis=1, initial=0.0),
            np.max(np.abs(qdd) / np.asarray(limits.amax), axis=1, initial=0.0))


def usage(space, limits: Limits, qd: np.ndarray, qdd: np.ndarray) -> tuple[float, float]:
    """The largest fraction of the velocity and of the acceleration limits used (1: at them)."""
    if not len(qd):
        return 0.0, 0.0
    if space.kind == "se3":
        v = np.stack([np.linalg.norm(qd[:, :3], axis=1), np.linalg.norm(qd[:, 3:], axis=1)], axis=1)
        a = np.stack([np.linalg.norm(qdd[:, :3], axis=1), np.linalg.norm(qdd[:, 3:], axis=1)], axis=1)
    else:
        v, a = np.abs(qd), np.abs(qdd)
    return float(np.max(v / np.asarray(limits.vmax))), float(np.max(a / np.asarray(limits.amax)))
