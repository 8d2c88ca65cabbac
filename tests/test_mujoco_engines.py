"""MujocoChecker's batch engines (C loop, mujoco.batch, Python loop) give identical answers."""

from __future__ import annotations

import numpy as np
import pytest

from pathmod.scenes import builtin_names, load_scene
from pathmod.validity import cloop
from pathmod.validity.mujoco_checker import MujocoChecker


def engines_available():
    out = ["loop", "batch"]
    if cloop.load() is not None:
        out.append("c")
    return out


@pytest.mark.parametrize("name", builtin_names())
def test_engines_identical_on_random_configs(name):
    scene = load_scene(name)
    rng = np.random.default_rng(5)
    Q = scene.space.sample_uniform(rng, 5000)
    # also configurations from the original path (collisions in the right places)
    Q = np.concatenate([Q, scene.original_path().states])
    ref = scene.checker("mujoco", engine="loop").valid_batch(Q)
    assert 0.05 < ref.mean() < 0.98
    for engine in engines_available():
        for nthread in (1, 2):
            c = scene.checker("mujoco", engine=engine, nthread=nthread, batch_size=1000)
            assert c.engine == engine
            np.testing.assert_array_equal(c.valid_batch(Q), ref, err_msg=f"{engine} x{nthread}")
            # small batches (below the threshold) and odd sizes go through the same answers
            for k in (1, 7, 9, 1001):
                np.testing.assert_array_equal(c.valid_batch(Q[:k]), ref[:k])
            assert c.stats.states == len(Q) + 1 + 7 + 9 + 1001


def test_c_loop_builds_here():
    # with a C compiler present the fast path must not silently vanish
    import os
    import shutil
    if shutil.which(os.environ.get("CC", "cc")) is None:
        pytest.skip("no C compiler: the MuJoCo checker falls back to mujoco.batch")
    assert cloop.load() is not None, cloop.load.error
    scene = load_scene("walls")
    assert scene.checker("mujoco").engine == "c"


def test_engine_errors_and_edges():
    scene = load_scene("walls")
    with pytest.raises(ValueError, match="unknown engine"):
        MujocoChecker(scene, 0.01, engine="gpu")
    c = scene.checker("mujoco")
    assert c.valid_batch(np.zeros((0, 7))).shape == (0,)
    with pytest.raises(ValueError):
        c.valid_batch(np.zeros((20, 3)))  # wrong dimension
    # contacts and penetration still come from the per-configuration path
    q = scene.original_path().states
    bad = q[~c.valid_batch(q)][0]
    depth, normal = c.penetration(bad)
    assert depth > 0 and abs(np.linalg.norm(normal) - 1) < 1e-9


def test_joint_space_agent_through_c_loop():
    from pathmod.scene import Scene
    xml = """<mujoco><compiler angle="radian"/><worldbody>
      <geom type="box" size="0.1 0.3 0.5" pos="0.6 0 0.5"/>
      <body name="l1" pos="0 0 0.4"><joint type="hinge" axis="0 0 1" range="-3 3"/>
        <geom type="box" pos="0.2 0 0" size="0.2 0.04 0.04"/>
        <body pos="0.4 0 0"><joint type="hinge" axis="0 1 0" range="-2 2"/>
          <geom type="box" pos="0.2 0 0" size="0.2 0.04 0.04"/></body></body></worldbody></mujoco>"""
    scene = Scene.from_xml(xml, name="arm", agent="l1")
    Q = scene.space.sample_uniform(np.random.default_rng(2), 3000)
    ref = scene.checker("mujoco", engine="loop").valid_batch(Q)
    assert 0.05 < ref.mean() < 0.98
    for engine in engines_available():
        np.testing.assert_array_equal(scene.checker("mujoco", engine=engine).valid_batch(Q), ref)


def test_c_loop_builds_into_a_fresh_cache(tmp_path):
    import os
    import shutil
    import subprocess
    import sys
    if shutil.which(os.environ.get("CC", "cc")) is None:
        pytest.skip("no C compiler")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    # the first-use build, as on an install that did not build the loops
    env = dict(os.environ, PATHMOD_CACHE=str(tmp_path), PYTHONPATH=root, PATHMOD_NO_PREBUILT="1")
    code = "from pathmod.validity import cloop; import sys; sys.exit(0 if cloop.load() else cloop.load.error)"
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert [f for f in os.listdir(tmp_path) if f.endswith(".so")]
    # an unusable cache directory is a fallback, not a crash
    env["PATHMOD_CACHE"] = "/proc/no/such/dir"
    code = ("from pathmod.scenes import load_scene; c = load_scene('walls').checker();"
            "print(c.engine)")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "batch", r.stderr
