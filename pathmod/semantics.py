"""What a checker's "collision" means for a scene, why that checker, and what it will cost.

``check`` and ``repair`` print ``semantics_lines(scene, checker, expected, given)`` before any
work: the checker's semantics (MuJoCo's: each mesh as its convex hull, world meshes far from
convex as convex parts; FCL's: exact triangles), why it was chosen, the measured cost of one
check (a few sampled states, timed: a figure, never a decision) times the expected number of
checks, and for another checker, the MuJoCo semantics' cost beside it and the flag that picks
them ("far above" past ``FAR`` times).
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

#: states timed to estimate one check's cost
SAMPLES = 32
#: above this many times the MuJoCo semantics' cost, the line says "far above"
FAR = 5.0


def _sample(scene, n: int) -> np.ndarray:
    sp = scene.space
    rng = np.random.default_rng(0)
    if sp.kind == "joints":
        return rng.uniform(sp.low, sp.high, (n, sp.dim))
    q = np.empty((n, 7))
    q[:, :3] = rng.uniform(sp.low, sp.high, (n, 3))
    r = rng.normal(size=(n, 4))
    q[:, 3:] = r / np.linalg.norm(r, axis=1, keepdims=True)
    return q


def check_cost(checker, scene, n: int = SAMPLES) -> float:
    """Seconds one ``valid_batch`` state costs on ``checker`` (its counters are left as they were)."""
    qs = _sample(scene, n)
    before = checker.stats.snapshot()
    checker.valid_batch(qs[:2])  # first-call costs (buffers) are not a check's
    t0 = time.perf_counter()
    for q in qs:
        checker.valid_batch(q[None])
    dt = (time.perf_counter() - t0) / n
    checker.stats.states, checker.stats.edges = before.states, before.edges
    return dt


def mujoco_cost(scene, resolution: float, n: int = SAMPLES) -> float:
    """Seconds a MuJoCo-semantics check costs on ``scene``: ``check_cost`` of a MuJoCo checker
    (its collision model is built once per scene, its C loop once per machine). A Python loop of
    mj_collision over the whole model is no estimate of the C loop's pair plan: 297 against 14 us
    a check on the UR5 cell with self pairs."""
    from .validity.mujoco_checker import MujocoChecker
    return check_cost(MujocoChecker(scene, resolution), scene, n)


def _us(s: float) -> str:
    return f"{s * 1e6:.0f} us" if s >= 1e-5 else f"{s * 1e6:.1f} us"


def _secs(s: float) -> str:
    return f"{s:.2g} s" if s < 10 else f"{s:.0f} s"


def semantics(scene, checker) -> str:
    """The checker's collision semantics on this scene, in words."""
    if checker.name == "fcl":
        return "exact triangles (FCL)"
    if checker.name != "mujoco":
        return f"the {checker.name} checker's"
    out = "MuJoCo's semantics (each mesh as its convex hull"
    convex = scene.convex if scene.space.kind == "joints" else None
    if convex is not None:
        out += "".join("; " + d.text(name) for name, d in convex.parts.items())
    hulls = convex.hulls if convex is not None else ([] if scene.space.kind != "joints" else _hull_meshes(scene))
    if hulls:
        out += "; " + ", ".join(f"world mesh {w.name} as its hull ({w.hull_ratio:.1f}x its volume"
                                + (f": {w.left}" if w.left else "") + ")" for w in hulls)
    return out + ")"


def _hull_meshes(scene):
    from .convex import world_meshes
    return [w for w in world_meshes(scene) if not w.far]


def semantics_lines(scene, checker, expected: int, given: bool, what: str = "checks") -> list[str]:
    """The lines ``check`` and ``repair`` print (see the module docstring). ``given``: the
    checker was named by --checker; ``what``: what the ``expected`` checks are."""
    why = "--checker given" if given else scene.checker_reason
    cost = check_cost(checker, scene)
    lines = [f"collision: {checker.name} checker, {semantics(scene, checker)}; why: {why}",
             f"expected cost: ~{_us(cost)} a check x about {expected:,} {what} = ~{_secs(cost * expected)}"]
    if checker.name != "mujoco":  # the flag is always named; "far" only past FAR (a measured figure)
        fast = mujoco_cost(scene, checker.resolution)
        ratio = cost / max(fast, 1e-9)
        lines[-1] += (f"; {'far above' if ratio > FAR else 'against'} the MuJoCo semantics' ~{_us(fast)} a check "
                      f"(~{_secs(fast * expected)}, {ratio:.0f}x less): --checker mujoco for convex hulls")
    return lines
