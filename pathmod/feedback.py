"""Collision feedback for a haptic device loop: depth, normal, nearby distance and a proxy.

For every device sample, in process (a haptic loop at 1 kHz cannot wait for a network round
trip), ``Feedback.step(q)`` answers:

- ``depth`` and ``normal``: how far the device configuration is inside an obstacle, and the
  world direction out of it (moving the agent along ``normal`` separates it);
- ``distance``: the proxy's distance to the nearest obstacle when it is within
  ``settings.margin`` (a force field can act before contact), else ``inf``;
- ``proxy``: the god-object configuration (Zilles & Salisbury 1995; CHAI3D's finger proxy): the
  valid configuration that follows the device without passing through obstacles.

The proxy, as CHAI3D constrains it, with a bounded number of collision searches per frame: move
toward the device; when the motion is blocked, stop just before the contact, ``skin`` short of it
(a conservative-advancement guess from the contact's depth and approach rate; if that state is
not free, the same guess from the failed state's contact, or bisection; a contact already there
at the start ends the search), take the contacts' constraint rows, project the rest of the motion
onto the contact plane(s) (projected Gauss-Seidel on the rows' multipliers) and try again, at
most ``max_searches`` times. Everything happens in MuJoCo's tangent space (``qvel``:
``mj_differentiatePos`` / ``mj_integratePos``), so one code path serves SE(3) bodies and jointed
arms: a contact at point ``c`` with normal ``n`` on agent body ``b`` gives the row
``n^T J_b(c)`` (``mj_jac``), and a motion ``dq`` is allowed when every row has
``row . dq >= 0``. Bounds (SE(3) box, joint limits) are rows too.

Reuse between frames (what keeps a proxy sliding on a surface cheap): each frame ends by
handing the next one a row for every contact within ``touch`` (25 skins) of the final proxy, from
the pair's own collider run with that margin (a face on a face gives several points) or, when it
finds nothing, from ``mj_geomDistance``'s witness points; a handed-over row lets its contact close
to the skin (``row . dq >= skin - gap``, a linearised distance constraint). The next frame's
first search is then already bent along the surface and usually runs free, instead of spending a
search to find the surface again and a chord check for the bend. The rows are recomputed at every
frame's final proxy, so none outlives its obstacle; validity never rests on them (every motion is
checked). The skin also keeps a resting proxy out of the collider's tolerance: MuJoCo's convex
collider reports about 1e-7 of penetration for a body moved along a surface it touches at 1e-8,
which, before the skin, wedged a sliding arm for 40% of its frames.

Why the proxy's path is valid for the scene's checker, at its resolution and at the strict
re-check's (a quarter of it): the proxy moves at most ``max_travel`` (default: the resolution) per
frame; every motion is checked at the strict spacing; a frame whose motion bent at a contact
plane also checks the straight edge from the previous proxy as the strict re-check would, and if
that edge clips a corner (rare) redoes the frame within one strict step, whose edge has no
interior states. Validity is decided by the checker's own collision model (``collision_model``:
agent-world pairs, no margins), so "valid" means what ``scene.checker()`` says (the MuJoCo
checker; for mesh scenes whose default is FCL, MuJoCo's convex hulls make the proxy conservative).

The frame runs in C (``_feedback.c``, built at install like the checker's C loop): from Python,
the fixed cost of each of its few dozen small MuJoCo calls would exceed the per-frame budget on a
loaded machine. Nothing is allocated per frame except the result's arrays. In free space a frame
is one collision call at the device (none more when the device is within a strict step of the
proxy, or its straight motion ends at the device, whose check that was), kinematics at the proxy
and ``mj_geomDistance`` for the agent-world pairs whose bounding boxes come within the margin
(and the agent's self pairs whose bounding spheres do: another arm is an obstacle that moves,
for the distance, its gradient and the carried rows alike); in
contact a few more calls per search (``result.checks`` counts them; ``pathmod bench feedback``
times them). A frame's edge that is one whole straight move has been checked at the strict
spacing already; only a bent or cut-short one gets its chord checked. The distance uses
``mj_geomDistance`` rather than geom margins because MuJoCo's box-box collider with a margin
misses most separated pairs (measured: 361 of 436 near configurations on walls).
One ``Feedback`` belongs to one device loop: not thread safe.
"""

from __future__ import annotations

import ctypes
import math
import os
import subprocess
from dataclasses import dataclass

import mujoco
import numpy as np

