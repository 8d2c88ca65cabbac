"""The allowed-collision matrix of a jointed agent: which self pairs are not tested.

Self pairs are the agent-agent geom pairs MuJoCo's own filter would test (``pairs.self_pairs``:
contype/conaffinity, parent-child, ``<exclude>``, ``<pair>``). Some of them touch by design: a
link's convex hull overlaps its neighbour's two joints away, fingers rest against each other.
Testing those would make every state invalid, so, as MoveIt's Setup Assistant does, body pairs
are allowed to touch when they are

- in contact at the reference pose ("Default": the scene's keyframe or qpos0, with any joint of
  the space outside its range at the range's middle: ``default_pose``);
- in contact in every one of ``samples`` seeded uniform states of the space ("Always");
- listed in an SRDF's ``<disable_collisions link1= link2=>`` (``--srdf FILE``);
- named by the user (``--allow-pair BODY1 BODY2``).

The first two are computed once per model and cached by content (the compiled model's bytes,
the reference pose, the agent and its joints, the sampling settings) under
``pathmod.cache.cache_dir("acm")``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..cache import cache_dir
from ..errors import SceneError
from .body_filters import refresh_body_filters
from .pairs import body_pair, self_pairs

#: seeded uniform samples for "always in contact" (MoveIt's default is 10 000; a pair in
#: contact in 1 000 of 1 000 states is not going to be apart in the rest that matter)
SAMPLES = 1000
SEED = 0
_VERSION = 1  # of the cached figures' meaning


@dataclass(frozen=True)
class AllowedCollisions:
    """Self pairs of one agent, tested and allowed (body ids, lower first)."""

    names: dict = field(repr=False)  # body id -> name
    candidates: frozenset  # body pairs MuJoCo's filter would test (at least one geom pair)
    default: tuple = ()  # in contact at the reference pose
    always: tuple = ()  # in contact in every sample
    srdf: tuple = ()  # from --srdf that MuJoCo would otherwise test
    user: tuple = ()  # from --allow-pair
    srdf_listed: int = 0  # <disable_collisions> entries read

    @property
    def allowed(self) -> frozenset:
        return frozenset(self.default) | frozenset(self.always) | frozenset(self.srdf) | frozenset(self.user)

    @property
    def tested(self) -> frozenset:
        return self.candidates - self.allowed

    def pair_name(self, p) -> str:
        return f"{self.names[p[0]]}-{self.names[p[1]]}"

    def text(self) -> str:
        """``self pairs: N tested, M allowed (at the reference pose: a-b, c-d; SRDF: k)``."""
        why = []
        if self.default:
            why.append("at the reference pose: " + ", ".join(self.pair_name(p) for p in self.default))
        if self.always:
            why.append("always in contact: " + ", ".join(self.pair_name(p) for p in self.always))
        if self.srdf_listed:
            why.append(f"SRDF: {len(self.srdf)}")
        if self.user:
            why.append("--allow-pair: " + ", ".join(self.pair_name(p) for p in self.user))
        return (f"self pairs: {len(self.tested)} tested, {len(self.allowed & self.candidates)} allowed"
                + (f" ({'; '.join(why)})" if why else ""))

    def as_dict(self) -> dict:
        n = self.pair_name
        return {"tested": len(self.tested), "allowed": len(self.allowed), "default": [n(p) for p in self.default],
                "always": [n(p) for p in self.always], "srdf": [n(p) for p in self.srdf],
                "user": [n(p) for p in self.user]}


def _model_key(scene, ref: np.ndarray, samples: int, seed: int) -> str:
    m = scene.model
    buf = np.empty(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    h = hashlib.sha256(buf.tobytes())
    for arr in (ref, np.asarray(scene.qpos_adr, np.int64), np.asarray(scene.agent_bodies, np.int64),
                np.asarray(scene.space.low, float), np.asarray(scene.space.high, float)):
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update(f"{samples} {seed} {_VERSION} {mujoco.__version__}".encode())
    return h.hexdigest()[:24]


def _probe(scene) -> mujoco.MjModel:
    """The scene's model where only agent-agent pairs can collide, without margins."""
    m = copy.copy(scene.model)
    world = ~np.isin(m.geom_bodyid, scene.agent_bodies)
    m.geom_contype[world] = 0
    m.geom_conaffinity[world] = 0
    m.geom_margin[:] = 0.0
    m.geom_gap[:] = 0.0
    for p in range(m.npair):
        if world[m.pair_geom1[p]] or world[m.pair_geom2[p]]:
            m.pair_geom1[p] = m.pair_geom2[p] = m.pair_geom1[p]
        m.pair_margin[p] = m.pair_gap[p] = 0.0
    refresh_body_filters(m)
    return m


