"""Built-in scenes: the paper's three environments, maze and arm_shelf, and two real arms among
obstacles (jaco_shelf: dm_control's Kinova Jaco; pusher_table: gymnasium's pusher), each with its
query and original path.

``load_scene(name_or_file)`` resolves a built-in name or an MJCF file. The geometry is
documented in docs/scenes.md; the MJCF files are in ``data/``.
"""

from __future__ import annotations

import os
from importlib import resources

import numpy as np

from ..scene import Scene, SceneError, parse_reference, scene_name, scene_reference  # noqa: F401  (part of this API)
from ..space import quat_from_rotvec, quat_mul, quat_normalize


def _xml(name: str) -> str:
    return resources.files(__package__).joinpath("data", f"{name}.xml").read_text()


def _line(scene: Scene, n: int) -> np.ndarray:
    """``n`` evenly spaced nodes on the straight line from start to goal."""
    return scene.space.interpolate(scene.start, scene.goal, np.linspace(0.0, 1.0, n))


def _narrow_original(scene: Scene) -> np.ndarray:
    # the box is pulled straight out; the line rises into the upper plate before leaving it
    return _line(scene, 502)


def _walls_original(scene: Scene) -> np.ndarray:
    # a straight line through all five walls that misses every window
    return _line(scene, 1002)


def _hook_original(scene: Scene) -> np.ndarray:
    """A haptic operator's path: dense in open space, sparse near the slots, noisy, with the roll
    between the walls lagging so the hook enters the second slot slightly tilted. 347 nodes."""
    rng = np.random.default_rng(20070601)
    # keyframes along x: (x, y, z, roll angle about x)
    keys = np.array([
        [40, 0, 0, 0.0], [75, 3, -2, 0.0], [95, 1.0, 0.9, 0.0], [120, -1, -0.7, 0.0],
        [140, 0, 4, 0.4], [165, 2, 0, 1.2], [195, -0.9, 0.5, 1.45], [215, 0.6, 0, np.pi / 2],
        [260, 0, 0, np.pi / 2],
    ])
    # node spacing: sparse where the hook overlaps a wall, dense elsewhere
    xs = [40.0]
    while xs[-1] < 260:
        x = xs[-1]
        near_slot = (84 < x < 118) or (184 < x < 218)
        xs.append(min(260.0, x + (2.6 if near_slot else 0.78)))
    xs = np.asarray(xs)
    xs = np.interp(np.linspace(0, len(xs) - 1, 347), np.arange(len(xs)), xs)  # exactly 347 nodes
    y = np.interp(xs, keys[:, 0], keys[:, 1])
    z = np.interp(xs, keys[:, 0], keys[:, 2])
    roll = np.interp(xs, keys[:, 0], keys[:, 3])
    # tremor: smooth-ish noise (a low-pass filtered random walk) plus white jitter
    def tremor(sigma, n=len(xs)):
        w = rng.normal(0, sigma, n)
        return np.convolve(w, np.ones(5) / 5, mode="same") * 1.6 + rng.normal(0, sigma * 0.3, n)
    # the operator's hand shakes more in the tight spots, and cuts into the slot walls there
    tight = 1.0 + 1.8 * (((xs > 84) & (xs < 118)) | ((xs > 184) & (xs < 218)))
    y, z = y + tremor(0.9) * tight, z + tremor(1.0) * tight
    q = np.empty((len(xs), 7))
    q[:, 0], q[:, 1], q[:, 2] = xs, y, z
    rot = np.stack([roll + tremor(0.05) * tight, tremor(0.05) * tight, tremor(0.06)], axis=1)
    base = quat_from_rotvec(np.stack([roll, 0 * roll, 0 * roll], axis=1))
    noise = quat_from_rotvec(rot - np.stack([roll, 0 * roll, 0 * roll], axis=1))
    q[:, 3:] = quat_normalize(quat_mul(noise, base))
    q[0], q[-1] = scene.start, scene.goal
    return q


def _smooth_noise(rng, n: int, sigma: float, width: int = 9) -> np.ndarray:
    """Operator tremor: low-pass filtered white noise (zero at both ends)."""
    w = np.convolve(rng.normal(0.0, sigma, n + width), np.ones(width) / np.sqrt(width), mode="same")[:n]
    return w * np.sin(np.linspace(0, np.pi, n)) ** 0.5


