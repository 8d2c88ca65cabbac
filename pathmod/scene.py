"""A scene: an MJCF world plus the name of the moving body (the agent) and a query.

(About 680 lines: the Scene reads its agents, joints, keyframe, bounds and query from one model,
and its scene references name them; the loaders are scenes/, the resolution rule resolution.py.)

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

Loading keeps the file's own folder: ``Scene.from_file`` parses with ``MjSpec.from_file`` on the
absolute path, so relative ``meshdir``, textures and ``<include>`` resolve against the file, not
the working directory, and ``<custom>`` values come from the compiled model at full precision.
Checkers get copies of that same spec or model (``scene.spec()``, ``scene.model``), never a
re-written text. URDF files go through MuJoCo's own URDF compiler (``scenes.urdf``, from ``load_scene``).

Default checking resolution: ``pathmod.resolution`` (the rule, and what set it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable

import mujoco
import numpy as np

from .errors import SceneError
from .path import Path, validate_states
from .space import JointSpace, SE3Space, Space


def scene_reference(name: str, agent=None, **options) -> str:
    """A scene and its options as one string, what crosses the wire (a device's info, a repair
    request's ``scene``): ``NAME`` alone, or ``NAME?agent=A,B&joints=J1,J2&keyframe=K&self_collision=off``
    (docs/protocol.md). ``parse_reference`` reads it back; ``load_scene`` takes either."""
    parts = []
    agents = [agent] if isinstance(agent, str) else list(agent or ())
    if agents:
        parts.append("agent=" + ",".join(agents))
    if options.get("joints"):
        parts.append("joints=" + ",".join(options["joints"]))
    if options.get("keyframe") is not None:
        parts.append(f"keyframe={options['keyframe']}")
    if options.get("self_collision") is False:
        parts.append("self_collision=off")
    for p in parts:
        if any(c in p.split("=", 1)[1] for c in "?&="):
            raise SceneError(f"a scene reference cannot carry {p!r}: names with ?, & or = are not supported")
    return name + ("?" + "&".join(parts) if parts else "")


def parse_reference(ref: str) -> tuple[str, tuple | None, dict]:
    """(name, agents or None, options) of a ``scene_reference`` string; SceneError if malformed."""
    name, sep, query = ref.partition("?")
    agents, options = None, {}
    if not sep:
        return name, None, options
    for item in query.split("&"):
        key, eq, value = item.partition("=")
        if not eq or not value:
            raise SceneError(f"scene reference {ref!r}: expected KEY=VALUE, got {item!r}")
        if key == "agent":
            agents = tuple(value.split(","))
        elif key == "joints":
            options["joints"] = tuple(value.split(","))
        elif key == "keyframe":
            options["keyframe"] = value
        elif key == "self_collision" and value in ("on", "off"):
            options["self_collision"] = value == "on"
        else:
            raise SceneError(f"scene reference {ref!r}: unknown option {item!r} (agent, joints, keyframe, "
                             "self_collision=on|off)")
    return name, agents, options


def scene_name(path: str) -> str:
    """A scene file's name: its file name without the extension."""
    import os
    return os.path.splitext(os.path.basename(path))[0]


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
    #: the MJCF's pathmod_checker if any; "mujoco" for a jointed robot (MuJoCo's semantics: each
    #: mesh as its convex hull, world meshes far from convex as convex parts: ``pathmod.convex``);
    #: "fcl" for a free body when a colliding mesh is not convex; else "mujoco"
    #: (``_default_checker``; ``checker_reason`` says which)
    default_checker: str = "mujoco"
    #: the parsed MJCF (its own folder set) that ``spec()`` copies; None: parse ``xml``
    spec_template: object = field(default=None, repr=False, compare=False)
    #: the compiled model, when the constructor has it already
    compiled: object = field(default=None, repr=False, compare=False)
    #: test the agent's self pairs (jointed agents; docs/validity.md): never off by default
    self_collision: bool = True
    #: an SRDF whose <disable_collisions> pairs are allowed to touch (validity.acm)
    srdf: str | None = None
    #: (body, body) name pairs allowed to touch (``--allow-pair``)
    allow_pairs: tuple = ()
    #: the reference pose: a keyframe's name or index; None: the model's first keyframe, else qpos0
    keyframe: object = None
    #: every agent body (``--agent`` repeated), ``agent`` first: their joints, in model order,
    #: make one space, and pairs between them are self pairs; () : ``agent`` alone
    agents: tuple = ()
    #: a planning group: only these joints of the agents (``--joints``); (): all of them
    joints: tuple = ()
    #: how the agent was chosen: "given", "mjcf" (pathmod_agent) or "default" (the only candidate)
    agent_from: str = "given"
    #: an explicit reference pose (a full qpos, e.g. from a path file's metadata) and what it was;
    #: None: ``keyframe``'s rule
    reference: object = None
    reference_label: str = "given"

    def __post_init__(self):
        m = self.model
        self.allow_pairs = tuple(tuple(p) for p in self.allow_pairs)
        self._reference()  # a bad --keyframe is an error before anything else
        # ``agents`` holds ``agent`` (from_xml puts both); an ``agent`` outside it replaces them
        # all (dataclasses.replace(scene, agent=...) means another agent, not one more)
        names = tuple(self.agents) if self.agent in tuple(self.agents) else (self.agent,)
        if len(set(names)) != len(names):
            raise SceneError(f"an agent is named twice: {', '.join(names)}")
        self.agent, self.agents = names[0], names
        roots = []
        for a in names:
            try:
                b = m.body(a).id
            except KeyError:
                raise SceneError(f"scene {self.name!r} has no body named {a!r}") from None
            if b == 0:
                raise SceneError("the agent cannot be the world body")
            roots.append(b)
        self.agent_body = roots[0]
        self.agent_roots = np.array(roots)
        # the agent: each named body and every descendant
        bodies = set(roots)
        for b in range(m.nbody):
            p = b
            while p > 0 and p not in bodies:
                p = m.body_parentid[p]
            if p in bodies:
                bodies.add(b)
        for a, b in zip(names, roots):  # one agent inside another would move twice
            p = int(m.body_parentid[b])
            while p > 0:
                if p in roots:
                    raise SceneError(f"agent {a!r} is inside agent {m.body(p).name!r}: name only the outer one")
                p = int(m.body_parentid[p])
        self.agent_bodies = np.array(sorted(bodies))
        self.agent_geoms = np.flatnonzero(np.isin(m.geom_bodyid, self.agent_bodies))
        if len(self.agent_geoms) == 0:
            raise SceneError(f"agent {self.agent!r} has no geoms to collide with")
        joints = [j for j in range(m.njnt) if m.jnt_bodyid[j] in bodies]  # model order
        if self.joints:  # a planning group: the other joints stay at the reference pose
            self.joints = tuple(self.joints)
            known = {m.joint(j).name: j for j in joints}
            bad = [n for n in self.joints if n not in known]
            if bad:
                raise SceneError(f"--joints: {bad[0]!r} is not a joint of the agent (its joints: "
                                 f"{', '.join(list(known)[:12])}{', ...' if len(known) > 12 else ''})")
            joints = [j for j in joints if m.joint(j).name in set(self.joints)]
        self.joint_ids = np.array(joints, dtype=int)
        if not joints:
            raise SceneError(f"agent {self.agent!r} has no joints: it cannot move")
        if len(names) > 1 and any(int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE) for j in joints):
            raise SceneError("several agents make one joint space: each must be jointed (hinge and slide joints), "
                             "not a free body")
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
                 spec=None, model=None, **kw) -> "Scene":
        """A scene from MJCF text (``spec``: that text already parsed, its folder set; ``model``: that
        text compiled, e.g. from a cache: then the text is parsed only if a checker needs its spec)."""
        try:
            if model is not None:
                m = model
            else:
                spec = spec if spec is not None else mujoco.MjSpec.from_string(xml)
                m = spec.copy().compile()  # the template stays uncompiled for checkers to copy
        except Exception as e:
            raise SceneError(f"cannot load MJCF {source or name}: {e}") from None
        if isinstance(agent, (list, tuple)):  # several agents (--agent repeated)
            agent = tuple(agent)
            if len(agent) > 1:
                kw.setdefault("agents", agent)
            agent = agent[0] if agent else None
        if agent:
            kw.setdefault("agent_from", "given")
        elif _custom_text(m, "pathmod_agent"):
            agent = _custom_text(m, "pathmod_agent")
            kw.setdefault("agent_from", "mjcf")
        else:
            agent = _default_agent(m)
            kw.setdefault("agent_from", "default")
        kw.setdefault("start", _custom_numeric(m, "pathmod_start"))
        kw.setdefault("goal", _custom_numeric(m, "pathmod_goal"))
        kw.setdefault("bounds", _custom_numeric(m, "pathmod_bounds"))
        given = kw.pop("default_checker", None) or _custom_text(m, "pathmod_checker")
        res = _custom_numeric(m, "pathmod_resolution")
        if res is not None and res.size:
            kw.setdefault("resolution_override", float(res[0]))
        scene = cls(name=name, xml=xml, agent=agent, source=source, spec_template=spec, compiled=m,
                    default_checker=given or "mujoco", **kw)
        if given:
            scene.checker_reason = "the scene names it (pathmod_checker)"
        else:
            scene.default_checker, scene.checker_reason = _default_checker(scene)
        return scene

    @classmethod
    def from_file(cls, filename: str, agent: str | None = None, **kw) -> "Scene":
        """An MJCF file, loaded against its own folder whatever the working directory. (A URDF
        needs preparing first: ``pathmod.scenes.load_scene`` does that, scenes/urdf.py; this
        module stays below scenes/ and never imports it.)"""
        import os
        if not os.path.isfile(filename):
            raise SceneError(f"no such scene file: {filename}")
        path = os.path.abspath(filename)
        if path.lower().endswith(".urdf"):
            raise SceneError(f"{filename} is a URDF: load it with pathmod.scenes.load_scene")
        try:
            with open(path, encoding="utf-8") as f:
                xml = f.read()
            spec = mujoco.MjSpec.from_file(path)
        except Exception as e:
            _refuse_urdf_include(filename, xml if "xml" in locals() else "")
            raise SceneError(f"cannot load MJCF {filename}: {e}") from None
        return cls.from_xml(xml, name=scene_name(path), agent=agent, source=path, spec=spec, **kw)

    def spec(self) -> mujoco.MjSpec:
        """A fresh copy of the scene's MjSpec (compiles to ``model``, assets from the scene's folder)."""
        if self.spec_template is not None:
            return self.spec_template.copy()
        return mujoco.MjSpec.from_string(self.xml)

    @cached_property
    def model(self) -> mujoco.MjModel:
        if self.compiled is not None:
            return self.compiled
        try:
            return self.spec().compile()
        except Exception as e:
            raise SceneError(f"cannot load MJCF for {self.name}: {e}") from None

    # --- geometry facts --------------------------------------------------------------
    def _reference(self) -> tuple[np.ndarray, str]:
        m = self.model
        if self.reference is not None:
            r = np.asarray(self.reference, float)
            if r.shape != (m.nq,) or not np.isfinite(r).all():
                raise SceneError(f"the reference pose must be {m.nq} finite numbers (the model's qpos), got shape {r.shape}")
            return r.copy(), self.reference_label
        k = self.keyframe
        if k is None:
            if m.nkey == 0:
                return m.qpos0.copy(), "qpos0 (the model has no keyframe)"
            k = 0
        if isinstance(k, str) and not k.lstrip("-").isdigit():
            try:
                k = m.key(k).id
            except KeyError:
                names = [m.key(i).name for i in range(m.nkey)]
                raise SceneError(f"no keyframe named {self.keyframe!r} (the model has "
                                 + (", ".join(repr(n) for n in names) if names else "none") + ")") from None
        k = int(k)
        if not 0 <= k < m.nkey:
            raise SceneError(f"keyframe {k} does not exist (the model has {m.nkey})")
        name = m.key(k).name
        label = f"keyframe {k}" + (f" {name!r}" if name else "")
        if self.keyframe is None:
            label += f" (the model's first of {m.nkey})"
        return np.array(m.key_qpos[k], float), label

    @cached_property
    def reference_qpos(self) -> np.ndarray:
        """The full qpos where everything outside the space stays: the keyframe (``keyframe``;
        default the model's first) or qpos0. A new array each time is not needed: do not write."""
        return self._reference()[0]

    @property
    def ref(self) -> str:
        """The scene reference that loads this scene again (``scene_reference``): the name
        and the options that made it, what a device announces and a repair request names."""
        agents = self.agents if self.agent_from == "given" else None
        return scene_reference(self.name, agents, joints=self.joints, keyframe=self.keyframe,
                               self_collision=self.self_collision)

    @property
    def agent_text(self) -> str:
        """``agent: fr3_link1 (the only movable part; 9 joints)``: which agent is used and why."""
        names = ", ".join(self.agents)
        dim = f"{self.space.dim}-D {'SE(3)' if self.space.kind == 'se3' else 'joint space'}"
        why = {"default": "the only movable part", "mjcf": "the model's pathmod_agent"}.get(self.agent_from, "given")
        group = f", joints {', '.join(self.joints)}" if self.joints else ""
        return f"agent{'s' if len(self.agents) > 1 else ''}: {names} ({why}; {dim}{group})"

    @property
    def reference_text(self) -> str:
        """``reference pose: keyframe 0 'home' (the model's first of 2)``: which pose is used."""
        return f"reference pose: {self._reference()[1]}"

    @cached_property
    def allowed_collisions(self):
        """The agent's allowed-collision matrix (``validity.acm``), None when self-collision is
        not checked."""
        if not self.self_collision:
            return None
        from .validity.acm import allowed_collisions
        return allowed_collisions(self, self.srdf, self.allow_pairs)

    @property
    def self_allowed(self):
        """Body pairs allowed to touch (lower id first), or None: self pairs are not tested."""
        acm = self.allowed_collisions
        return None if acm is None else acm.allowed

    def self_collision_text(self) -> str | None:
        """The one line ``check`` and ``repair`` print about self pairs (None: a rigid agent)."""
        acm = self.allowed_collisions
        if acm is None:
            return "self pairs: not checked (--no-self-collision)" if len(self.agent_bodies) > 1 else None
        return acm.text() if acm.candidates else None

    def _kinematics_at(self, qpos: np.ndarray | None = None) -> mujoco.MjData:
        d = mujoco.MjData(self.model)
        d.qpos[:] = self.reference_qpos if qpos is None else qpos
        mujoco.mj_kinematics(self.model, d)
        return d

    @cached_property
    def bounding_radius(self) -> float:
        """Largest distance from the agent's root frame to any point of its geoms (several agents:
        the largest of each from its own root)."""
        m, d = self.model, self._kinematics_at()
        best = 0.0
        for r in self.agent_roots:
            sub = [g for g in self.agent_geoms if _inside(m, int(m.geom_bodyid[g]), int(r))]
            root = d.xpos[r]
            best = max([best] + [float(np.linalg.norm(d.geom_xpos[g] - root) + m.geom_rbound[g]) for g in sub])
        return best

    @cached_property
    def agent_points(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(points (n, 3), radii (n,)) in the agent root's frame whose balls cover every agent
        geom and its contact margin: a mesh by its convex hull's vertices, any other geom by its
        bounding sphere. What ``sweep.MotionBound`` needs to bound how far the agent's points
        travel about a given axis; None unless the agent has one root."""
        if len(self.agent_roots) != 1:
            return None
        m, d = self.model, self._kinematics_at()
        r = int(self.agent_roots[0])
        root, rot = d.xpos[r], d.xmat[r].reshape(3, 3)
        pts, rad = [], []
        for g in self.agent_geoms:
            g = int(g)
            if not _inside(m, int(m.geom_bodyid[g]), r):
                continue
            v, rho = _geom_points(m, g)
            world = d.geom_xpos[g] + v @ d.geom_xmat[g].reshape(3, 3).T
            pts.append((world - root) @ rot)
            rad.append(np.full(len(v), rho + float(m.geom_margin[g])))
        if not pts:
            return None
        return np.vstack(pts), np.concatenate(rad)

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

    #: why ``default_checker`` is what it is (printed by check and repair)
    checker_reason = "the default"

    @cached_property
    def convex(self):
        """``pathmod.convex.decomposition`` for a jointed robot (None otherwise, or when no world
        mesh is far from convex): the parts, and the meshes left as hulls with why. Computed once
        (and cached on disk by content; CoACD under its time cap)."""
        if self.space.kind != "joints":
            return None
        from .convex import decomposition
        return decomposition(self)

    @cached_property
    def convex_world(self):
        """``pathmod.convex.decomposed_model`` for a jointed robot (None otherwise, or when no
        world mesh got parts): what the MuJoCo checker collides instead of the world meshes'
        hulls."""
        return None if self.convex is None else self.convex.as_tuple()

    @property
    def undecomposed(self) -> list:
        """The world meshes far from convex that got no parts (``WorldMesh.left`` says why)."""
        return [] if self.convex is None else self.convex.undecomposed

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
    def resolution_rule(self):
        """The default resolution and what set it (``pathmod.resolution``); computed on first use
        only, so a scene used at a given resolution never measures its meshes."""
        from .resolution import ResolutionRule, resolution_rule
        if self.resolution_override:
            return ResolutionRule(float(self.resolution_override), "given")
        return resolution_rule(self)

    @cached_property
    def lever(self) -> float:
        """``resolution.lever``: how far an agent point moves at most per unit of space distance
        (cached: on an arm it walks every agent geom up every joint's chain, 3 ms on the pusher)."""
        from .resolution import lever
        return lever(self)

    @property
    def thinnest_part(self) -> float:
        """Thinnest part that can touch (inf if none is finite): the rule's ``t``."""
        from .resolution import resolution_rule
        return resolution_rule(self).thickness if self.resolution_override else self.resolution_rule.thickness

    @property
    def resolution(self) -> float:
        """Default edge-checking resolution (``pathmod.resolution``)."""
        return self.resolution_rule.resolution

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
        qpos = self.reference_qpos.copy()
        qpos[self.qpos_adr] = q
        return qpos


def _default_checker(scene: Scene) -> tuple[str, str]:
    """(checker kind, why). A jointed robot: "mujoco", MuJoCo's semantics in the C loop (its link
    meshes as convex hulls, which contain them: conservative; world meshes far from convex as
    convex parts, ``pathmod.convex``): FCL on exact link triangles cost 64x more per check on
    the FR3 (128 against 2.0 us), the 100-300x slower repairs of issue 18; "fcl" when such a
    world mesh got no parts (CoACD out of time, failed, not installed). A free body: "fcl"
    when a colliding mesh is not convex (MuJoCo would see its hull: a hole would be solid), else
    "mujoco"."""
    if scene.space.kind == "joints":
        left = scene.undecomposed
        if left:  # its hull would be solid where the mesh is open (a bin): the triangles instead
            w = left[0]
            return "fcl", (f"world mesh {w.name} is far from convex (its hull {w.hull_ratio:.1f}x its volume) and got "
                           f"no convex parts: {w.left}; FCL checks its triangles")
        return "mujoco", "a jointed robot: MuJoCo's semantics (each mesh as MuJoCo compiles it, its convex hull)"
    g = nonconvex_mesh(scene.model)
    if g is not None:
        return "fcl", f"mesh {scene.model.geom(g).name or g} is not convex (MuJoCo would collide its convex hull)"
    return "mujoco", "no mesh that is not convex: MuJoCo's collision is exact here"


def nonconvex_mesh(m: mujoco.MjModel) -> int | None:
    """The first colliding mesh geom that is not convex (MuJoCo sees its hull instead), or None."""
    from .meshes import mesh_is_convex
    for g in range(m.ngeom):
        if (int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_MESH) and (m.geom_contype[g] or m.geom_conaffinity[g])
                and not mesh_is_convex(m, int(m.geom_dataid[g]))):
            return g
    return None


def _refuse_urdf_include(filename: str, xml: str) -> None:
    """A SceneError naming the supported way when an MJCF that failed to load ``<include>``s a
    URDF (``<include>`` pastes MJCF text; a URDF is not MJCF: MuJoCo says "unrecognized element")."""
    import re
    for inc in re.findall(r"<include\s+file\s*=\s*[\"']([^\"']+\.urdf)[\"']", xml, re.I):
        raise SceneError(f"{filename} includes the URDF {inc}: <include> pastes MJCF text and a URDF is not MJCF; "
                         f"export it (pathmod scenes export {inc} DIR) and <attach> the MJCF it writes "
                         "(docs/scenes.md, 'A robot in a cell'), or add the obstacles to the URDF as fixed links")


def _geom_points(m: mujoco.MjModel, g: int) -> tuple[np.ndarray, float]:
    """Points in geom ``g``'s frame and one radius whose balls' hull holds the geom: a mesh's
    hull vertices, a box's (or a cylinder's or an ellipsoid's box's) corners, a capsule's two
    end centres with its radius; else its centre with MuJoCo's bounding radius."""
    G, t, size = mujoco.mjtGeom, int(m.geom_type[g]), m.geom_size[g]
    if t == int(G.mjGEOM_MESH) and m.geom_dataid[g] >= 0:
        mid = int(m.geom_dataid[g])
        v = np.asarray(m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]], float)
        return _hull_vertices(m, mid, v)
    half = {int(G.mjGEOM_BOX): size, int(G.mjGEOM_ELLIPSOID): size,
            int(G.mjGEOM_CYLINDER): (size[0], size[0], size[1])}.get(t)
    if half is not None:
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        return corners * np.asarray(half, float), 0.0
    if t == int(G.mjGEOM_CAPSULE):
        return np.array([[0.0, 0.0, -size[1]], [0.0, 0.0, size[1]]]), float(size[0])
    return np.zeros((1, 3)), float(m.geom_rbound[g])


