"""A scene: an MJCF world plus the name of the moving body (the agent) and a query.

The agent's joints define the configuration space: one free joint gives SE(3); hinge and slide
joints give a bounded joint space with the model's limits. Everything else in the model is the
world (obstacles).

A scene may carry its query and bounds inside the MJCF, in a ``<custom>`` block, so an exported
file is self-contained::

    <custom>
      <text name="pathmod_agent" data="agent"/>
      <numeric name="pathmod_bounds" data="xmin ymin zmin xmax ymax zmax"/>
      <numeric name="pathmod_start" data="x y z qw qx qy qz"/>
      <numeric name="pathmod_goal" data="x y z qw qx qy qz"/>
      <numeric name="pathmod_resolution" data="0.05"/>
      <text name="pathmod_checker" data="fcl"/>
    </custom>

Without ``pathmod_bounds``, SE(3) bounds are the obstacles' bounding box grown by the agent's
bounding radius, and ``Scene.covering(path)`` grows them further to contain a given path.

Default checking resolution (docs/validity.md): a quarter of the thinnest part in the scene
(world obstacle or agent geom; a mesh's thickness is measured by ray casting, and zero-thickness
surfaces are skipped), capped at 1% of the space's extent. Because the SE(3) rotation
weight is the agent's bounding radius, a motion of length ``r`` moves no point of the agent more
than ``r``; with consecutive checked states at most a quarter of the thinnest part apart, an agent
part cannot pass through an obstacle between two checks (that needs a displacement of at least
the obstacle's plus the part's thickness).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable

import mujoco
import numpy as np

from .path import Path, validate_states
from .space import JointSpace, SE3Space, Space


class SceneError(ValueError):
    """A scene that cannot be loaded or does not define a usable agent."""


def _custom_numeric(m: mujoco.MjModel, name: str) -> np.ndarray | None:
    try:
        return np.array(m.numeric(name).data, dtype=float)
    except (KeyError, IndexError, ValueError):
        return None


def _custom_text(m: mujoco.MjModel, name: str) -> str | None:
    # MjModel has no named accessor for <text>: find it through the names table
    for i in range(m.ntext):
        adr = m.name_textadr[i]
        if m.names[adr:].split(b"\0", 1)[0].decode() == name:
            a, n = m.text_adr[i], m.text_size[i]
            return m.text_data[a:a + n].split(b"\0", 1)[0].decode().strip() or None
    return None


def _geom_thickness(m: mujoco.MjModel, g: int) -> float:
    """Smallest full dimension of a geom (inf for planes and height fields: half-spaces)."""
    t, size = int(m.geom_type[g]), m.geom_size[g]
    G = mujoco.mjtGeom
    if t in (int(G.mjGEOM_PLANE), int(G.mjGEOM_HFIELD)):
        return math.inf
    if t in (int(G.mjGEOM_SPHERE), int(G.mjGEOM_CAPSULE), int(G.mjGEOM_CYLINDER)):
        return 2.0 * float(size[0])
    if t in (int(G.mjGEOM_BOX), int(G.mjGEOM_ELLIPSOID)):
        return 2.0 * float(np.min(size[:3]))
    if t == int(G.mjGEOM_MESH):
        # a mesh's box says little (flat panels, L-shaped walls): measure it (0 = a surface)
        from .meshes import mesh_thickness
        mid = int(m.geom_dataid[g])
        va, vn, fa, fn = m.mesh_vertadr[mid], m.mesh_vertnum[mid], m.mesh_faceadr[mid], m.mesh_facenum[mid]
        return mesh_thickness(m.mesh_vert[va:va + vn], m.mesh_face[fa:fa + fn])
    # anything else: the smallest side of its local bounding box
    return 2.0 * float(np.min(m.geom_aabb[g, 3:]))


@dataclass
class Scene:
    """Everything needed to check and repair paths in one world."""

    name: str
    xml: str
    agent: str
    start: np.ndarray | None = None
    goal: np.ndarray | None = None
    bounds: np.ndarray | None = None  # SE(3) only: (xmin, ymin, zmin, xmax, ymax, zmax)
    resolution_override: float | None = None
    original_factory: Callable[["Scene"], np.ndarray] | None = None
    description: str = ""
    paper: dict = field(default_factory=dict)  # the paper's table for this scene, if any
    source: str | None = None  # file the scene came from, if any
    #: "fcl" when the MJCF says so (pathmod_checker) or has a non-convex colliding mesh (MuJoCo
    #: collides a mesh as its convex hull), else "mujoco"
    default_checker: str = "mujoco"

    def __post_init__(self):
        m = self.model
        try:
            self.agent_body = m.body(self.agent).id
        except KeyError:
            raise SceneError(f"scene {self.name!r} has no body named {self.agent!r}") from None
        if self.agent_body == 0:
            raise SceneError("the agent cannot be the world body")
        # the agent: its body and every descendant
        bodies = {self.agent_body}
        for b in range(m.nbody):
            p = b
            while p > 0 and p not in bodies:
                p = m.body_parentid[p]
            if p in bodies:
                bodies.add(b)
        self.agent_bodies = np.array(sorted(bodies))
        self.agent_geoms = np.flatnonzero(np.isin(m.geom_bodyid, self.agent_bodies))
        if len(self.agent_geoms) == 0:
            raise SceneError(f"agent {self.agent!r} has no geoms to collide with")
        joints = [j for j in range(m.njnt) if m.jnt_bodyid[j] in bodies]
        if not joints:
            raise SceneError(f"agent {self.agent!r} has no joints: it cannot move")
        types = [int(m.jnt_type[j]) for j in joints]
        J = mujoco.mjtJoint
        if types[0] == int(J.mjJNT_FREE) and len(joints) == 1:
            self.qpos_adr = np.arange(m.jnt_qposadr[joints[0]], m.jnt_qposadr[joints[0]] + 7)
            self.space: Space = SE3Space(*self._se3_bounds(), rotation_weight=self.bounding_radius)
        elif all(t in (int(J.mjJNT_HINGE), int(J.mjJNT_SLIDE)) for t in types):
            self.qpos_adr = np.array([m.jnt_qposadr[j] for j in joints])
            lo, hi = [], []
            for j in joints:
                if m.jnt_limited[j]:
                    lo.append(m.jnt_range[j, 0]); hi.append(m.jnt_range[j, 1])
                elif int(m.jnt_type[j]) == int(J.mjJNT_HINGE):
                    lo.append(-math.pi); hi.append(math.pi)
                else:
                    raise SceneError(f"slide joint {m.joint(j).name!r} has no range: limit it")
            self.space = JointSpace(tuple(lo), tuple(hi), tuple(m.joint(j).name for j in joints))
        else:
            raise SceneError("agent joints must be one free joint, or hinge and slide joints only")
        d = self.space.dim
        for attr in ("start", "goal"):
            v = getattr(self, attr)
            if v is not None:
                v = validate_states(np.asarray(v, float).reshape(1, -1), d)[0]
                setattr(self, attr, self.space.normalize(v))

    # --- construction ----------------------------------------------------------------
    @classmethod
    def from_xml(cls, xml: str, name: str = "scene", agent: str | None = None, source: str | None = None,
                 **kw) -> "Scene":
        try:
            m = mujoco.MjModel.from_xml_string(xml)
        except Exception as e:
            raise SceneError(f"cannot load MJCF {source or name}: {e}") from None
        agent = agent or _custom_text(m, "pathmod_agent") or _only_free_body(m)
        kw.setdefault("start", _custom_numeric(m, "pathmod_start"))
        kw.setdefault("goal", _custom_numeric(m, "pathmod_goal"))
        kw.setdefault("bounds", _custom_numeric(m, "pathmod_bounds"))
        kw.setdefault("default_checker", _custom_text(m, "pathmod_checker") or _default_checker(m))
        res = _custom_numeric(m, "pathmod_resolution")
        if res is not None and res.size:
            kw.setdefault("resolution_override", float(res[0]))
        s = cls(name=name, xml=xml, agent=agent, source=source, **kw)
        s.__dict__["model"] = m
        return s

    @classmethod
    def from_file(cls, filename: str, agent: str | None = None) -> "Scene":
        import os
        if not os.path.isfile(filename):
            raise SceneError(f"no such scene file: {filename}")
        try:
            m = mujoco.MjModel.from_xml_path(filename)
        except Exception as e:
            raise SceneError(f"cannot load MJCF {filename}: {e}") from None
        # keep a self-contained copy (includes and assets resolved by MuJoCo's own writer)
        import tempfile
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "scene.xml")
            mujoco.mj_saveLastXML(out, m)
            with open(out) as f:
                xml = f.read()
        name = os.path.splitext(os.path.basename(filename))[0]
        return cls.from_xml(xml, name=name, agent=agent, source=filename)

    @cached_property
    def model(self) -> mujoco.MjModel:
        try:
            return mujoco.MjModel.from_xml_string(self.xml)
        except Exception as e:
            raise SceneError(f"cannot load MJCF for {self.name}: {e}") from None

    # --- geometry facts --------------------------------------------------------------
    def _kinematics_at(self, qpos: np.ndarray | None = None) -> mujoco.MjData:
        d = mujoco.MjData(self.model)
        if qpos is not None:
            d.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, d)
        return d

    @cached_property
    def bounding_radius(self) -> float:
        """Largest distance from the agent's root frame to any point of its geoms."""
        m, d = self.model, self._kinematics_at()
        root = d.xpos[self.agent_body]
        return float(max(np.linalg.norm(d.geom_xpos[g] - root) + m.geom_rbound[g] for g in self.agent_geoms))

    def world_aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box around every finite world geom."""
        m, d = self.model, self._kinematics_at()
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for g in range(m.ngeom):
            if g in self.agent_geoms or int(m.geom_type[g]) in (int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_HFIELD)):
                continue
            c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
            R = d.geom_xmat[g].reshape(3, 3)
            center = d.geom_xpos[g] + R @ c
            half = np.abs(R) @ h
            lo, hi = np.minimum(lo, center - half), np.maximum(hi, center + half)
        if not np.all(np.isfinite(lo)):
            lo, hi = -np.ones(3), np.ones(3)
        return lo, hi

    def covering(self, states) -> "Scene":
        """This scene, with SE(3) bounds grown to contain ``states`` when the MJCF gives none.

        Why: without explicit bounds they come from the obstacles' box, but an operator's path
        defines the workspace as much as the obstacles do; its nodes must not turn invalid just
        for leaving that box. Scenes with explicit bounds (all built-ins) are returned unchanged.
        """
        q = np.asarray(states, float)
        if self.space.kind != "se3" or self.bounds is not None or q.ndim != 2 or len(q) == 0:
            return self
        p = q[:, :3][np.all(np.isfinite(q[:, :3]), axis=1)]
        if len(p) == 0:
            return self
        lo, hi = np.asarray(self.space.low), np.asarray(self.space.high)
        r = self.bounding_radius
        nlo, nhi = np.minimum(lo, p.min(0) - r), np.maximum(hi, p.max(0) + r)
        if np.array_equal(nlo, lo) and np.array_equal(nhi, hi):
            return self
        import dataclasses
        grown = dataclasses.replace(self, bounds=np.concatenate([nlo, nhi]))
        grown.bounds_from = "model and path"
        return grown

    #: where the SE(3) bounds came from: "mjcf" (pathmod_bounds or the .cfg), "model" (the
    #: obstacles' box plus the agent's radius), or "model and path" (grown by ``covering``)
    bounds_from = "mjcf"

    def _se3_bounds(self):
        if self.bounds is not None:
            b = np.asarray(self.bounds, float)
            if b.shape != (6,):
                raise SceneError("pathmod_bounds must have 6 numbers: xmin ymin zmin xmax ymax zmax")
            return tuple(b[:3]), tuple(b[3:])
        lo, hi = self.world_aabb()
        r = self.bounding_radius
        self.bounds_from = "model"
        return tuple(lo - r), tuple(hi + r)

    @cached_property
    def thinnest_part(self) -> float:
        """Thinnest geom (inf if none is finite). Zero-thickness surfaces are skipped: crossing a
        surface between two checks needs a displacement of at least the agent part's own
        thickness, which the minimum still covers."""
        m = self.model
        ts = [t for t in (_geom_thickness(m, g) for g in range(m.ngeom)) if t > 0]
        return min(ts) if ts else math.inf

    @property
    def resolution(self) -> float:
        """Default edge-checking resolution (see the module docstring for the rule)."""
        if self.resolution_override:
            return self.resolution_override
        t = self.thinnest_part
        cap = 0.01 * self.space.extent
        return float(min(cap, t / 4.0)) if math.isfinite(t) else float(cap)

    # --- checkers and paths ----------------------------------------------------------
    def checker(self, kind: str | None = None, resolution: float | None = None, **kw):
        """A validity checker of ``kind`` (default: ``default_checker``) at ``resolution``."""
        from .validity import make_checker
        return make_checker(kind or self.default_checker, self, resolution or self.resolution, **kw)

    def original_path(self) -> Path:
        if self.original_factory is None:
            raise SceneError(f"scene {self.name!r} has no original path")
        return Path(self.original_factory(self), self.space, {"scene": self.name, "kind": "original"})

    def full_qpos(self, q: np.ndarray) -> np.ndarray:
        qpos = self.model.qpos0.copy()
        qpos[self.qpos_adr] = q
        return qpos


def _default_checker(m: mujoco.MjModel) -> str:
    """"fcl" when a colliding mesh is not convex (MuJoCo would see its convex hull), else "mujoco"."""
    from .meshes import mesh_is_convex
    for g in range(m.ngeom):
        if (int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_MESH) and (m.geom_contype[g] or m.geom_conaffinity[g])
                and not mesh_is_convex(m, int(m.geom_dataid[g]))):
            return "fcl"
    return "mujoco"


def _only_free_body(m: mujoco.MjModel) -> str:
    free = [m.body(m.jnt_bodyid[j]).name for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    if len(free) != 1:
        raise SceneError(f"name the agent body with --agent: the model has {len(free)} free bodies")
    return free[0]