from .validity.mujoco_checker import collision_model
from .validity.motion import STRICT_FACTOR
from .validity.pairs import allowed_pairs


@dataclass(frozen=True)
class FeedbackSettings:
    """How the feedback step works; every field has a default."""

    #: report the nearest obstacle within this distance (scene length units); None: the scene's
    #: thinnest part, capped at the agent's bounding radius (walls 0.2 m, hook_rigid 2 cm,
    #: arm_shelf 4 cm)
    margin: float | None = None
    #: constraint searches per frame (CHAI3D's finger proxy uses 3)
    max_searches: int = 3
    #: bisection steps that locate the contact along a blocked motion (2^-6 of the frame's motion)
    bisect_steps: int = 6
    #: most the proxy moves per frame (space distance units); None: the checker's resolution,
    #: so a frame's proxy edge is one checking step (the proxy catches up over later frames)
    max_travel: float | None = None
    #: a hint for drivers: spring stiffness from the device to the proxy, force per scene length
    #: unit (N/m for metre scenes; about what a desktop haptic device renders stably)
    stiffness: float = 500.0
    #: projected Gauss-Seidel sweeps that project a blocked motion onto the contact planes
    pgs_sweeps: int = 20
    #: the gap (scene length units) a proxy stopped before a contact aims to keep, so sliding
    #: along a surface is not blocked by the collider's tolerance (about 1e-7 here); None: a
    #: thousandth of the default margin (walls 0.2 mm, hook_rigid 2 mm, arm_shelf 40 um)
    skin: float | None = None
    #: SE(3): how much more a rotation costs than a translation moving the agent's points as far,
    #: when a blocked motion is projected (1: the space's own metric; higher keeps the proxy
    #: closer to the device's orientation, at the price of slower convergence in corners)
    rotation_stiffness: float = 1.0

    def __post_init__(self):
        if self.margin is not None and not (self.margin >= 0 and math.isfinite(self.margin)):
            raise ValueError(f"margin must be a non-negative length, got {self.margin}")
        if self.skin is not None and not (self.skin >= 0 and math.isfinite(self.skin)):
            raise ValueError(f"skin must be a non-negative length, got {self.skin}")
        if self.max_travel is not None and not (self.max_travel > 0 and math.isfinite(self.max_travel)):
            raise ValueError(f"max_travel must be a positive length, got {self.max_travel}")
        if int(self.max_searches) < 1 or int(self.bisect_steps) < 0:
            raise ValueError("max_searches must be >= 1 and bisect_steps >= 0")
        if not (self.rotation_stiffness > 0 and math.isfinite(self.rotation_stiffness)):
            raise ValueError(f"rotation_stiffness must be positive, got {self.rotation_stiffness}")
        if not (self.stiffness >= 0 and math.isfinite(self.stiffness)):
            raise ValueError(f"stiffness must be non-negative, got {self.stiffness}")


@dataclass(frozen=True)
class FeedbackResult:
    """One frame's feedback. Arrays are fresh copies: safe to keep."""

    depth: float  # device penetration depth (>= 0; 0 when the device is free)
    #: (3,) world unit vector out of the obstacle: the device's deepest contact's when it
    #: penetrates (moving the agent along it reduces ``depth``), else the contact that blocked the
    #: proxy, else the direction from the nearest obstacle within the margin; zeros when none
    normal: np.ndarray
    distance: float  # proxy's distance to the nearest obstacle if within the margin, else inf
    proxy: np.ndarray  # (dim,) valid configuration following the device
    in_contact: bool  # an obstacle held the proxy back this frame
    #: constraint searches this frame (<= max_searches, or twice that in a frame redone because
    #: its bent edge clipped a corner)
    searches: int
    checks: int  # collision calls this frame (the cost measure)
    #: tangent displacement from the device to the proxy: SE(3) (dx dy dz rx ry rz), translation
    #: and rotation vector in the world frame; joints: proxy - device. A spring's force is
    #: stiffness * pull.
    pull: np.ndarray
    margin: float = math.inf  # the margin ``distance`` is measured within (settings.margin resolved)
    #: the rate ``distance`` grows per unit of tangent motion of the proxy, in ``pull``'s
    #: coordinates (SE(3): ``normal`` and the lever's moment; joints: ``J^T normal`` at the nearest
    #: point): the direction a force field acts along in joint space; zeros beyond the margin
    gradient: np.ndarray | None = None

    def as_dict(self) -> dict:
        return {"depth": self.depth, "normal": self.normal.tolist(), "distance": self.distance,
                "proxy": self.proxy.tolist(), "in_contact": self.in_contact, "searches": self.searches,
                "checks": self.checks, "pull": self.pull.tolist(), "margin": self.margin,
                "gradient": None if self.gradient is None else self.gradient.tolist()}


_SRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_feedback.c")
_MAXDOF = 32  # FB_MAXDOF in _feedback.c
_MAXSEED = 16  # FB_MAXSEED


class _Cfg(ctypes.Structure):
    """``fb_cfg`` in _feedback.c (same field order)."""
    _fields_ = [(n, ctypes.c_int) for n in ("ndof", "nbound", "se3", "quat_adr", "max_searches", "bisect_steps",
                                             "pgs_sweeps", "npair", "nself")] + \
               [(n, ctypes.c_double) for n in ("rot_weight", "substep", "max_travel", "margin", "skin", "touch")] + \
               [(n, ctypes.c_void_p) for n in ("dofs", "bound_qadr", "bound_dof", "bound_lo", "bound_hi", "minv",
                                               "pair_world", "pair_agent", "pair_center", "pair_half", "pair_reach",
                                               "self_a", "self_b", "self_reach", "is_agent", "work")]


class _Memo(ctypes.Structure):
    """``fb_memo`` in _feedback.c: the rows one frame hands the next."""
    _fields_ = [("n", ctypes.c_int32), ("pad", ctypes.c_int32), ("normal", ctypes.c_double * 3),
                ("gap", ctypes.c_double * _MAXSEED), ("rows", ctypes.c_double * (_MAXSEED * _MAXDOF))]


class _Out(ctypes.Structure):
    """``fb_out`` in _feedback.c."""
    _fields_ = [("depth", ctypes.c_double), ("distance", ctypes.c_double), ("normal", ctypes.c_double * 3)] + \
               [(n, ctypes.c_int32) for n in ("in_contact", "searches", "checks", "device_free", "at_device")]


_lib = None


def _load():
    """The compiled step (built at install, else on first use, like the checker's C loop)."""
    global _lib
    if _lib is None:
        from .validity.cloop import _build
        from .validity.clayout import check, read_table
        try:
            lib = ctypes.CDLL(_build(_SRC, "pathmod_feedback"))
        except (OSError, subprocess.SubprocessError) as e:
            raise OSError(f"the feedback step could not be built (it needs a C compiler and the mujoco "
                          f"wheel's headers): {e}") from None
        check(read_table(lib, "pathmod_feedback_layout"), {"fb_cfg": _Cfg, "fb_out": _Out, "fb_memo": _Memo},
              "_feedback.c")
        fn = lib.pathmod_feedback_step
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p] * 11
        _lib = fn
    return _lib