def _polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], int(np.ceil(cum[-1] / spacing)) + 1)
    return np.stack([np.interp(s, cum, points[:, k]) for k in range(points.shape[1])], axis=1)


def _maze_original(scene: Scene) -> np.ndarray:
    """An operator steering through the serpentine: row by row, but cutting every U-turn short
    (through the end of the wall it turns around) and, in the middle row, drifting into the wall
    beside it; tremor in position and yaw. Seeded; about 780 nodes."""
    rng = np.random.default_rng(20261213)
    ys = (0.3, 0.9, 1.5, 2.1, 2.7)
    pts = [(0.3, 0.3)]
    for k in range(4):
        x_turn = 2.7 if k % 2 == 0 else 0.3
        inward = -1 if k % 2 == 0 else 1
        # the turn starts early and ends late: the cut corner crosses the wall's end
        pts += [(x_turn + inward * 0.45, ys[k]), (x_turn + inward * 0.15, (ys[k] + ys[k + 1]) / 2),
                (x_turn + inward * 0.45, ys[k + 1])]
        if k == 1:
            pts += [(1.6, ys[2] - 0.22), (1.2, ys[2])]  # drifts into the wall below row 2
    pts.append((0.3, 2.7))
    xy = _polyline(np.array(pts), 0.02)
    n = len(xy)
    q = np.zeros((n, 7))
    q[:, 0] = xy[:, 0] + _smooth_noise(rng, n, 0.02)
    q[:, 1] = xy[:, 1] + _smooth_noise(rng, n, 0.02)
    yaw = _smooth_noise(rng, n, 0.05)
    q[:, 3] = np.cos(yaw / 2)
    q[:, 6] = np.sin(yaw / 2)
    q[0], q[-1] = scene.start, scene.goal
    return q


def _arm_original(scene: Scene) -> np.ndarray:
    """A leader-arm operator: the straight joint motion from start to goal (which sweeps the
    forearm through the shelf's top board), with joint tremor. Seeded; 300 nodes."""
    rng = np.random.default_rng(4242)
    n = 300
    q = scene.space.interpolate(scene.start, scene.goal, np.linspace(0.0, 1.0, n))
    for k in range(q.shape[1]):
        q[:, k] += _smooth_noise(rng, n, 0.01)
    q[0], q[-1] = scene.start, scene.goal
    return q


def _arm_operator(seed: int, n: int, sigma: float):
    """A leader-arm operator for a real arm: the straight joint motion start -> goal (which sweeps
    a link through an obstacle) with smoothed joint tremor. Seeded."""
    def original(scene: Scene) -> np.ndarray:
        rng = np.random.default_rng(seed)
        q = scene.space.interpolate(scene.start, scene.goal, np.linspace(0.0, 1.0, n))
        for k in range(q.shape[1]):
            q[:, k] += _smooth_noise(rng, n, sigma)
        q[0], q[-1] = scene.start, scene.goal
        return scene.space.enforce_bounds(q)
    return original


BUILTIN = {
    "narrow": dict(
        original=_narrow_original,
        description="a box between two close plates, pulled out along a line that cuts into one plate",
        paper={"table": 1, "directions": 5, "max_steps": 5, "step_size": 0.1,
               "original": {"length": 22.5, "nodes": 502, "collisions": 76, "invalid_edges": 78},
               "random_walk": {"length": 22.99, "nodes": 427, "collisions": 0, "invalid_edges": 2}}),
    "walls": dict(
        original=_walls_original,
        description="a cube crossing five walls with one small window each, along a line that misses them",
        paper={"table": 2, "directions": 6, "max_steps": 5, "step_size": 0.1,
               "original": {"length": 16, "nodes": 1002, "collisions": 162, "invalid_edges": 167},
               "random_walk": {"length": 261, "nodes": 1461, "collisions": 0, "invalid_edges": 6}}),
    "hook_rigid": dict(
        original=_hook_original,
        description="a flat hook through a horizontal then a vertical thin slot (needs a 90 degree roll)",
        paper={"table": 3, "directions": 10, "max_steps": 25, "step_size": 1.0,
               "original": {"length": 1475, "nodes": 347, "collisions": 49, "invalid_edges": 292},
               "random_walk": {"length": 1450, "nodes": 322, "collisions": 0, "invalid_edges": 246}}),
    "maze": dict(
        original=_maze_original,
        description="a cube through a serpentine of 0.5 m corridors; the operator cuts every U-turn",
        paper={}),
    "arm_shelf": dict(
        original=_arm_original,
        description="a 4-hinge arm reaching into a shelf; the joint motion sweeps through the top board",
        paper={}),
    "jaco_shelf": dict(
        original=_arm_operator(7, 400, 0.012), robot="jaco",
        description="dm_control's Kinova Jaco (6 hinges, meshes) reaching into a shelf through its top board",
        paper={}),
    "pusher_table": dict(
        original=_arm_operator(7, 400, 0.012), robot="pusher",
        description="gymnasium's pusher arm (7 hinges) sweeping its gripper through boxes on a table",
        paper={}),
}


