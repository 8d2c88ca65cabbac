"""The canary that refuses a MuJoCo whose contacts are wrong for the checker's collision model."""

from __future__ import annotations

import copy

import mujoco
import pytest

from pathmod.scene import Scene
from pathmod.validity import mujoco_checker, mujoco_support


@pytest.fixture
def fresh(monkeypatch):
    monkeypatch.setattr(mujoco_support, "_verified", None)
    monkeypatch.setattr(mujoco_support, "_engines_ok", set())


@pytest.fixture
def deaf_models(monkeypatch):
    """Patch the checker's collision model so mj_collision reports nothing (every geom's bits off)."""
    real = mujoco_checker.collision_model

    def deaf(scene):
        m = real(scene)
        m.geom_contype[:] = 0
        m.body_contype[:] = 0
        return m

    return lambda: monkeypatch.setattr(mujoco_checker, "collision_model", deaf)


def test_the_installed_mujoco_passes(fresh):
    mujoco_support.verify(mujoco_checker.MujocoChecker, Scene)
    assert mujoco_support._verified == mujoco.__version__
    assert mujoco_support.TESTED[0] <= mujoco_support.version() < mujoco_support.TESTED[1]


def test_a_collision_model_that_loses_contacts_is_refused(fresh, deaf_models):
    deaf_models()
    with pytest.raises(RuntimeError, match="reports wrong contacts.*refuses.*pip install 'mujoco>="):
        mujoco_support.verify(mujoco_checker.MujocoChecker, Scene)
    assert mujoco_support._verified is None


def test_stale_per_body_filters_are_caught_where_mujoco_culls_by_them(fresh, monkeypatch):
    """The bug 4.2 exposed: without the refresh, this MuJoCo's mj_collision loses the canary's
    contacts, and the canary says so (skipped on releases that never read the aggregates)."""

    scene = Scene.from_xml(mujoco_support._CANARY, name="canary", agent="agent")
    m = copy.copy(mujoco_checker.collision_model(scene))
    d = mujoco.MjData(m)
    d.qpos[:3] = [0.9, 0, 0]
    m.body_contype[:] = scene.model.body_contype  # stale, as before the fix
    m.body_conaffinity[:] = scene.model.body_conaffinity
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    if d.ncon:
        pytest.skip(f"mujoco {mujoco.__version__} does not cull by per-body filters")
    monkeypatch.setattr(mujoco_checker, "refresh_body_filters", lambda m: None)
    with pytest.raises(RuntimeError, match="wrong contacts"):
        mujoco_support.verify(mujoco_checker.MujocoChecker, Scene)


def test_a_release_outside_the_tested_range_warns(fresh, monkeypatch):
    monkeypatch.setattr(mujoco_support, "TESTED", ((1, 0), (1, 1)))
    with pytest.warns(RuntimeWarning, match="outside the range"):
        mujoco_support.verify(mujoco_checker.MujocoChecker, Scene)


def test_a_checker_verifies_the_engines_it_answers_with(fresh, monkeypatch, deaf_models):
    """A checker runs the canary on its own engine and the Python loop behind its contacts, not on
    mujoco.batch it never uses (issue #19: that engine's import and model were loading time); a
    release that gets its engine wrong is still refused before it answers."""
    from pathmod.scenes import load_scene
    scene = load_scene("walls")
    built = []
    real = mujoco_checker.MujocoChecker.__init__

    def spy(self, *a, **kw):
        built.append(kw.get("engine", "auto"))
        real(self, *a, **kw)
    monkeypatch.setattr(mujoco_checker.MujocoChecker, "__init__", spy)
    c = mujoco_checker.MujocoChecker(scene, 0.05)
    assert "batch" not in built and c.engine in built and "loop" in built
    assert {e for _, e in mujoco_support._engines_ok} == {c.engine, "loop"}
    assert mujoco_support._verified is None  # not every engine: a later batch checker verifies its own
    mujoco_checker.MujocoChecker(scene, 0.05)  # verified once per process and engine
    assert built.count("loop") == 1
    mujoco_checker.MujocoChecker(scene, 0.05, engine="batch")
    assert built.count("batch") == 2  # that checker, and the canary's on its engine

    monkeypatch.setattr(mujoco_support, "_engines_ok", set())
    deaf_models()
    with pytest.raises(RuntimeError, match="reports wrong contacts"):
        mujoco_checker.MujocoChecker(scene, 0.05)