class Feedback:
    """The feedback step of one device loop in one scene (see the module docstring).

    ``start``: where the proxy begins (default: the first device sample if it is valid, else the
    scene's start). Not thread safe: one per device loop.
    """

    def __init__(self, scene, settings: FeedbackSettings | None = None, resolution: float | None = None,
                 start=None):
        self._fn = _load()
        self.scene = scene
        self.settings = s = settings or FeedbackSettings()
        self.space = scene.space
        self.resolution = float(resolution or scene.resolution)
        self.margin = float(s.margin if s.margin is not None else min(scene.thinnest_part, scene.bounding_radius))
        self.max_travel = float(s.max_travel or self.resolution)
        self.skin = float(s.skin if s.skin is not None else 1e-3 * min(scene.thinnest_part, scene.bounding_radius))
        #: obstacles nearer the proxy than this constrain the next frame's first search (25 skins)
        self.touch = 25.0 * self.skin
        self.substep = self.resolution / STRICT_FACTOR  # the strict re-check's spacing
        m = self.model = collision_model(scene)
        self._d, self._dg = mujoco.MjData(m), mujoco.MjData(m)  # checks; the proxy's distances
        self._adr = np.asarray(scene.qpos_adr)
        self._se3 = self.space.kind == "se3"
        agent_bodies = set(scene.agent_bodies.tolist())
        dofs = []
        for j in scene.joint_ids:  # the space's joints, in its order (several agents: one space)
            if m.jnt_bodyid[j] in agent_bodies:
                n = 6 if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE) else 1
                dofs.extend(range(m.jnt_dofadr[j], m.jnt_dofadr[j] + n))
        if len(dofs) > _MAXDOF:
            raise ValueError(f"feedback supports agents with up to {_MAXDOF} degrees of freedom, not {len(dofs)}")
        w = self.space.rotation_weight if self._se3 else 1.0
        lo, hi = np.asarray(self.space.low, float), np.asarray(self.space.high, float)
        self._is_agent = np.isin(m.geom_bodyid, scene.agent_bodies)
        pw, pa, centers, halves = self._pairs()
        sa, sb = self._self_pairs()
        reach = max(self.margin, self.touch)
        # arrays the C step reads; kept as attributes so they live as long as the struct
        self._arrays = a = {
            "dofs": np.asarray(dofs, np.int32),
            "bound_qadr": np.asarray(self._adr[:len(lo)], np.int32),
            "bound_dof": np.arange(len(lo), dtype=np.int32),
            "bound_lo": lo, "bound_hi": hi,
            # the projection's metric (inverse weights): SE(3) rotations cost rotation_stiffness
            # times what the space's distance says, so pushing on an off-centre contact slides the
            # proxy rather than rolling it away from the orientation the operator holds; joints 1
            "minv": (np.array([1, 1, 1] + [1 / (s.rotation_stiffness * w) ** 2] * 3, float) if self._se3
                     else np.ones(len(dofs))),
            "pair_world": pw.astype(np.int32), "pair_agent": pa.astype(np.int32),
            "pair_center": np.ascontiguousarray(centers), "pair_half": np.ascontiguousarray(halves),
            "pair_reach": m.geom_rbound[pa] + reach,
            "self_a": sa.astype(np.int32), "self_b": sb.astype(np.int32),
            "self_reach": m.geom_rbound[sa] + m.geom_rbound[sb] + reach,
            "is_agent": self._is_agent.astype(np.uint8),
            "work": np.zeros(4 * m.nq + 5 * m.nv),
        }
        self._cfg = _Cfg(ndof=len(dofs), nbound=len(lo), se3=int(self._se3),
                         quat_adr=int(self._adr[3]) if self._se3 else 0, max_searches=int(s.max_searches),
                         bisect_steps=int(s.bisect_steps), pgs_sweeps=int(s.pgs_sweeps), npair=len(pw), nself=len(sa),
                         rot_weight=float(w), substep=self.substep, max_travel=self.max_travel, margin=self.margin,
                         skin=self.skin, touch=self.touch,
                         **{k: v.ctypes.data for k, v in a.items()})
        self._out = _Out()
        self._memo = _Memo()
        self._p = m.qpos0.copy()  # proxy, full qpos
        self._g = m.qpos0.copy()  # device, full qpos
        self._pull = np.zeros(len(dofs))
        self._grad = np.zeros(len(dofs))
        # the call's arguments as ctypes objects, made once (converting eleven ints per call costs
        # about 1 us); [6] is at_device, set per frame
        self._args = [ctypes.c_void_p(a) for a in (
            m._address, self._d._address, self._dg._address, ctypes.addressof(self._cfg), self._p.ctypes.data,
            self._g.ctypes.data, 0, ctypes.addressof(self._out), self._pull.ctypes.data,
            ctypes.addressof(self._memo), self._grad.ctypes.data)]
        self._normal = np.ctypeslib.as_array(self._out.normal)  # a view: the result copies it
        a0 = int(self._adr[0])
        contiguous = np.array_equal(self._adr, np.arange(a0, a0 + len(self._adr)))
        self._sel = slice(a0, a0 + len(self._adr)) if contiguous else self._adr  # the agent's qpos
        self._has_proxy = False
        self._at_device = False
        if start is not None:
            self.reset(start)

    def _pairs(self):
        """Agent-world geom pairs that can touch, with the world geoms' boxes (static: only the
        agent moves)."""
        m, d = self.model, self._dg
        mujoco.mj_kinematics(m, d)
        agent, world = np.flatnonzero(self._is_agent), np.flatnonzero(~self._is_agent)
        # the checker's own pairs (validity/pairs.py): contact bits alone also paired a link with
        # its parent body (the Jaco's link_1 and ring_1 with the base, always touching), so the
        # distance read 0 and the proxy was held where the checker says free
        pairs = sorted(allowed_pairs(m, agent, world))
        pa = np.array([a for a, _ in pairs], dtype=int)
        pw = np.array([w for _, w in pairs], dtype=int)
        centers, halves = np.zeros((len(pw), 3)), np.zeros((len(pw), 3))
        for k, g in enumerate(pw):
            R = d.geom_xmat[g].reshape(3, 3)
            with np.errstate(invalid="ignore"):
                centers[k] = d.geom_xpos[g] + R @ m.geom_aabb[g, :3]
                halves[k] = np.abs(R) @ m.geom_aabb[g, 3:]
        halves[~np.isfinite(halves)] = np.inf  # planes, height fields: always candidates
        centers[~np.isfinite(centers)] = 0.0
        return pw, pa, centers, halves

    def _self_pairs(self):
        """The agent's tested self pairs (arm-arm, link-link), read off the collision model (its
        filters leave out the allowed-collision matrix); none when self-collision is off."""
        if self.scene.self_allowed is None:
            return np.zeros(0, int), np.zeros(0, int)
        from .validity.pairs import self_pairs
        pairs = self_pairs(self.model, np.flatnonzero(self._is_agent), self.scene.self_allowed)
        return np.array([a for a, _ in pairs], dtype=int), np.array([b for _, b in pairs], dtype=int)

    # --- public ----------------------------------------------------------------------------
    def reset(self, q=None) -> None:
        """Put the proxy at ``q`` (must be valid); None: forget it (the next sample places it)."""
        if q is None:
            self._has_proxy = self._at_device = False
            self._memo.n = 0
            return
        full = self._full(self._input(q))
        if not self._valid_full(full):
            raise ValueError("the proxy must start at a valid configuration")
        self._p[:] = full
        self._has_proxy, self._at_device = True, False
        self._memo.n = 0  # its rows belong to the old proxy

    @property
    def proxy(self) -> np.ndarray | None:
        return self._p[self._adr].copy() if self._has_proxy else None

    def step(self, q) -> FeedbackResult:
        """One device sample -> this frame's feedback (see ``FeedbackResult``)."""
        q = self._input(q)
        self._g[self._adr] = q
        if not self._has_proxy:
            self._place_proxy()
        args = self._args
        args[6].value = 1 if self._at_device else None
        self._fn(*args)
        o = self._out
        self._at_device = bool(o.at_device)
        # the dataclass's generated __init__ (a frozen one sets each field through
        # object.__setattr__) costs more than the rest of the Python side of a frame
        r = object.__new__(FeedbackResult)
        r.__dict__.update(depth=o.depth, normal=self._normal.copy(), distance=o.distance,
                          proxy=self._p[self._sel].copy(), in_contact=bool(o.in_contact), searches=o.searches,
                          checks=o.checks, pull=self._pull.copy(), margin=self.margin, gradient=self._grad.copy())
        return r

    # --- helpers ------------------------------------------------------------------------------
    def _input(self, q) -> np.ndarray:
        q = np.array(q, dtype=np.float64)  # a copy: the caller's array is never changed
        if q.shape != (self.space.dim,):
            raise ValueError(f"expected a configuration of dimension {self.space.dim}, got shape {q.shape}")
        vals = q.tolist()
        if not all(map(math.isfinite, vals)):
            raise ValueError("configuration has NaN or infinite coordinates")
        if self._se3:  # unit quaternion, w >= 0 (the space's normalize, without numpy's fixed costs)
            w, x, y, z = vals[3:]
            n = math.sqrt(w * w + x * x + y * y + z * z)
            if n < 1e-12:
                raise ValueError("zero quaternion")
            n = -n if w < 0 else n
            q[3:] = (w / n, x / n, y / n, z / n)
        return q

    def _full(self, q) -> np.ndarray:
        full = self.model.qpos0.copy()  # the collision model's qpos0 is the reference pose
        full[self._adr] = q
        return full

    def _valid_full(self, full) -> bool:
        lo, hi = self.space.low, self.space.high
        x = full[self._adr[:len(lo)]]
        if not (np.all(x >= lo) and np.all(x <= hi)):
            return False
        d = self._d
        d.qpos[:] = full
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_collision(self.model, d)
        return d.ncon == 0

    def _place_proxy(self) -> None:
        """The first sample: the proxy starts at the device if it is valid, else at the scene's start."""
        if self._valid_full(self._g):
            self._p[:] = self._g
        elif self.scene.start is not None and self._valid_full(self._full(self.scene.start)):
            self._p[:] = self._full(self.scene.start)
        else:
            raise ValueError("the first device sample is in collision and the scene has no valid start: "
                             "the proxy needs a valid configuration to begin from")
        self._has_proxy, self._at_device = True, False
        self._memo.n = 0
