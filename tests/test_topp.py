"""pathmod.topp: TOPP-RA's passes and the trajectory sampler in C, against toppra's own passes
and numpy's sampling on the same problems, and on a problem solved by hand."""

from __future__ import annotations

import numpy as np
import pytest

from pathmod import topp
from pathmod import trajectory as tj
from pathmod.scenes import load_scene

pytestmark = pytest.mark.skipif(not topp.available(), reason=f"no C passes: {topp.error}")


def test_bang_bang_by_hand():
    """|s-ddot| <= 1 on [0, 1] from rest to rest: x = s-dot^2 = 2 min(s, 1 - s) exactly."""
    s = np.linspace(0.0, 1.0, 201)
    ones = np.ones((len(s), 1))
    x, u, K = topp.solve(s, ones, 0 * ones, [-1.0], [1.0], np.full(len(s), 1e9), 0.0, 0.0)
    assert np.allclose(x, 2 * np.minimum(s, 1 - s), atol=1e-12)
    assert np.allclose(u, np.where(s[:-1] < 0.5, 1.0, -1.0))
    assert np.all(K[:, 0] <= x + 1e-12) and np.all(x <= K[:, 1] + 1e-12)
    # a speed cap of 0.5 (x <= 0.25): accelerate, cruise, brake
    x, _, _ = topp.solve(s, ones, 0 * ones, [-1.0], [1.0], np.full(len(s), 0.25), 0.0, 0.0)
    assert np.allclose(x, np.minimum(0.25, 2 * np.minimum(s, 1 - s)), atol=1e-12)
    # a start faster than the path can stop from: no time law
    with pytest.raises(topp.ToppFailed, match="start speed"):
        topp.solve(s, ones, 0 * ones, [-1.0], [1.0], np.full(len(s), 1e9), 1.5 ** 2, 0.0)
    # a speed bound of 0 in the middle: the controllable set is empty there
    cap = np.full(len(s), 1e9)
    cap[100] = -1.0
    with pytest.raises(topp.ToppFailed, match="empty at grid point 100"):
        topp.solve(s, ones, 0 * ones, [-1.0], [1.0], cap, 0.0, 0.0)


def test_passes_agree_with_toppra_on_an_arm_path():
    """The Jaco-sized problem toppra solves itself (its spline, its velocity and acceleration
    constraints with the interpolation scheme): the same s-dot at every grid point."""
    import toppra
    import toppra.algorithm as algo
    import toppra.constraint as constraint
    toppra.setup_logging("ERROR")
    rng = np.random.default_rng(3)
    way = np.cumsum(rng.normal(0, 0.4, (12, 6)), axis=0)
    spl = toppra.SplineInterpolator(np.linspace(0, 1, len(way)), way)
    vmax, amax = np.full(6, 1.5), np.full(6, 6.0)
    grid = np.linspace(0, 1, 801)
    pv = constraint.JointVelocityConstraint(np.stack([-vmax, vmax], 1))
    pa = constraint.JointAccelerationConstraint(np.stack([-amax, amax], 1),
                                                discretization_scheme=constraint.DiscretizationType.Interpolation)
    inst = algo.TOPPRA([pv, pa], spl, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    inst.compute_parameterization(0.0, 0.0)
    sd_ref = np.asarray(inst.problem_data.sd_vec)
    d1, d2 = spl(grid, 1), spl(grid, 2)
    with np.errstate(divide="ignore"):
        xmax = np.min((vmax / np.abs(d1)) ** 2, axis=1)
    x, u, _ = topp.solve(grid, d1, d2, -amax, amax, xmax, 0.0, 0.0)
    # toppra's LP solver keeps its rows to about 1e-6 (it reaches 1.000002 of amax here); these
    # passes are exact, so the two agree to a few parts in 1e6
    assert np.allclose(np.sqrt(np.maximum(x, 0)), sd_ref, rtol=0, atol=1e-5 * sd_ref.max())
    for i in (0, 1):  # each stage's own rows and the next point's (the interpolation scheme)
        a = d1[i:len(u) + i] * u[:, None] + d2[i:len(u) + i] * x[i:len(u) + i, None]
        assert np.all(np.abs(a) <= amax * (1 + 1e-9))
    assert np.all(x <= xmax * (1 + 1e-9))


@pytest.mark.parametrize("name", ["walls", "arm_shelf"])
def test_sampler_agrees_with_numpy(name):
    """x(sigma) = g(S(sigma)) and its time derivatives (SE(3): the twist) from the C sampler and
    from numpy, on a timeline of an operator run and a Hermite gap, at random sigma, sigma-dot
    and sigma-ddot."""
    from scipy.interpolate import CubicSpline
    scene = load_scene(name)
    sp = scene.space
    states = scene.original_path().states
    path = tj.GeometricPath(sp, tj.densify(sp, states, float(tj.arc_lengths(states, sp)[-1]) / 300))
    L = path.hi
    kt = np.linspace(0.0, 3.0, 301)
    op = CubicSpline(kt, 0.6 * L * (kt / 3.0) ** 1.5)
    pieces = [("operator", 0.0, 3.0, tj._Shifted(op, 0.0), 0.0),
              ("retimed", 3.0, 4.5, tj._hermite(float(op(3.0)), L, float(op(3.0, 1)), 0.0, 1.5, 3.0), None)]
    line = tj._Timeline(path, pieces)
    lim = tj.limits_for(scene, 1.0, 2.0)
    rng = np.random.default_rng(0)
    sig = np.sort(rng.uniform(0.0, 4.5, 5000))
    sigd, sigdd = rng.uniform(0, 2, len(sig)), rng.normal(0, 3, len(sig))
    c = line.sample(lim, sig, sigd, sigdd)
    with topp.disabled():
        py = line.sample(lim, sig, sigd, sigdd)
    for a, b in zip(c, py):
        assert np.allclose(a, b, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(b).max()))


