"""OMPL.app SE(3) problems (``.cfg`` + COLLADA meshes) as pathmod scenes.

``load_ompl_app("cubicles.cfg")`` builds an MJCF holding the environment and robot meshes, so a
``Scene`` works unchanged: the robot is a free body, bounds, start and goal come from the
``.cfg``. Conventions (checked against the shipped ``.path`` files with FCL, see tests):

- meshes are read by ``scenes.collada`` (numpy; trimesh for other formats or constructs, the
  ``mesh`` extra), cached by content, and turned Z-up as OMPL.app's loader does: a vertex (x, y, z) becomes (x, z, -y), a proper rotation;
- the robot mesh is shifted so the mean of its unique vertices is its frame's origin: the
  convention the problems ship with (shared/scenes/ompl_app/README.md), under which alpha-1.5's
  shipped path has 4 colliding nodes of 103 and spirelli's 113 of 172, repair inputs as they
  are. ``robot.centre = listed`` in a ``.cfg`` (or ``load_ompl_app(f, robot_centre="listed")``)
  centres on the mean of the vertices as the file lists them, each primitive's own, which is
  what assimp's ``sceneCenter`` averages; it differs where primitives share corners, and with it
  every shipped path of the four problems is valid;
- ``.cfg`` start/goal and ``.path`` states are already in that Z-up frame; we only reorder the
  quaternion: a ``.path`` line ``x y z qx qy qz qw`` becomes ``x y z qw qx qy qz``;
- duplicate (double-sided) triangles are dropped; meshes are not split.

MuJoCo collides a mesh as its convex hull, which fills every cubicle and the hole in Easy's
wall, so these scenes default to the FCL checker (``Scene.default_checker == "fcl"``).

``noisy_path(scene, seed)`` makes an operator-like path from the shipped solution: densified,
jittered, drifting into obstacles, with dropped nodes; ``scene.original_path()`` is seed 0.
"""

from __future__ import annotations

import configparser
import hashlib
import math
import os

import numpy as np

from ..path import Path
from ..scene import Scene, SceneError
from ..space import quat_from_rotvec, quat_mul, quat_normalize

#: the Y-up -> Z-up map OMPL.app applies to mesh vertices: (x, y, z) -> (x, z, -y)
YUP_TO_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


#: how a robot mesh is centred: ``unique`` (the mean of its merged vertices, the default) or
#: ``listed`` (the mean of the vertices as the file lists them, assimp's sceneCenter)
ROBOT_CENTRES = ("unique", "listed")


def _convert(filename: str, centre: str | None) -> tuple[np.ndarray, np.ndarray]:
    from .collada import merge_vertices, read_mesh_file, unique_rows
    try:
        v, f = read_mesh_file(filename)
    except ImportError as e:
        raise SceneError(f"cannot read mesh {filename}: {e}") from None
    except Exception as e:
        raise SceneError(f"cannot read mesh {filename}: {e}") from None
    if len(f) == 0:
        raise SceneError(f"mesh {filename} has no triangles")
    v = np.asarray(v, float)
    listed_mean = v.mean(axis=0) @ YUP_TO_ZUP.T  # before merging: each primitive's own corners
    v, f = merge_vertices(v, np.asarray(f, np.int64))
    v = v @ YUP_TO_ZUP.T
    f = f[unique_rows(np.sort(f, axis=1))[0]]  # double-sided exports repeat each triangle reversed
    if centre == "unique":
        v = v - np.unique(v, axis=0).mean(axis=0)
    elif centre == "listed":
        v = v - listed_mean
    return v, f


