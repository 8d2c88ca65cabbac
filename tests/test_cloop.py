"""The C loop's pair test and its C interpolation give mj_collision's and numpy's answers exactly.

(About 420 lines: one comparison per C entry point, against mj_collision or the Python path,
sharing the scenes' near-contact state helpers.)"""

from __future__ import annotations

import os

import mujoco
import numpy as np
import pytest

from pathmod.scene import Scene
from pathmod.scenes import builtin_names, load_scene
from pathmod.validity import cloop
from pathmod.validity.motion import edge_states

pytestmark = pytest.mark.skipif(cloop.load() is None, reason="no C loop here (no compiler)")


def loops(scene):
    """(pair loop, mj_collision loop) over the same collision model, one thread each."""
    c = scene.checker("mujoco", nthread=1)
    plan = cloop.pair_plan(c.model, c.agent_geoms, c.self_pairs)
    assert plan is not None
    low, high = scene.space.low, scene.space.high
    kind = scene.space.kind
    return c, cloop.CLoop(c.model, c.adr, 1, plan, low, high, kind), cloop.CLoop(c.model, c.adr, 1, None, low, high, kind)


def near_contact_states(scene, n=3000):
    """Uniform states, and states along the original path's edges (many touch or graze)."""
    Q = scene.space.sample_uniform(np.random.default_rng(3), n)
    P = scene.original_path().states
    E, _ = edge_states(scene.space, P, np.arange(len(P) - 1), (scene.resolution / 4,))
    return np.concatenate([Q, E[:20000]])


@pytest.mark.parametrize("name", builtin_names())
def test_pair_loop_equals_mj_collision(name):
    scene = load_scene(name)
    c, pairs, full = loops(scene)
    assert pairs.mode == "pairs" and full.mode == "mj_collision"
    Q = near_contact_states(scene)
    ref = full.valid(Q)
    assert 0.05 < ref.mean() < 0.99
    np.testing.assert_array_equal(pairs.valid(Q), ref)
    # and the checker's own answers (in bounds too) are the Python loop's
    np.testing.assert_array_equal(c.valid_batch(Q), scene.checker("mujoco", engine="loop").valid_batch(Q))


ZOO = """<mujoco><compiler angle="radian"/>
  <worldbody>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.2"/>
    <geom type="ellipsoid" size="0.2 0.1 0.3" pos="0.55 0.3 0.3"/>
    <geom type="cylinder" size="0.08 0.3" pos="-0.5 0.4 0.3" euler="0.4 0 0"/>
    <geom type="sphere" size="0.15" pos="0 -0.6 0.4"/>
    <geom type="capsule" size="0.05 0.3" pos="-0.4 -0.4 0.5" euler="0 1.2 0"/>
    <geom name="ignored" type="box" size="0.1 0.1 0.1" pos="0.4 -0.3 0.4" contype="2" conaffinity="2"/>
    <body name="base" pos="0 0 0.3">
      <joint name="j1" type="hinge" axis="0 0 1" range="-3 3"/>
      <geom name="link1" type="capsule" fromto="0 0 0 0.5 0 0" size="0.04"/>
      <body pos="0.5 0 0">
        <joint type="hinge" axis="0 1 0" range="-2 2"/>
        <geom type="box" pos="0.15 0 0" size="0.15 0.03 0.03"/>
        <body pos="0.3 0 0">
          <joint type="slide" axis="1 0 0" range="-0.1 0.2"/>
          <geom name="tip" type="ellipsoid" size="0.06 0.04 0.04"/>
        </body>
      </body>
    </body>
  </worldbody>
  <contact><pair geom1="tip" geom2="ignored"/><exclude body1="world" body2="base"/></contact>
</mujoco>"""


def test_pair_loop_on_every_shape_with_planes_pairs_and_excludes():
    scene = Scene.from_xml(ZOO, name="zoo", agent="base")
    c, pairs, full = loops(scene)
    m = c.model
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, w) for _, w in pairs.plan.pairs}
    assert {"ignored", "floor"} <= names  # "ignored" only through the explicit <pair>
    base = m.body("base").id  # excluded from the world: none of its geoms is tested
    assert all(m.geom_bodyid[a] != base for a, _ in pairs.plan.pairs)
    Q = scene.space.sample_uniform(np.random.default_rng(0), 20000)
    ref = full.valid(Q)
    assert 0.05 < ref.mean() < 0.95
    np.testing.assert_array_equal(pairs.valid(Q), ref)