def test_far_states_say_nothing_of_progress():
    """project: a recorded state farther than ``within`` from the path gets distance inf and
    the arc position of the last nearer one (a far state's nearest point is noise)."""
    scene = load_scene("arm_shelf")
    sp = scene.space
    dense = np.linspace(np.zeros(sp.dim), np.ones(sp.dim), 101)
    u = np.linspace(0.0, 1.0, 101)
    q = np.stack([dense[10] + 0.001, dense[90] + 5.0, dense[20]])
    uu, d = tj.project(sp, dense, u, q, within=0.1)
    assert np.isfinite(d[[0, 2]]).all() and np.isinf(d[1])
    assert uu[0] == pytest.approx(0.1) and uu[1] == uu[0] and uu[2] == pytest.approx(0.2)
    uu, d = tj.project(sp, dense, u, q)
    assert uu[1] == pytest.approx(1.0) and np.isfinite(d).all()


def test_se3_quaternion_signs_in_projection():
    """Both signs of a rotation are the same state: a recording whose quaternions are the
    negatives of the path's (and near w = 0, where the hemisphere split cuts) projects onto the
    same points."""
    from pathmod.space import quat_from_rotvec
    scene = load_scene("walls")
    sp = scene.space
    ang = np.linspace(0.0, 3.0, 61)  # up to 172 degrees: w from 1 down to 0.04
    quats = quat_from_rotvec(np.stack([np.zeros_like(ang), np.zeros_like(ang), ang], 1))
    dense = np.concatenate([np.zeros((len(ang), 3)), quats], 1)
    u = ang.copy()
    rec = dense.copy()
    rec[:, 3:] *= np.where(np.arange(len(ang)) % 2 == 0, -1.0, 1.0)[:, None]
    uu, d = tj.project(sp, dense, u, rec)
    assert np.allclose(uu, u) and np.allclose(d, 0, atol=1e-9)


def test_a_window_that_overshoots_is_solved_again_alone():
    """The 60 s walls recording of ``pathmod bench retime``, repaired: its motion nearly stops in
    a tight corner of the operator's own path (17.13 s in), where the first time law overshoots
    the acceleration limit between two grid points. That window is solved again on its own, so
    the whole trajectory is sampled once (rounds 1), and every limit holds. Whether the repaired
    path keeps the corner's knots depends on the repair's seed (seed 1 stopped keeping them when
    the shortcut stage changed, 2026-12-25), so the first seed that keeps them is used."""
    from pathmod.path import Path
    from pathmod.repair import make_settings, repair
    from recorder.devices.routes import route_for
    from recorder.devices.scripted import simulate
    scene = load_scene("walls")
    states, _ = simulate(route_for(scene), scene.space, 1e-3, 60.0, 1)
    lim = tj.limits_for(scene, (6.0, 8.0), (60.0, 80.0))
    for seed in (1, 2, 3, 4):
        rep = repair(scene, Path(states, scene.space), make_settings(seed=seed), query="path").path.states
        tr = tj.retime(scene.space, rep, lim, operator=(np.arange(len(states)) * 1e-3, states))
        assert tr.metadata["within_limits"] and tr.metadata["rounds"] == 1, (seed, tr.metadata)
        again = [w for w in tr.metadata["window_solves"] if w[2] > 1]
        if again:
            break
    assert again and all(w[0] < 17.13 < w[1] for w in again), tr.metadata["window_solves"]