def _touching(m, d, candidates) -> set:
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    out = set()
    for c in d.contact[:d.ncon]:
        p = body_pair(m, int(c.geom1), int(c.geom2))
        if p in candidates:
            out.add(p)
    return out


def default_pose(scene) -> np.ndarray:
    """The pose "Default" pairs are measured at: the reference pose, with each joint of the space
    that lies outside its range moved to the middle of the range (MoveIt's default values: a
    robot is never at a pose its limits forbid). Why: dm_control's Jaco has qpos0 outside two
    joint ranges, folded onto itself, which allowed 6 of its 10 self pairs; at the default pose
    none touch. The FR3's qpos0 has joint 4 outside its range, where link5 and link7 touch."""
    ref = np.array(scene.reference_qpos, float)
    if scene.space.kind != "joints":
        return ref
    x = ref[scene.qpos_adr]
    lo, hi = np.asarray(scene.space.low, float), np.asarray(scene.space.high, float)
    ref[scene.qpos_adr] = np.where((x >= lo) & (x <= hi), x, (lo + hi) / 2)
    return ref


def measured(scene, samples: int = SAMPLES, seed: int = SEED) -> tuple[list, list]:
    """(pairs in contact at the reference pose, pairs in contact in every sample), body ids,
    among the body pairs MuJoCo would test; cached by content."""
    m = scene.model
    candidates = {body_pair(m, a, b) for a, b in self_pairs(m, scene.agent_geoms)}
    if not candidates:  # a rigid agent: nothing to measure or cache
        return [], []
    ref = default_pose(scene)
    key = _model_key(scene, ref, samples, seed)
    path = os.path.join(cache_dir("acm"), f"{key}.json")
    try:
        with open(path) as f:
            data = json.load(f)
        return [tuple(p) for p in data["default"]], [tuple(p) for p in data["always"]]
    except (OSError, ValueError, KeyError):
        pass
    default, always = set(), set()
    if candidates:
        probe = _probe(scene)
        d = mujoco.MjData(probe)
        d.qpos[:] = ref
        default = _touching(probe, d, candidates)
        always = candidates - default
        Q = scene.space.sample_uniform(np.random.default_rng(seed), samples) if samples else np.zeros((0, 0))
        for q in Q:
            if not always:
                break
            d.qpos[scene.qpos_adr] = q
            always &= _touching(probe, d, always)
    default, always = sorted(default), sorted(always)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump({"default": default, "always": always}, f)
    os.replace(tmp, path)  # atomic: a concurrent reader sees the whole file or none
    return default, always


def read_srdf(filename: str) -> list[tuple[str, str]]:
    """The ``<disable_collisions link1= link2=>`` pairs of an SRDF file."""
    try:
        root = ET.parse(filename).getroot()
    except (OSError, ET.ParseError) as e:
        raise SceneError(f"cannot read SRDF {filename}: {e}") from None
    out = []
    for el in root.iter("disable_collisions"):
        a, b = el.get("link1"), el.get("link2")
        if a and b:
            out.append((a, b))
    return out


def allowed_collisions(scene, srdf: str | None = None, allow=(), samples: int = SAMPLES,
                       seed: int = SEED) -> AllowedCollisions:
    """The matrix of ``scene``'s agent (module docstring). ``allow``: (body, body) names."""
    m = scene.model
    names = {b: m.body(b).name or f"body #{b}" for b in range(m.nbody)}
    tested_all = {body_pair(m, a, b) for a, b in self_pairs(m, scene.agent_geoms)}
    default, always = measured(scene, samples, seed)

    def ids(a: str, b: str, what: str):
        try:
            i, j = m.body(a).id, m.body(b).id
        except KeyError:
            return None if what == "SRDF" else _unknown(a, b)
        return (i, j) if i <= j else (j, i)

    def _unknown(a, b):
        bad = [x for x in (a, b) if x not in {m.body(i).name for i in range(m.nbody)}]
        raise SceneError(f"--allow-pair: no body named {bad[0]!r} in the scene")

    srdf_pairs, listed = [], 0
    if srdf:
        for a, b in read_srdf(srdf):
            listed += 1
            p = ids(a, b, "SRDF")
            if p is not None and p in tested_all:
                srdf_pairs.append(p)
    user = []
    for a, b in allow:
        p = ids(a, b, "user")
        if p not in user:
            user.append(p)
    taken = set(default) | set(always)
    srdf_pairs = sorted(set(srdf_pairs) - taken)
    user = [p for p in user if p not in taken and p not in srdf_pairs]
    return AllowedCollisions(names, frozenset(tested_all), tuple(default), tuple(always),
                             tuple(srdf_pairs), tuple(user), listed)