def test_unplanned_models_and_a_contact_filter_use_mj_collision():
    scene = load_scene("walls")
    c = scene.checker("mujoco", nthread=1)
    m = c.model
    m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_OVERRIDE)
    try:
        assert cloop.pair_plan(m, c.agent_geoms) is None
    finally:
        m.opt.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_OVERRIDE)
    # a user's contact filter (here: nothing collides) is honoured by the pair loop too
    Q = scene.original_path().states
    _, pairs, full = loops(scene)
    assert not pairs.valid(Q).all()
    mujoco.set_mjcb_contactfilter(lambda m, d, g1, g2: 1)
    try:
        assert pairs.valid(Q).all() and full.valid(Q).all()
    finally:
        mujoco.set_mjcb_contactfilter(None)


@pytest.mark.parametrize("name", ["walls", "hook_rigid", "arm_shelf", "pusher_table"])
def test_first_invalid_and_threads(name):
    scene = load_scene(name)
    Q = near_contact_states(scene, 5000)
    ok = scene.checker("mujoco", engine="loop").valid_batch(Q)
    bad = np.flatnonzero(~ok)
    for nthread in (1, 2):
        c = scene.checker("mujoco", nthread=nthread)
        c._cloop.min_per_thread = 8  # threads even on short runs
        c._cloop._ctx.min_per_thread = 8
        for start in (0, 100, 1000, int(bad[-1]) + 1):
            part = Q[start:start + 3000]
            want = int(np.argmin(ok[start:start + 3000])) if not ok[start:start + 3000].all() else len(part)
            before = c.stats.states
            assert c.first_invalid(part) == want
            assert c.stats.states - before == min(want + 1, len(part))  # what a walk in order checks


@pytest.mark.parametrize("name", ["walls", "hook_rigid", "arm_shelf", "jaco_shelf"])
def test_c_interpolation_is_numpys_bit_for_bit(name):
    scene = load_scene(name)
    sp, c = scene.space, scene.checker("mujoco", nthread=1)
    rng = np.random.default_rng(7)
    A, B = sp.sample_uniform(rng, 400), sp.sample_uniform(rng, 400)
    B[:100] = [sp.step(a, d, 1e-4) for a, d in zip(A[:100], sp.random_directions(rng, 100))]  # nearly equal
    if sp.kind == "se3":
        B[100:200, 3:] *= -1  # the other hemisphere: slerp flips b
    P = scene.original_path().states
    for a, b in [*zip(A, B), *zip(P[:-1], P[1:])]:
        ts = np.concatenate([np.arange(1, 33) / 32, rng.uniform(0, 1, 8), [0.0]])
        np.testing.assert_array_equal(c._cloop.edge_states(a, b, ts), sp.interpolate(a, b, ts))
        assert c.edge_first_invalid(a, b, ts) == c.first_invalid(sp.interpolate(a, b, ts))


def test_edge_first_invalid_default_matches_the_c_loop():
    from pathmod.validity.base import Checker
    scene = load_scene("hook_rigid")
    c = scene.checker("mujoco", nthread=1)
    P = scene.original_path().states
    for a, b in zip(P[:-1], P[1:]):
        ts = np.arange(1, 301) / 300
        assert Checker.edge_first_invalid(c, a, b, ts) == c.edge_first_invalid(a, b, ts)
    with pytest.raises(ValueError, match="dimension"):
        c.edge_first_invalid(P[0][:3], P[1], ts)


@pytest.mark.parametrize("name", ["walls", "hook_rigid", "arm_shelf"])
def test_c_edges_interpolation_and_answers_are_numpys(name):
    from pathmod.validity.base import Checker
    scene = load_scene(name)
    c = scene.checker("mujoco", nthread=2)
    sp = scene.space
    P = scene.original_path().states
    rng = np.random.default_rng(2)
    noisy = np.array([sp.normalize(q) for q in P + rng.normal(size=P.shape) * 0.02])
    if sp.kind == "se3":
        noisy[::3, 3:] *= -1  # the same rotation, the other hemisphere
    res = (c.resolution, c.resolution / 4)
    for X in (P, noisy):
        edges = np.arange(len(X) - 1)
        d = sp.distance_many(X[:-1], X[1:])
        counts = np.stack([np.maximum(1, np.ceil(d / r - 1e-9)).astype(np.int64) for r in res], axis=1)
        # edge by edge and resolution by resolution, as motion.edge_states orders them per resolution
        for i in range(0, len(edges), 97):
            want, _ = edge_states(sp, X, edges[i:i + 1], res)
            np.testing.assert_array_equal(c._cloop.edges_states(X[i:i + 1], X[i + 1:i + 2], counts[i:i + 1]), want)
        before = c.stats.states
        got = c.edges_interior_valid(X, edges, res)
        assert 0 < c.stats.states - before <= int((counts - 1).sum())
        np.testing.assert_array_equal(got, Checker.edges_interior_valid(c, X, edges, res))
        assert not got.all()


