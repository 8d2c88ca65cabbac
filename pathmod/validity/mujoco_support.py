"""Which MuJoCo releases pathmod trusts, and a canary that proves the installed one collides as
the checker needs before any checker answers.

Why: a MuJoCo minor release changed which contacts ``mj_collision`` reports for a rewritten
collision model (4.2's broadphase culls body pairs by compile-time per-body filters), and the
suite caught it only by luck on one scene. Pip's bounds (pyproject.toml) keep ordinary
installs inside the tested range; the canary catches the rest (``--no-deps``, a source build, a
release outside the range): the checker's own collision model, on the shapes where releases
have differed, must report contact exactly where the geometry says so. A release that fails is
refused with a clear message, not guessed around.
"""

from __future__ import annotations

import warnings

import mujoco
import numpy as np

#: releases the suite passed on (pyproject.toml bounds mujoco to the same range)
TESTED = ((4, 0), (4, 3))

_CANARY = """<mujoco model="pathmod_canary">
  <asset><mesh name="tet" vertex="0 0 0  0.2 0 0  0 0.2 0  0 0 0.2"/></asset>
  <worldbody>
    <geom name="wall" type="box" pos="1 0 0" size="0.05 1 1"/>
    <geom name="slab" type="box" pos="0 1 0" size="1 0.02 1"/>
    <body name="agent">
      <freejoint/>
      <geom name="hull" type="mesh" mesh="tet" contype="3" conaffinity="2"/>
      <geom name="rod" type="capsule" fromto="0 0.2 0.5 0 0.8 0.5" size="0.01" contype="3" conaffinity="2"/>
    </body>
  </worldbody>
</mujoco>"""

_verified: str | None = None  # the release every engine passed on
_engines_ok: set[tuple[str, str]] = set()  # (release, engine) pairs that passed


def version() -> tuple[int, int]:
    return tuple(int(x) for x in mujoco.__version__.split(".")[:2])


def verify(checker_cls, scene_cls, engines=None) -> None:
    """Run the canary through ``checker_cls`` (MujocoChecker; passed in, so this module imports
    neither the checker nor the scene it proves) on a ``scene_cls`` scene, on ``engines``
    (default: every engine this machine has) once per process;
    raise RuntimeError if this MuJoCo gets it wrong, warn if its version is outside the tested
    range. A checker verifies the engines it answers with (its own and the Python loop behind
    its ``contacts``): an engine it does not use costs nothing (mujoco.batch's import and model,
    issue #19)."""
    global _verified
    if _verified == mujoco.__version__:
        return
    todo = [e for e in checker_cls.engines[1:] if engines is None or
            (e in engines and (mujoco.__version__, e) not in _engines_ok)]
    if not todo:
        return
    if not TESTED[0] <= version() < TESTED[1] and not any(v == mujoco.__version__ for v, _ in _engines_ok):
        warnings.warn(f"mujoco {mujoco.__version__} is outside the range pathmod is tested on "
                      f"(>= {'.'.join(map(str, TESTED[0]))}, < {'.'.join(map(str, TESTED[1]))}); "
                      "tools/check_latest.sh runs the suite against it", RuntimeWarning, stacklevel=3)
    scene = scene_cls.from_xml(_CANARY, name="pathmod_canary", agent="agent")
    # The agent's bits match the world's one way only (contype 3 & conaffinity 1), as on
    # dm_control's Jaco: 4.2's broadphase then culled every pair when the per-body bits were
    # stale. (state, colliding?): the mesh's hull into the wall, clear of it, the capsule piercing the
    # thin slab with both ends out (4.0.1's capsule-box collider missed it), clear of the slab
    cases = [([0.9, 0, 0, 1, 0, 0, 0], True), ([0.6, 0, 0, 1, 0, 0, 0], False),
             ([0, 0.5, -0.5, 1, 0, 0, 0], True), ([0, -0.5, -0.5, 1, 0, 0, 0], False)]
    Q = np.array([q for q, _ in cases], float)
    want = np.array([c for _, c in cases])
    wrong = []
    for engine in todo:
        try:
            c = checker_cls(scene, 0.01, nthread=1, engine=engine, _verify=False)
        except OSError:
            continue  # an engine this machine lacks (no compiler, no mujoco.batch)
        got = ~c.valid_batch(Q)
        contacts = np.array([len(c.contacts(q)) > 0 for q in Q])
        if not (np.array_equal(got, want) and np.array_equal(contacts, want)):
            wrong.append(f"{engine}: colliding {got.astype(int).tolist()}, contacts {contacts.astype(int).tolist()}, "
                         f"expected {want.astype(int).tolist()}")
    if wrong:
        raise RuntimeError(f"mujoco {mujoco.__version__} reports wrong contacts for pathmod's collision model "
                           f"({'; '.join(wrong)}): pathmod refuses to check paths with it. Install a tested "
                           f"release: pip install 'mujoco>={'.'.join(map(str, TESTED[0]))},"
                           f"<{'.'.join(map(str, TESTED[1]))}'")
    _engines_ok.update((mujoco.__version__, e) for e in todo)  # passed, or absent here
    if engines is None:
        _verified = mujoco.__version__
