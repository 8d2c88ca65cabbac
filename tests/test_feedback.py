"""(Over 400 lines: one scene fixture set shared by every feedback property.)

Collision feedback (pathmod.feedback): the proxy never enters an obstacle, the normal points out
of it, the distance within the margin comes before contact. Real MuJoCo scenes, checked with the
scene's own checker (and its strict, 4x finer re-check)."""

from __future__ import annotations

import json
import math
import os

import mujoco
import numpy as np
import pytest
from conftest import run_cli

from pathmod.feedback import Feedback, FeedbackSettings
from pathmod.scene import Scene
from pathmod.scenes import load_scene
from pathmod.space import quat_from_rotvec, quat_mul


def dense(scene, states, step):
    """Device samples along a path, at most ``step`` apart (a device at 1 kHz)."""
    out = [states[0]]
    for a, b in zip(states[:-1], states[1:]):
        n = max(1, math.ceil(scene.space.distance(a, b) / step))
        out.extend(scene.space.interpolate(a, b, np.arange(1, n + 1) / n))
    return np.array(out)


def drive(fb, device):
    return [fb.step(q) for q in device]


def assert_proxy_path_valid(scene, proxies):
    P = np.array(proxies)
    checker = scene.checker()
    assert checker.valid_batch(P).all(), "a proxy state is in collision"
    assert checker.edges_valid(P).all(), "a proxy edge is in collision"
    strict = scene.checker(resolution=scene.resolution / 4)
    assert strict.edges_valid(P).all(), "a proxy edge fails the strict (4x finer) re-check"


def pusher() -> Scene:
    import gymnasium
    path = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", "pusher.xml")
    return Scene.from_file(path, agent="r_shoulder_pan_link")


# --- the proxy never enters an obstacle ---------------------------------------------------------
@pytest.mark.parametrize("name", ["walls", "hook_rigid", "narrow", "arm_shelf", "maze"])
@pytest.mark.parametrize("step", [0.1, 3.0])  # x resolution per frame: a slow hand, and jumps
def test_proxy_never_enters_an_obstacle_on_the_original_paths(name, step):
    scene = load_scene(name)
    device = dense(scene, scene.original_path().states, step * scene.resolution)
    checker = scene.checker()
    assert not checker.valid_batch(device).all()  # the device does go through obstacles
    res = drive(Feedback(scene), device)
    assert_proxy_path_valid(scene, [r.proxy for r in res])
    assert any(r.in_contact for r in res)
    assert all(r.searches <= 2 * FeedbackSettings().max_searches for r in res)


@pytest.mark.parametrize("name", ["walls", "hook_rigid", "arm_shelf"])
def test_proxy_stays_valid_under_a_jittery_hand(name):
    """A seeded random walk that keeps pushing into obstacles from every side (corners too)."""
    scene = load_scene(name)
    rng = np.random.default_rng(7)
    orig = scene.original_path().states
    base = dense(scene, orig, scene.resolution)[::8]
    device = []
    for q in base:
        for d in scene.space.random_directions(rng, 6):
            device.append(scene.space.enforce_bounds(scene.space.step(q, d, rng.uniform(0, 2) * scene.resolution)))
    device = dense(scene, np.array(device), 0.5 * scene.resolution)
    res = drive(Feedback(scene), device)
    assert_proxy_path_valid(scene, [r.proxy for r in res])


def test_proxy_on_a_model_nobody_here_wrote():
    """gymnasium's 7-joint pusher arm swung through its table by a seeded smooth random motion."""
    scene = pusher()
    rng = np.random.default_rng(3)
    keys = scene.space.sample_uniform(rng, 12)
    device = dense(scene, keys, 0.5 * scene.resolution)
    checker = scene.checker()
    assert not checker.valid_batch(device).all()
    start = keys[0] if checker.is_valid(keys[0]) else scene.model.qpos0[scene.qpos_adr]
    res = drive(Feedback(scene, start=start), device)
    assert_proxy_path_valid(scene, [r.proxy for r in res])
    assert sum(r.in_contact for r in res) > 10