def _hull_vertices(m: mujoco.MjModel, mid: int, v: np.ndarray) -> tuple[np.ndarray, float]:
    """The vertices of mesh ``mid``'s convex hull as MuJoCo compiled it (``mesh_graph``; every
    point of the mesh is a convex combination of them: spirelli's robot, 2,460 vertices -> 322),
    with how far any vertex lies outside its faces (a radius for them); else all of ``v``, 0 (no
    hull, or one cut short by ``maxhullvert``)."""
    adr = int(m.mesh_graphadr[mid])
    if adr < 0:
        return v, 0.0
    g = m.mesh_graph
    nv, nf = int(g[adr]), int(g[adr + 1])
    ids = np.asarray(g[adr + 2 + nv:adr + 2 + 2 * nv], int)
    faces = np.asarray(g[adr + 2 + 3 * nv + 3 * nf:adr + 2 + 3 * nv + 6 * nf], int).reshape(nf, 3)
    if nf == 0 or len(ids) < 4 or ids.min() < 0 or ids.max() >= len(v) or faces.min() < 0 or faces.max() >= len(v):
        return v, 0.0
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    n = np.cross(b - a, c - a)
    n *= np.where(np.einsum("ij,ij->i", n, v[ids].mean(axis=0) - a) > 0, -1.0, 1.0)[:, None]  # outward
    n /= np.maximum(np.linalg.norm(n, axis=1), 1e-300)[:, None]
    # how far a vertex lies outside the faces: float32 rounding (1e-7 of the size) pads the radius
    excess = max(float(np.max((v @ n.T) - np.einsum("ij,ij->i", n, a)[None, :])), 0.0)
    if excess > 1e-5 * (float(np.max(np.abs(v))) or 1.0):
        return v, 0.0
    return v[ids], excess