def builtin_names() -> list[str]:
    return list(BUILTIN)


def missing_package(name: str) -> str | None:
    """The pip package built-in scene ``name`` needs and this environment lacks, else None;
    found without importing (or loading) anything."""
    robot = BUILTIN[name].get("robot")
    if robot is None:
        return None
    import importlib.util
    from .robots import ROBOTS
    pip, module = ROBOTS[robot][:2]
    return None if importlib.util.find_spec(module) is not None else pip


_cache: dict[str, Scene] = {}


#: Scene options ``load_scene`` passes on (docs/validity.md: self-collision; the reference pose)
SCENE_OPTIONS = ("self_collision", "srdf", "allow_pairs", "keyframe", "joints")


def load_scene(name: str, agent: str | None = None, **options) -> Scene:
    """A built-in scene by name, an MJCF file (``agent``: the moving body's name) or an OMPL.app
    ``.cfg``. ``agent`` may be several names: their joints make one space (``Scene.agents``).
    ``options``: ``Scene`` fields of ``SCENE_OPTIONS`` (``self_collision=False``, ``srdf=FILE``,
    ``allow_pairs=[(body, body)]``, ``keyframe=NAME|INDEX``, ``joints=[name, ...]``)."""
    if isinstance(agent, (list, tuple)):
        agent = tuple(agent) if len(agent) > 1 else (agent[0] if agent else None)
    if "?" in name:  # a scene reference: its options, then the arguments' on top
        name, ref_agents, ref_options = parse_reference(name)
        agent = agent or ref_agents
        options = {**ref_options, **{k: v for k, v in options.items() if v is not None}}
    bad = set(options) - set(SCENE_OPTIONS)
    if bad:
        raise TypeError(f"load_scene() got unknown options {sorted(bad)}")
    options = {k: (tuple(v) if isinstance(v, list) else v) for k, v in options.items()
               if v is not None and v != () and v != []}
    scene = _load(name, agent)
    if options:
        import dataclasses
        scene = dataclasses.replace(scene, **options)
    return scene


def _load(name: str, agent: str | None) -> Scene:
    if name in BUILTIN:
        if name not in _cache:
            spec = BUILTIN[name]
            xml, mj = _xml(name), None
            if "robot" in spec:  # a real arm from an installed package (SceneError if missing)
                from .robots import attach_robot
                xml, mj = attach_robot(xml, spec["robot"])
            _cache[name] = Scene.from_xml(xml, name=name, spec=mj, original_factory=spec["original"],
                                          description=spec["description"], paper=spec["paper"])
        scene = _cache[name]
        if agent and agent != scene.agent:  # another body of a built-in world as the agent
            return Scene.from_xml(scene.xml, name=name, agent=agent, spec=scene.spec())
        return scene
    if name.endswith(".cfg"):  # an OMPL.app problem: meshes, checked with FCL
        from .ompl_app import load_ompl_app
        return load_ompl_app(name)
    if name.lower().endswith(".urdf") and os.path.isfile(name):
        from .urdf import urdf_spec
        path = os.path.abspath(name)
        xml, spec = urdf_spec(path)
        return Scene.from_xml(xml, name=scene_name(path), agent=agent, source=path, spec=spec)
    if name.endswith((".xml", ".urdf")) or os.path.sep in name:
        return Scene.from_file(name, agent=agent)
    raise SceneError(f"unknown scene {name!r} (built-in: {', '.join(BUILTIN)}; or give an MJCF file)")


__all__ = ["BUILTIN", "builtin_names", "load_scene", "missing_package", "parse_reference", "scene_reference", "Scene",
           "SceneError"]