def test_proxy_follows_the_device_in_free_space_and_comes_back_after_contact():
    scene = load_scene("walls")
    fb = Feedback(scene)
    x = np.linspace(0.0, 2.5, 600)  # into the first wall (face at x = 2.4 - 0.15 for the cube)...
    x = np.concatenate([x, x[::-1]])  # ...and back out
    device = np.tile(scene.start, (len(x), 1))
    device[:, 0] = x
    res = drive(fb, device)
    for q, r in zip(device, res):
        if q[0] < 2.2:  # far from the wall: the proxy is the device
            assert np.array_equal(r.proxy, q) and not r.in_contact and r.depth == 0.0
    checker = scene.checker()
    inside = [(q, r) for q, r in zip(device, res) if not checker.is_valid(q)]
    assert inside and all(r.in_contact for _, r in inside)
    for q, r in inside:  # the device's depth is the checker's, the proxy is held at the face
        assert r.depth == pytest.approx(checker.penetration(q)[0], abs=1e-12)
        assert 2.25 - 1e-3 < r.proxy[0] <= 2.25
    assert np.array_equal(res[-1].proxy, device[-1])


def test_proxy_slides_along_the_wall():
    """Pushing into the wall while moving sideways: the proxy follows the sideways part."""
    scene = load_scene("walls")
    fb = Feedback(scene)
    device = np.tile(scene.start, (400, 1))
    device[:, 0] = np.linspace(2.0, 2.4, 400)
    device[:, 1] = np.linspace(-0.3, -0.1, 400)
    res = drive(fb, device)
    last = res[-1]
    assert last.in_contact
    assert last.proxy[1] == pytest.approx(device[-1, 1], abs=1e-6)  # slid all the way sideways
    assert last.proxy[0] == pytest.approx(2.25, abs=1e-3)  # held at the face


@pytest.mark.parametrize("name", ["arm_shelf", "hook_rigid"])
def test_a_proxy_held_by_a_surface_keeps_sliding_for_a_few_checks(name):
    """The device runs through the obstacles along the original path: in the frames an obstacle
    holds the proxy back, it still moves on (sliding; before the skin, the arm's proxy caught on
    the collider's 1e-7 tolerance and stood still in 464 of its 625 contact frames, at 10
    collision calls each), and the surface it rests on is handed to the next frame, so a frame
    costs a few calls, not a search to find the surface again."""
    scene = load_scene(name)
    device = dense(scene, scene.original_path().states, 0.5 * scene.resolution)
    res = drive(Feedback(scene), device)
    held = [i for i, r in enumerate(res) if r.in_contact]
    assert len(held) > 100
    still = sum(np.array_equal(res[i].proxy, res[i - 1].proxy) for i in held if i > 0)
    assert still <= 0.05 * len(held), (still, len(held))
    assert np.median([res[i].checks for i in held]) <= 4
    assert_proxy_path_valid(scene, [r.proxy for r in res])


def test_a_proxy_pushed_into_a_face_stays_a_skin_off_it_for_one_check():
    """Walls: pushed straight and sideways into the first wall, the proxy rests a skin (0.2 mm)
    off the face, every frame one collision call at the device plus one move along the face."""
    scene = load_scene("walls")
    fb = Feedback(scene)
    assert fb.skin == pytest.approx(2e-4)
    device = np.tile(scene.start, (400, 1))
    device[:, 0] = np.linspace(2.0, 2.4, 400)
    device[:, 1] = np.linspace(-0.3, -0.1, 400)
    res = drive(fb, device)
    held = [r for r in res if r.in_contact]
    assert len(held) > 100 and all(r.checks <= 2 for r in held)
    assert all(2.25 - 3 * fb.skin <= r.proxy[0] < 2.25 for r in held[5:])


# --- feedback direction ---------------------------------------------------------------------------
def pair_distance(checker, q, contact) -> float:
    """Signed distance of one contact's geom pair at ``q`` (negative: penetration)."""
    m, d = checker.model, mujoco.MjData(checker.model)
    d.qpos[checker.adr] = q
    mujoco.mj_kinematics(m, d)
    return mujoco.mj_geomDistance(m, d, contact.world_geom, contact.agent_geom, 1.0, None)