def _inside(m: mujoco.MjModel, b: int, root: int) -> bool:
    while b > 0 and b != root:
        b = int(m.body_parentid[b])
    return b == root


def agent_candidates(m: mujoco.MjModel) -> list[tuple[str, str]]:
    """(body name, what moves it) of every part that could be the agent: each free body, and each
    topmost jointed body without a free joint above it (a fixed-base arm)."""
    J = mujoco.mjtJoint
    out = []
    jointed = {int(m.jnt_bodyid[j]) for j in range(m.njnt)}
    for b in sorted(jointed):
        p = int(m.body_parentid[b])
        while p > 0 and p not in jointed:
            p = int(m.body_parentid[p])
        if p != 0:
            continue
        js = [j for j in range(m.njnt) if _inside(m, int(m.jnt_bodyid[j]), b)]
        name = m.body(b).name or f"body #{b}"
        if any(int(m.jnt_type[j]) == int(J.mjJNT_FREE) for j in js) and int(m.jnt_bodyid[js[0]]) == b:
            out.append((name, "a free body, 7 coordinates"))
        else:
            n = sum(1 for j in js if int(m.jnt_type[j]) in (int(J.mjJNT_HINGE), int(J.mjJNT_SLIDE)))
            out.append((name, f"{n} joint{'s' if n != 1 else ''}"))
    return out


def _default_agent(m: mujoco.MjModel) -> str:
    """The only part that can move (a free body or a topmost jointed body); several: SceneError
    listing them, so the user names one (or several) with --agent."""
    cands = agent_candidates(m)
    if len(cands) == 1:
        return cands[0][0]
    if not cands:
        raise SceneError("the model has no body with joints: nothing can move")
    listed = ", ".join(f"{n} ({what})" for n, what in cands[:8]) + (", ..." if len(cands) > 8 else "")
    raise SceneError(f"name the agent with --agent (repeat it for several): the model has {len(cands)} "
                     f"movable parts: {listed}")