def read_mesh(filename: str, centre: str | None = None, cache: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (Z-up; ``centre``: None, or one of ``ROBOT_CENTRES``) and unique triangles,
    cached by the file's content (``scenes.collada``: numpy COLLADA reader, trimesh otherwise)."""
    if centre not in (None, *ROBOT_CENTRES):
        raise SceneError(f"unknown robot centre {centre!r} (one of {', '.join(ROBOT_CENTRES)})")
    if not os.path.isfile(filename):
        raise SceneError(f"mesh file not found: {filename}")
    from .collada import cached_mesh
    return cached_mesh(filename, lambda p: _convert(p, centre), tag=f"ompl_app centre={centre}", cache=cache)


def axis_angle_quat(theta: float, axis) -> np.ndarray:
    a = np.asarray(axis, float)
    n = np.linalg.norm(a)
    if n < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return quat_normalize(np.concatenate([[math.cos(theta / 2)], math.sin(theta / 2) * a / n]))


def read_cfg(filename: str) -> dict:
    """The ``[problem]`` section: mesh files, start/goal (x y z qw qx qy qz), bounds."""
    if not os.path.isfile(filename):
        raise SceneError(f"no such scene file: {filename}")
    cp = configparser.ConfigParser()
    try:
        cp.read(filename, encoding="utf-8")
    except (configparser.Error, UnicodeDecodeError) as e:
        raise SceneError(f"cannot parse {filename}: {e}") from None
    if "problem" not in cp:
        raise SceneError(f"{filename} has no [problem] section")
    p = cp["problem"]
    base = os.path.dirname(os.path.abspath(filename))

    def num(key):
        try:
            return float(p[key])
        except KeyError:
            raise SceneError(f"{filename}: missing {key}") from None
        except ValueError:
            raise SceneError(f"{filename}: {key} is not a number: {p[key]!r}") from None

    def pose(which):
        q = axis_angle_quat(num(f"{which}.theta"), [num(f"{which}.axis.{c}") for c in "xyz"])
        return np.concatenate([[num(f"{which}.{c}") for c in "xyz"], q])

    for key in ("robot", "world"):
        if key not in p:
            raise SceneError(f"{filename}: missing {key}")
    vol = [f"volume.{e}.{c}" for e in ("min", "max") for c in "xyz"]
    bounds = None  # none given (Apartment.cfg): the environment's box, as OMPL.app infers it
    if any(k in p for k in vol):
        bounds = np.array([num(k) for k in vol])
        if not np.all(bounds[:3] < bounds[3:]):
            raise SceneError(f"{filename}: volume.min must be below volume.max")
    name = p.get("name", os.path.splitext(os.path.basename(filename))[0])
    centre = p.get("robot.centre", "unique").strip()
    if centre not in ROBOT_CENTRES:
        raise SceneError(f"{filename}: robot.centre is {centre!r}, not one of {', '.join(ROBOT_CENTRES)}")
    return {"name": name, "robot": os.path.join(base, p["robot"]), "world": os.path.join(base, p["world"]),
            "start": pose("start"), "goal": pose("goal"), "bounds": bounds, "robot_centre": centre}


def read_ompl_path(filename: str) -> np.ndarray:
    """A ``.path`` file as N x 7 states ``x y z qw qx qy qz``. Two layouts occur: one state per
    line ``x y z qx qy qz qw`` (cubicles, Easy), and OMPL's printout ``Compound state [
    RealVectorState [x y z] SO3State [qx qy qz qw] ]`` (Apartment, Twistycool)."""
    try:
        with open(filename, encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"cannot read OMPL path {filename}: {e}") from None
    if "State" in text:
        import re
        nums = [np.array(m.split(), float) for m in re.findall(r"State \[([^\]]*)\]", text)]
        if not nums or len(nums) % 2 or any(len(a) != (3 if i % 2 == 0 else 4) for i, a in enumerate(nums)):
            raise SceneError(f"{filename}: expected RealVectorState [x y z] and SO3State [x y z w] pairs")
        raw = np.array([np.concatenate(nums[i:i + 2]) for i in range(0, len(nums), 2)])
    else:
        try:
            raw = np.loadtxt(filename, ndmin=2)
        except (OSError, ValueError) as e:
            raise SceneError(f"cannot read OMPL path {filename}: {e}") from None
        if raw.shape[1] != 7:
            raise SceneError(f"{filename}: expected 7 numbers per line, got {raw.shape[1]}")
    return np.concatenate([raw[:, :3], quat_normalize(raw[:, [6, 3, 4, 5]])], axis=1)


def write_ompl_path(states, filename: str) -> None:
    """Write N x 7 states ``x y z qw qx qy qz`` as an OMPL.app ``.path`` (``x y z qx qy qz qw``)."""
    q = np.asarray(states, float)
    if q.ndim != 2 or q.shape[1] != 7:
        raise ValueError(f"expected N x 7 SE(3) states, got shape {q.shape}")
    np.savetxt(filename, q[:, [0, 1, 2, 4, 5, 6, 3]], fmt="%.17g")


def _mesh_xml(name: str, v: np.ndarray, f: np.ndarray) -> str:
    # Python's float repr: the shortest text that reads back as the same double (lossless), and
    # about 5x faster than formatting each number
    vs = " ".join(map(repr, v.ravel().tolist()))
    fs = " ".join(map(str, f.ravel().tolist()))
    # shell inertia: these meshes are open surfaces, whose volume MuJoCo cannot compute
    return f'<mesh name="{name}" inertia="shell" vertex="{vs}" face="{fs}"/>'


def build_mjcf(name: str, env, robot, bounds, start, goal, robot_centre: str = "unique") -> str:
    nums = lambda a: " ".join(f"{x:.10g}" for x in np.asarray(a).ravel())
    return f"""<mujoco model="{name}">
  <!-- OMPL.app problem {name}, converted by pathmod (Z up; robot centred: {robot_centre}).
       MuJoCo collides these meshes as convex hulls: check with FCL (pathmod_checker). -->
  <option gravity="0 0 0"/>
  <custom>
    <text name="pathmod_agent" data="robot"/>
    <text name="pathmod_checker" data="fcl"/>
    <numeric name="pathmod_bounds" data="{nums(bounds)}"/>
    <numeric name="pathmod_start" data="{nums(start)}"/>
    <numeric name="pathmod_goal" data="{nums(goal)}"/>
  </custom>
  <asset>
    {_mesh_xml("env", *env)}
    {_mesh_xml("robot", *robot)}
  </asset>
  <worldbody>
    <geom name="env" type="mesh" mesh="env" rgba="0.7 0.7 0.7 1"/>
    <body name="robot">
      <freejoint name="robot_free"/>
      <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
      <geom name="robot" type="mesh" mesh="robot" rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
"""


def shipped_path_file(scene: Scene) -> str:
    if not scene.source:
        raise SceneError(f"scene {scene.name!r} was not loaded from an OMPL.app .cfg")
    return os.path.splitext(scene.source)[0] + ".path"


def shipped_path(scene: Scene) -> Path:
    """The solution path OMPL.app ships beside the ``.cfg`` (valid states), in our order."""
    return Path(read_ompl_path(shipped_path_file(scene)), scene.space, {"scene": scene.name, "kind": "ompl_app"})


def noisy_path(scene: Scene, seed: int = 0, spacing: float | None = None, jitter: float = 0.4,
               drift: float = 1.0, drop: float = 0.15) -> Path:
    """A sloppy operator's version of the shipped path, reproducible from ``seed``.

    The shipped path is densified to about ``spacing`` (default: 1/150 of its length) and then
    perturbed, all in units of the robot's bounding radius ``r`` (which is also the rotation
    weight, so positions and angles perturb alike):

    - jitter: smooth tremor, ``jitter * r / 10`` in position and the matching angle;
    - drift: two or three slow excursions of up to ``drift * r / 2``, each aimed (among twelve
      random places along the path and eight random directions) at an obstacle when one is in
      reach: the collisions to repair;
    - dropped nodes: a fraction ``drop`` of the interior nodes removed in runs (sparse stretches).

    The first and last nodes are the scene's start and goal, unperturbed.
    """
    rng = np.random.default_rng([seed, 4099])
    base = shipped_path(scene).states
    sp = scene.space
    lengths = sp.distance_many(base[:-1], base[1:])
    total = float(lengths.sum())
    spacing = spacing or total / 150.0
    parts = []
    for i in range(len(base) - 1):
        k = max(1, int(math.ceil(lengths[i] / spacing)))
        parts.append(sp.interpolate(base[i], base[i + 1], np.arange(k) / k))
    parts.append(base[-1:])
    q = np.concatenate(parts)
    n = len(q)
    r = scene.bounding_radius
    s = np.linspace(0.0, 1.0, n)

    def smooth(sigma, width=9):
        w = rng.normal(0.0, sigma, (n + width, 3))
        return np.stack([np.convolve(w[:, j], np.ones(width) / width, mode="same")[:n] for j in range(3)], 1) * 2.0

    pos = jitter * r / 10.0 * smooth(1.0)
    rot = jitter / 10.0 * smooth(1.0)
    checker = scene.checker("fcl")
    for _ in range(int(rng.integers(2, 4))):  # slow excursions, aimed at an obstacle if one is near
        centres = rng.uniform(0.15, 0.85, 12)
        amp = drift * r / 2.0 * rng.uniform(0.5, 1.0)
        dirs = rng.normal(size=(8, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        c, d = centres[0], dirs[0]
        for cc in centres:  # the first candidate centre from which some direction hits something
            peak = int(round(cc * (n - 1)))
            trial = np.repeat(q[peak:peak + 1], len(dirs), axis=0)
            trial[:, :3] += pos[peak] + amp * dirs
            hits = np.flatnonzero(~checker.valid_batch(trial))
            if len(hits):
                c, d = cc, dirs[hits[0]]
                break
        w = rng.uniform(0.04, 0.1)
        bump = np.exp(-0.5 * ((s - c) / w) ** 2)[:, None]
        pos += bump * amp * d
        rot += bump * drift * rng.normal(0.0, 0.15, 3)
    ends = np.minimum(1.0, np.minimum(s, 1.0 - s) * 20.0)[:, None]  # fade in/out at start and goal
    q = q.copy()
    q[:, :3] += pos * ends
    q[:, 3:] = quat_normalize(quat_mul(quat_from_rotvec(rot * ends), q[:, 3:]))
    keep = np.ones(n, dtype=bool)
    target = int(drop * (n - 2))
    while (~keep).sum() < target:  # drop runs of 1-6 consecutive nodes
        a = int(rng.integers(1, n - 1))
        keep[a:min(n - 1, a + int(rng.integers(1, 7)))] = False
    q = q[keep]
    q[0], q[-1] = scene.start, scene.goal
    q[:, :3] = np.clip(q[:, :3], sp.low, sp.high)
    return Path(sp.normalize(q), sp, {"scene": scene.name, "kind": "noisy", "seed": seed})


def load_ompl_app(filename: str, robot_centre: str | None = None) -> Scene:
    """An OMPL.app problem (``.cfg``) as a Scene with the FCL checker as its default.
    ``robot_centre`` (one of ``ROBOT_CENTRES``) overrides the file's ``robot.centre``."""
    cfg = read_cfg(filename)
    centre = robot_centre or cfg["robot_centre"]
    kw = dict(name=cfg["name"], source=os.path.abspath(filename), original_factory=lambda s: noisy_path(s, 0).states,
              description=f"OMPL.app problem {cfg['name']} (meshes, FCL)")
    key = _scene_key(filename, cfg, centre)
    built = _cached_scene(key)
    if built is not None:
        return Scene.from_xml(built[0], model=built[1], **kw)
    scene = Scene.from_xml(_scene_xml(cfg, centre), **kw)
    _store_scene(key, scene)
    return scene


def _scene_xml(cfg: dict, centre: str | None) -> str:
    env = read_mesh(cfg["world"])
    robot = read_mesh(cfg["robot"], centre=centre)
    bounds = cfg["bounds"]
    if bounds is None:  # OMPL.app: the environment's vertices' box, grown to hold start and goal
        ends = np.stack([cfg["start"][:3], cfg["goal"][:3]])
        bounds = np.concatenate([np.minimum(env[0].min(0), ends.min(0)), np.maximum(env[0].max(0), ends.max(0))])
    return build_mjcf(cfg["name"], env, robot, bounds, cfg["start"], cfg["goal"], centre)


# --- the built scene, cached: its MJCF text and MuJoCo's compile of it (MJB) -----------------
# Why: on spirelli (21 000 triangles) the text took 33 ms CPU and MuJoCo's parse and compile 31 ms;
# the cached entry loads in about 2. The key holds everything the text and the compile depend on:
# the .cfg, both mesh files, the robot centre, this module's and the COLLADA reader's source, the
# MuJoCo release.
_SCENE_VERSION = b"ompl_app-scene-v1"


def _scene_key(filename: str, cfg: dict, centre) -> str:
    import mujoco
    from ..cache import code_key, file_digest
    # the name too: without a name= line it is the file's name, which the content does not hold
    h = hashlib.sha256(_SCENE_VERSION + code_key(__name__, "pathmod.scenes.collada")
                       + f"{centre} mujoco {mujoco.__version__} {cfg['name']!r}".encode())
    for f in (filename, cfg["world"], cfg["robot"]):
        if not os.path.isfile(f):
            raise SceneError(f"mesh file not found: {f}")
        file_digest(f, h).update(b"\0")
    return h.hexdigest()[:32]


def _cached_scene(key: str):
    """(MJCF text, compiled model) of a cached build, or None (none, or not whole: rebuilt)."""
    import mujoco
    from ..cache import load_arrays
    hit = load_arrays("scenes", key, ("xml", "mjb"), lambda a: a["xml"].dtype == np.uint8 and a["mjb"].dtype == np.uint8)
    if hit is None:
        return None
    try:
        model = mujoco.MjModel.from_binary_path("scene.mjb", {"scene.mjb": hit["mjb"].tobytes()})
        return hit["xml"].tobytes().decode("utf-8"), model
    except Exception:  # an MJB this MuJoCo cannot read (the CRC held): build it again
        return None


def _store_scene(key: str, scene: Scene) -> None:
    import mujoco
    from ..cache import store_arrays
    m = scene.model
    mjb = np.empty(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, mjb)
    store_arrays("scenes", key, xml=np.frombuffer(scene.xml.encode("utf-8"), np.uint8), mjb=mjb)