@pytest.mark.parametrize("name", ["walls", "hook_rigid", "narrow"])
def test_normal_points_out_of_the_obstacle(name):
    """``normal`` is the deepest contact's, pointing out of the obstacle: translating the body
    along it separates that pair."""
    scene = load_scene(name)
    checker = scene.checker()
    device = dense(scene, scene.original_path().states, 0.1 * scene.resolution)
    fb = Feedback(scene)
    tested = 0
    for q in device[::8]:
        r = fb.step(q)
        if r.depth == 0:
            continue
        c = max(checker.contacts(q), key=lambda c: c.depth)
        assert r.depth == pytest.approx(c.depth, abs=1e-12)
        assert np.allclose(r.normal, c.normal, atol=1e-12) and abs(np.linalg.norm(r.normal) - 1) < 1e-9
        moved = q.copy()
        moved[:3] += 0.25 * r.depth * r.normal
        assert pair_distance(checker, moved, c) > pair_distance(checker, q, c)
        tested += 1
    assert tested > 20


def test_normal_and_pull_move_the_arm_out_of_the_shelf():
    """Joint space: moving the deepest contact point along ``normal`` (joints along J^T n)
    separates its pair; ``pull`` is the joint displacement from the device to the proxy."""
    scene = load_scene("arm_shelf")
    checker = scene.checker()
    device = dense(scene, scene.original_path().states, 0.1 * scene.resolution)
    fb = Feedback(scene)
    m, d = checker.model, mujoco.MjData(checker.model)
    jacp = np.zeros((3, m.nv))
    tested = pulled = 0
    for q in device[::2]:
        r = fb.step(q)
        if r.depth == 0:
            continue
        c = max(checker.contacts(q), key=lambda c: c.depth)
        assert np.allclose(r.normal, c.normal, atol=1e-12)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jac(m, d, jacp, None, c.pos, int(m.geom_bodyid[c.agent_geom]))
        g = jacp.T @ r.normal
        assert pair_distance(checker, q + 1e-4 * g / np.linalg.norm(g), c) > pair_distance(checker, q, c)
        tested += 1
        assert np.allclose(q + r.pull, r.proxy, atol=1e-12)
        pulled += r.in_contact
    assert tested > 10 and pulled > 10


def test_pull_is_the_se3_displacement_from_the_device_to_the_proxy():
    scene = load_scene("hook_rigid")
    fb = Feedback(scene)
    n = 0
    for q in dense(scene, scene.original_path().states, 0.2 * scene.resolution):
        r = fb.step(q)
        assert np.allclose(q[:3] + r.pull[:3], r.proxy[:3], atol=1e-9)
        # the rotation vector is in the world frame: exp(pull) * q_device = q_proxy
        rot = quat_mul(quat_from_rotvec(r.pull[3:]), q[3:])
        assert min(np.abs(rot - r.proxy[3:]).max(), np.abs(rot + r.proxy[3:]).max()) < 1e-9
        n += r.in_contact
    assert n > 100


# --- distance within the margin, before contact ---------------------------------------------------
def test_distance_is_reported_within_the_margin_before_contact():
    scene = load_scene("walls")
    margin = 0.2
    fb = Feedback(scene, FeedbackSettings(margin=margin))
    x = np.linspace(1.5, 2.3, 801)
    seen_first = None
    for i, xi in enumerate(x):
        q = scene.start.copy()
        q[0] = xi
        r = fb.step(q)
        gap = 2.25 - xi  # the cube's face to the wall's face
        if abs(gap - margin) < 1e-9:
            continue  # at the margin itself either answer is right
        if gap > margin:
            assert r.distance == math.inf and not r.in_contact
        elif gap > 1e-9:
            assert r.distance == pytest.approx(gap, abs=1e-6) and not r.in_contact
            assert np.allclose(r.normal, [-1, 0, 0], atol=1e-6)
            seen_first = i if seen_first is None else seen_first
        elif gap < -1e-9:
            assert r.in_contact and r.distance < 1e-3
    assert seen_first is not None and seen_first < 801 - 100