def _colliding_states(scene, checker, n=400):
    """Colliding states on the original path and its edges, and a few valid ones."""
    P = scene.original_path().states
    E = np.concatenate([P, edge_states(scene.space, P, np.arange(len(P) - 1), (scene.resolution / 8,))[0]])
    bad = E[~checker.valid_batch(E)]
    return np.concatenate([bad[np.linspace(0, len(bad) - 1, min(n, len(bad))).astype(int)], E[:50]])


@pytest.mark.parametrize("name", ["walls", "hook_rigid", "jaco_shelf", "pusher_table"])
def test_contact_batch_equals_the_contacts_state_by_state(name):
    """One C call gives the very contacts ``contacts(q)`` gives per state (the retractor's
    corrections read them), and the free body's pose as mj_kinematics leaves it."""
    scene = load_scene(name)
    c = scene.checker("mujoco")
    assert c.engine == "c"
    Q = _colliding_states(scene, c)
    free = [j for j in range(c.model.njnt) if c.model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    joint = free[0] if free else -1
    body = int(c.model.jnt_bodyid[joint]) if free else -1
    b = c.contacts_batch(Q, body, joint)
    assert len(b.count) == len(Q) and b.count.sum() == len(b.depth) > len(Q) // 2
    at = np.concatenate([[0], np.cumsum(b.count)])
    d = mujoco.MjData(c.model)
    for i, q in enumerate(Q):
        want = c.contacts(q)
        assert b.count[i] == len(want)
        s = slice(at[i], at[i + 1])
        np.testing.assert_array_equal(b.depth[s], [x.depth for x in want])
        np.testing.assert_array_equal(b.normal[s].reshape(-1, 3), np.reshape([x.normal for x in want], (-1, 3)))
        np.testing.assert_array_equal(b.pos[s].reshape(-1, 3), np.reshape([x.pos for x in want], (-1, 3)))
        np.testing.assert_array_equal(b.agent_geom[s], [x.agent_geom for x in want])
        if free:
            d.qpos[:] = scene.full_qpos(q)
            mujoco.mj_kinematics(c.model, d)
            np.testing.assert_array_equal(b.xmat[i], d.xmat[body])
            np.testing.assert_array_equal(b.xanchor[i], d.xanchor[joint])
    assert (b.xmat is None) == (not free)
    # more contacts than the first buffer holds: asked again, whole
    tight = c._cloop.contacts(Q, c._agent_flags, body, joint, room=1)
    for x, y in zip(tight, (b.count, b.depth, b.normal, b.pos, b.agent_geom)):
        np.testing.assert_array_equal(x, y)
    assert c.contacts_batch(Q[:0]).count.shape == (0,)
    with pytest.raises(ValueError, match="dimension"):
        c.contacts_batch(np.zeros((2, scene.space.dim + 1)))


@pytest.mark.parametrize("name", ["walls", "hook_rigid", "arm_shelf", "jaco_shelf"])
def test_invalid_states_in_c_equal_the_materialised_ones(name):
    """The C collection of a chain's invalid states (nodes, then each grid's edge states) gives
    the default's rows bit for bit, in its order, and counts the same states."""
    from pathmod.validity.base import Checker
    scene = load_scene(name)
    c = scene.checker("mujoco")
    P = scene.original_path().states
    rng = np.random.default_rng(0)
    most = 0
    for lo in [*rng.integers(0, len(P) - 60, size=6), *np.flatnonzero(~c.valid_batch(P[:-60]))[::40]]:
        chain = P[lo:lo + 60:5]  # edges long enough for interior states
        for res, nodes in (((scene.resolution * 4,), True), ((scene.resolution, scene.resolution / 4), False)):
            s0 = c.stats.states
            got = c.invalid_states(chain, res, nodes)
            s1 = c.stats.states
            want = Checker.invalid_states(c, chain, res, nodes)
            assert s1 - s0 == c.stats.states - s1
            np.testing.assert_array_equal(got, want)
            most = max(most, len(got))
    assert most > 16  # more than the first buffer holds: asked again
    assert c.invalid_states(P[:1], (scene.resolution,), nodes=False).shape == (0, scene.space.dim)


def test_prebuild_compiles_both_loops_beside_the_load_once(tmp_path, monkeypatch):
    """A first run's C loops compile in a background thread (the command imports and reads its
    scene meanwhile); the loader waits for that build instead of starting its own, and a compiler
    that fails there is still the loader's error (issue #19)."""
    import subprocess
    import threading

    from pathmod.validity import cbuild
    monkeypatch.setenv("PATHMOD_CACHE", str(tmp_path / "c"))
    monkeypatch.setenv("PATHMOD_NO_PREBUILT", "1")  # the first-use build, as without an install-time one
    runs = []
    real_run = subprocess.run
    gate = threading.Event()

    def counted(cmd, *a, **kw):
        runs.append(cmd[-5])  # the source compiled
        gate.wait(60)  # held until the loader is waiting: it must not compile it too
        return real_run(cmd, *a, **kw)
    monkeypatch.setattr(cbuild.subprocess, "run", counted)
    cbuild.prebuild()
    srcs = ((cbuild.COLLIDE_SRC, "pathmod_collide"), (cbuild.DISTANCE_SRC, "pathmod_distance"))
    targets = {cbuild.plan(s, n)[0] for s, n in srcs}
    assert set(cbuild._building) == targets
    threading.Timer(0.5, gate.set).start()
    path = cloop._build()  # the loader's call: waits for the background thread
    assert path in targets and os.path.isfile(path)
    assert os.path.isfile(cbuild.build(*srcs[1]))
    assert sorted(runs) == sorted(s for s, _ in srcs) and not cbuild._building
    cbuild.prebuild()  # both built: nothing to do
    assert not cbuild._building and len(runs) == 2

    monkeypatch.setenv("PATHMOD_CACHE", str(tmp_path / "d"))
    monkeypatch.setenv("CC", "false")
    cbuild.prebuild()
    with pytest.raises(OSError, match="false failed"):
        cloop._build()
    assert not [f for f in os.listdir(tmp_path / "d") if not f.endswith(".so")]  # no temporary left


def test_the_build_plan_needs_no_mujoco_import():
    """The command line starts the compiler before importing MuJoCo: the plan finds the wheel's
    headers and library without it, and names the same library as after the import."""
    code = ("import sys\nfrom pathmod.validity import cbuild\nt = cbuild.plan(cbuild.COLLIDE_SRC, 'x')[0]\n"
            "assert 'mujoco' not in sys.modules and 'numpy' not in sys.modules\nimport mujoco\n"
            "assert cbuild.plan(cbuild.COLLIDE_SRC, 'x')[0] == t\nprint('ok')")
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "ok", r.stderr


def test_se3_params_are_the_pair_params_and_distance_counts_bit_for_bit():
    """``CLoop.se3_params`` (one dot product per edge for both) gives ``_pair_params``'s values
    and the part counts ``space.distance_many`` gives, on random, nearly equal and
    opposite-hemisphere pairs: so the C loop checks the same states."""
    from pathmod.validity.motion import part_counts
    scene = load_scene("walls")
    c = scene.checker("mujoco")
    sp = scene.space
    rng = np.random.default_rng(7)
    A, B = sp.sample_uniform(rng, 30000), sp.sample_uniform(rng, 30000)
    B[:10000] = sp.normalize(A[:10000] + rng.normal(size=(10000, 7)) * 10.0 ** rng.uniform(-9, -1, (10000, 1)))
    B[10000:15000, 3:] *= -1
    B[15000:15100] = A[15000:15100]
    res = (c.resolution * 4, c.resolution, c.resolution / 4)
    got = c._cloop.se3_params(A, B, res, sp.rotation_weight)
    for x, y in zip(got[:5], c._cloop._pair_params(A, B)):
        np.testing.assert_array_equal(x, y)
    d = sp.distance_many(A, B)
    np.testing.assert_array_equal(got[5], np.stack([part_counts(d, r) for r in res], axis=1))


def _extend_runs(sc, use_c: bool, seed: int):
    """Two trees grown by random extends and connects (Coarse and SparseSearch, a deadline that
    has passed included), in C or in Python: their nodes, parents, the answers and the counts."""
    import math
    from pathmod.search_checks import Coarse, SparseSearch
    from pathmod.strategies.rrt_connect import RRTConnect, Tree
    checker = sc.checker()
    q = sc.original_path().states
    rng = np.random.default_rng(seed)
    out, trees = [], []
    for motions in (Coarse(checker), SparseSearch(checker)):
        rrt = RRTConnect(checker, 0.1 * sc.space.extent, math.inf, motions)
        assert (rrt._c is not None) or not use_c
        if not use_c:
            rrt._c = None
        ta, tb = Tree(q[0].copy()), Tree(q[-1].copy())
        s0 = (checker.stats.states, checker.stats.edges)
        for k in range(150):  # past 64 nodes: the C trees grow
            target = sc.space.sample_uniform(rng, 1)[0]
            status, i = rrt.extend(ta, target)
            out.append((status, i))
            if k % 3 == 0:
                rrt.deadline = -math.inf if k % 9 == 0 else math.inf  # a passed deadline: one step
                out.append(rrt.connect(tb, ta.q[i]))
            ta, tb = tb, ta
        trees.append((ta.q[:ta.n].tobytes(), ta.parent[:ta.n].tolist(), tb.q[:tb.n].tobytes(),
                      tb.parent[:tb.n].tolist(), checker.stats.states - s0[0], checker.stats.edges - s0[1]))
    return out, trees


@pytest.mark.parametrize("name", ["arm_shelf", "pusher_table", "two_jacos"])
def test_c_extend_and_connect_are_the_python_steps_bit_for_bit(name, tmp_path):
    """RRT-Connect's extend and connect in C (``cloop.Extender``, used for a coarse search in
    joint space) grow the same trees as the Python steps, with the same checks counted; 4, 7
    and 12 joints (numpy sums 8 squares or more pairwise)."""
    if name == "two_jacos":
        from benchmarks.support.cells import CELLS
        sc = load_scene(CELLS[name](str(tmp_path)))
        from benchmarks.support.cells import cell_original
        q = cell_original(sc)
        sc.original_factory = lambda s, q=q: q
    else:
        sc = load_scene(name)
    for seed in (0, 1):
        c, py = _extend_runs(sc, True, seed), _extend_runs(sc, False, seed)
        assert c == py
        assert {s for s, _ in c[0]} == {0, 1, 2}  # trapped, advanced and reached, all compared
        assert max(len(t[1]) for t in c[1]) > 64


def test_c_extend_leaves_a_nan_target_to_python():
    """A step numpy would answer by its NaN rules is taken in Python (``Extender.PYTHON``)."""
    import math
    from pathmod.search_checks import Coarse
    from pathmod.strategies.rrt_connect import RRTConnect, Tree
    sc = load_scene("arm_shelf")
    checker = sc.checker()
    rrt = RRTConnect(checker, 0.1 * sc.space.extent, math.inf, Coarse(checker))
    tree = Tree(sc.original_path().states[0].copy())
    target = np.full(sc.space.dim, np.nan)
    assert rrt._c.run(tree, target, False, math.inf)[0] == rrt._c.PYTHON and tree.n == 1
    with pytest.raises(ValueError):  # what the Python steps say of it
        rrt.extend(tree, target)
    rrt._c = None
    with pytest.raises(ValueError):
        rrt.extend(tree, target)


def test_c_connect_deadline_is_on_the_callers_clock(monkeypatch):
    """A service worker's ``time.monotonic`` leaves out the seconds it was held stopped
    (services/workers.py); the C connect compares with CLOCK_MONOTONIC, so the deadline it is
    given is moved onto that clock. Unmoved, a worker once paused 1,000 s would stop every
    connect after one step: the same seed, another path."""
    import math
    import time
    from pathmod.search_checks import Coarse
    from pathmod.strategies.rrt_connect import RRTConnect, Tree
    sc = load_scene("arm_shelf")
    checker = sc.checker()
    q = sc.original_path().states
    rng = np.random.default_rng(0)
    targets = sc.space.sample_uniform(rng, 40)

    def connects(deadline):
        rrt = RRTConnect(checker, 0.1 * sc.space.extent, deadline, Coarse(checker))
        assert rrt._c is not None
        tree = Tree(q[0].copy())
        return [(rrt.connect(tree, t), tree.n) for t in targets]

    free = connects(math.inf)
    assert max(n for _, n in free) > len(targets) + 1  # some connect took several steps
    real = time.monotonic
    monkeypatch.setattr(time, "monotonic", lambda: real() - 1000.0)
    assert connects(time.monotonic() + 600.0) == free