def brute_distance(scene, cap):
    """q -> the smallest mj_geomDistance over all agent-world pairs (capped at ``cap``)."""
    checker = scene.checker()
    m, d = checker.model, mujoco.MjData(checker.model)
    agent = [g for g in range(m.ngeom) if np.isin(m.geom_bodyid[g], scene.agent_bodies)]
    world = [g for g in range(m.ngeom) if g not in agent]

    def dist(q):
        d.qpos[scene.qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        return min(mujoco.mj_geomDistance(m, d, w, a, cap, None) for a in agent for w in world)
    return dist


@pytest.mark.parametrize("name", ["hook_rigid", "arm_shelf"])
def test_distance_matches_mujoco_geom_distance(name):
    """Within the margin, the reported distance is the smallest mj_geomDistance over all
    agent-world pairs at the proxy (brute force), and inf beyond."""
    scene = load_scene(name)
    fb = Feedback(scene)
    dist = brute_distance(scene, fb.margin)
    device = dense(scene, scene.original_path().states, 0.2 * scene.resolution)
    compared = 0
    for q in device[::7]:
        r = fb.step(q)
        best = dist(r.proxy)
        if best < fb.margin - 1e-9:
            assert r.distance == pytest.approx(max(best, 0.0), abs=1e-7)
            compared += 1
        else:
            assert r.distance == math.inf
    assert compared > 20


@pytest.mark.parametrize("name", ["jaco_shelf", "pusher_table"])
def test_distance_is_the_checkers_on_models_nobody_here_wrote(name):
    """The distance is measured over the pairs the checker tests (validity/pairs.py): on the
    Jaco, contact bits alone also paired link_1 and ring_1 with the base they hang from (always
    touching), and the distance read 0 at the start, 0.075 from anything the checker sees."""
    scene = load_scene(name)
    fb, checker = Feedback(scene), scene.checker()
    assert checker.supports_distance
    device = dense(scene, scene.original_path().states, 0.2 * scene.resolution)
    compared = beyond = 0
    for q in device[::11]:
        r = fb.step(q)
        best = float(checker.distance(r.proxy))
        if best < fb.margin - 1e-6:
            assert r.distance == pytest.approx(max(best, 0.0), abs=1e-5)
            compared += 1
        elif best > fb.margin + 1e-6:
            assert r.distance == math.inf
            beyond += 1
    assert beyond > 10
    r = Feedback(scene).step(scene.start)
    assert (r.distance == math.inf) == (float(checker.distance(scene.start)) > fb.margin)


@pytest.mark.parametrize("name", ["arm_shelf", "hook_rigid"])
def test_gradient_is_how_fast_the_distance_grows(name):
    """Within the margin, ``gradient`` is the nearest distance's derivative over the proxy's
    tangent motion (pull's coordinates): a small step along it opens the gap by |gradient|^2 per
    unit step, as finite differences of the brute-force distance say; zeros beyond the margin."""
    scene = load_scene(name)
    fb = Feedback(scene)
    dist = brute_distance(scene, 10 * fb.margin)

    def moved(q, dq):
        if scene.space.kind != "se3":
            return q + dq
        out = q.copy()
        out[:3] += dq[:3]
        out[3:] = quat_mul(quat_from_rotvec(dq[3:]), q[3:])  # world-frame rotation vector
        return out
    compared = 0
    for q in dense(scene, scene.original_path().states, 0.2 * scene.resolution)[::11]:
        r = fb.step(q)
        g = r.gradient
        if not math.isfinite(r.distance):
            assert not g.any()
            continue
        if r.distance < 1e-3 * fb.margin:
            continue  # touching: the witness direction is the collider's, not a smooth gradient
        h = 1e-4 * fb.margin / np.linalg.norm(g) ** 2
        rate = (dist(moved(r.proxy, h * g)) - dist(moved(r.proxy, -h * g))) / (2 * h)
        assert rate == pytest.approx(float(g @ g), rel=0.05)
        compared += 1
    assert compared > 10


# --- input and settings ---------------------------------------------------------------------------
def test_bad_input_is_a_clear_error_and_leaves_the_proxy_alone():
    scene = load_scene("walls")
    fb = Feedback(scene)
    fb.step(scene.start)
    before = fb.proxy
    for bad, msg in ((np.zeros(6), "dimension 7"), (np.full(7, np.nan), "NaN"), ([0, 0, 0, 0, 0, 0, 0], "zero quaternion"),
                     ("garbage", "convert")):
        with pytest.raises(ValueError, match=msg):
            fb.step(bad)
    assert np.array_equal(fb.proxy, before)
    for kw in ({"margin": -1.0}, {"max_travel": 0.0}, {"max_searches": 0}, {"stiffness": math.nan}, {"skin": -1e-3}):
        with pytest.raises(ValueError):
            FeedbackSettings(**kw)


def test_a_first_sample_in_collision_starts_the_proxy_at_the_scene_start():
    scene = load_scene("walls")
    q = scene.start.copy()
    q[0] = 2.5  # inside the first wall
    r = Feedback(scene).step(q)
    assert r.depth > 0 and scene.checker().is_valid(r.proxy)
    assert scene.space.distance(r.proxy, scene.start) <= scene.resolution + 1e-12  # one frame's travel
    with pytest.raises(ValueError, match="valid configuration"):
        Feedback(scene, start=q)


def test_bench_feedback_prints_its_table(tmp_path):
    out = tmp_path / "fb.json"
    r = run_cli("bench", "feedback", "--seconds", "0.5", "--scenes", "walls,arm_shelf", "--seeds", "1", "--json", out)
    assert r.returncode == 0, r.stderr
    assert "p99 us" in r.stdout and "walls" in r.stdout and "arm_shelf" in r.stdout
    res = json.loads(out.read_text())["results"]
    assert [x["scene"] for x in res] == ["walls", "arm_shelf"] and all(x["frames"] == 500 for x in res)
    assert all(0 < x["p50_us"] <= x["p99_us"] <= x["max_us"] for x in res)
    # the floor: a bare loop paced the same way ran at the same time, and its misses are subtracted
    assert "floor" in r.stdout and "step share" in r.stdout
    for x in res:
        # the floor runs one priority below the step's loop (it never delays it), otherwise alike
        want = x["granted"].replace("SCHED_FIFO 10,", "SCHED_FIFO 9,")
        assert 0 < x["floor"]["frames"] <= 500 and x["floor"]["granted"] == want
        assert x["excess_share"] == pytest.approx(x["missed_share"] - x["floor"]["missed_share"])
        assert 0 <= x["missed_with_floor"] <= x["missed"] and x["stalls"] >= 0 and x["stalled_ms"] >= 0
        assert x["steal_ms"] is None or x["steal_ms"] >= 0
    assert "steal ms" in r.stdout and "shared" in r.stdout and "load average" in r.stdout


def test_missed_frames_and_stalls_are_counted():
    """A stall of 5 ms: the frame it hit and the 4 after it (catching up) start late and miss;
    one run of late frames, 5 ms lost. A slow step alone misses without a stall."""
    from benchmarks.support.feedback_loop import misses
    woke, cost = np.zeros(100), np.full(100, 50e-6)
    woke[10:15] = [5e-3, 4e-3, 3e-3, 2e-3, 1e-3]
    cost[50] = 1.2e-3
    m = misses(woke, cost)
    assert m["missed"] == 6 and m["missed_woke_late"] == 5 and m["stalls"] == 1
    assert m["stalled_ms"] == pytest.approx(5.0) and m["missed_share"] == pytest.approx(0.06)


def test_the_floor_measured_apart():
    from benchmarks.support.feedback_loop import run_scene
    r = run_scene("walls", 0.2, floor="apart")
    fl = r["floor"]
    assert r["floor_mode"] == "apart" and fl["frames"] == fl["before"]["frames"] + fl["after"]["frames"] > 0
    assert fl["missed"] == fl["before"]["missed"] + fl["after"]["missed"] and "missed_with_floor" not in r
    with pytest.raises(ValueError, match="floor"):
        run_scene("walls", 0.1, floor="sometimes")
