import numpy as np
import pytest

from pathmod.space import (JointSpace, SE3Space, quat_angle, quat_from_rotvec, quat_mul, quat_normalize,
                           space_from_description)


@pytest.fixture
def se3():
    return SE3Space((-1, -1, -1), (1, 1, 1), rotation_weight=0.5)


def test_se3_distance_is_translation_plus_weighted_angle(se3):
    a = np.array([0, 0, 0, 1, 0, 0, 0.0])
    b = np.array([0.3, 0.4, 0, *quat_from_rotvec(np.array([0, 0, np.pi / 2]))])
    assert se3.distance(a, b) == pytest.approx(0.5 + 0.5 * np.pi / 2)
    # q and -q are the same rotation
    b2 = b.copy(); b2[3:] *= -1
    assert se3.distance(a, b2) == pytest.approx(se3.distance(a, b))


def test_se3_interpolation_endpoints_and_shortest_arc(se3):
    a = np.array([0, 0, 0, 1, 0, 0, 0.0])
    qb = quat_from_rotvec(np.array([0, 0, 0.5]))
    b = np.array([1, 0, 0, *(-qb)])  # opposite sign: must still take the short way
    ts = np.linspace(0, 1, 11)
    s = se3.interpolate(a, b, ts)
    assert np.allclose(s[0], a)
    assert se3.distance(s[-1], b) == pytest.approx(0, abs=1e-9)
    angles = quat_angle(s[:-1, 3:], s[1:, 3:])
    assert np.allclose(angles, 0.05, atol=1e-9)  # uniform and short: 0.5 rad in 10 steps
    assert np.allclose(np.linalg.norm(s[:, 3:], axis=1), 1)
    assert se3.interpolate(a, b, 0.5).shape == (7,)


def test_se3_bounds_normalize_and_sampling(se3):
    rng = np.random.default_rng(1)
    q = se3.sample_uniform(rng, 100)
    assert se3.in_bounds_many(q).all()
    assert np.allclose(np.linalg.norm(q[:, 3:], axis=1), 1)
    assert not se3.in_bounds([2, 0, 0, 1, 0, 0, 0])
    n = se3.normalize([0, 0, 0, -2, 0, 0, 0])
    assert np.allclose(n[3:], [1, 0, 0, 0])
    with pytest.raises(ValueError):
        se3.normalize([0, 0, 0, 0, 0, 0, 0])


def test_se3_random_directions_have_unit_metric_length(se3):
    rng = np.random.default_rng(2)
    q = np.array([0, 0, 0, 1, 0, 0, 0.0])
    for d in se3.random_directions(rng, 20):
        assert se3.distance(q, se3.step(q, d, 0.1)) == pytest.approx(0.1, rel=1e-6)
    near = se3.sample_near(rng, q, 0.2, n=50)
    assert (se3.distance_many(np.repeat(q[None], 50, 0), near) <= 0.2 + 1e-9).all()


def test_sampling_is_deterministic(se3):
    a = se3.sample_uniform(np.random.default_rng(7), 5)
    b = se3.sample_uniform(np.random.default_rng(7), 5)
    assert np.array_equal(a, b)


def test_joint_space():
    js = JointSpace((-1, -2), (1, 2), ("a", "b"))
    assert js.dim == 2
    assert js.distance([0, 0], [3, 4]) == pytest.approx(5)
    assert np.allclose(js.interpolate([0, 0], [1, 1], [0.5]), [[0.5, 0.5]])
    assert not js.in_bounds([0, 3])
    rng = np.random.default_rng(0)
    assert js.in_bounds_many(js.sample_uniform(rng, 50)).all()
    d = js.random_directions(rng, 3)
    assert np.allclose(np.linalg.norm(d, axis=1), 1)


def test_joint_interpolation_at_one_fraction_is_the_batch_one_bit_for_bit():
    js = JointSpace((-3.0,) * 6, (3.0,) * 6)
    rng = np.random.default_rng(3)
    for _ in range(2000):
        a, b = rng.uniform(-3, 3, (2, 6))
        t = float(rng.random())
        one = js.interpolate(a, b, t)
        assert one.shape == (6,) and one.tobytes() == js.interpolate(a, b, np.array([t]))[0].tobytes()
        assert one is not a and one is not b
    assert js.interpolate([0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1], 0.25).tolist() == [0.25] * 6  # lists too


def test_joint_distances_are_numpys_norm_bit_for_bit():
    rng = np.random.default_rng(4)
    for dim in range(1, 15):  # numpy sums 8 squares or more pairwise
        js = JointSpace((-5.0,) * dim, (5.0,) * dim)
        a, b = rng.uniform(-5, 5, (2, 50, dim))
        assert js.distance_many(a, b).tobytes() == np.linalg.norm(a - b, axis=1).tobytes()
        assert js.distance_many(a[0], b).tobytes() == np.linalg.norm(a[0] - b, axis=1).tobytes()
        assert js.distance(a[0], b[0]) == float(js.distance_many(a[0], b[0])[0])


def test_descriptions_round_trip(se3):
    js = JointSpace((-1,), (1,), ("j",))
    for sp in (se3, js):
        assert space_from_description(sp.describe()) == sp
    for bad in ({"type": "nope"}, {"type": "se3"}, "x", {"type": "se3", "low": [0, 0, 0], "high": [0, 0, 0]}):
        with pytest.raises(ValueError):
            space_from_description(bad)


def test_bad_spaces_rejected():
    with pytest.raises(ValueError):
        SE3Space((0, 0, 0), (0, 1, 1))
    with pytest.raises(ValueError):
        SE3Space((0, 0, 0), (1, 1, 1), rotation_weight=0)
    with pytest.raises(ValueError):
        JointSpace((1,), (0,))


def test_quaternion_helpers():
    q = quat_from_rotvec(np.array([0.3, 0, 0]))
    assert np.allclose(quat_mul(q, q), quat_from_rotvec(np.array([0.6, 0, 0])))
    assert quat_angle(q, quat_normalize(np.array([1, 0, 0, 0.0]))) == pytest.approx(0.3)


@pytest.mark.parametrize("space", [SE3Space((-1, -1, -1), (1, 1, 1), 0.7)]
                         + [JointSpace(tuple([-3.0] * d), tuple([3.0] * d)) for d in (1, 4, 7, 9)])
def test_scalar_distance_is_distance_many_bit_for_bit(space):
    # Checker.segments asks space.distance per edge: it must round exactly as the batch does
    rng = np.random.default_rng(4)
    A, B = space.sample_uniform(rng, 20000), space.sample_uniform(rng, 20000)
    B[:5000] = A[:5000] + rng.normal(size=(5000, space.dim)) * 1e-9  # nearly equal (and unnormalised)
    B[5000:5010] = A[5000:5010]
    got = np.array([space.distance(a, b) for a, b in zip(A, B)])
    np.testing.assert_array_equal(got, space.distance_many(A, B))
    # lists and other dtypes take the general path, same values
    assert space.distance(A[0].tolist(), B[0]) == space.distance_many(A[:1], B[:1])[0]
    with pytest.raises(ValueError):
        space.distance(np.zeros(space.dim + 1), B[0])


def test_cross3_is_numpys_cross_bit_for_bit():
    """``space.cross3`` (the FCL checker's poses, the retractor's contact rows) gives
    ``np.cross``'s values exactly, broadcast as the callers broadcast, over magnitudes from 1e-8
    to 1e8."""
    from pathmod.space import cross3
    rng = np.random.default_rng(3)
    x = rng.normal(size=(20000, 3)) * 10.0 ** rng.integers(-8, 8, size=(20000, 1))
    y = rng.normal(size=(20000, 3))
    assert np.array_equal(cross3(x, y), np.cross(x, y))
    u, lp = rng.normal(size=(50, 1, 3)), rng.normal(size=(1, 4, 3))
    assert np.array_equal(cross3(u, lp), np.cross(u, lp)) and cross3(u, lp).shape == (50, 4, 3)


def test_step_many_is_step_bit_for_bit():
    """``SE3Space.step_many`` (bridge's perturbations, 32 at a time) gives ``step``'s values
    exactly: a repair is the same path whichever is used. Sizes from 1e-6 to 3, rows that only
    translate or only rotate, as ``bridge.perturb`` draws them."""
    sp = SE3Space((-5, -5, -5), (5, 5, 5), rotation_weight=0.7)
    rng = np.random.default_rng(5)
    n = 20000
    qs = sp.sample_uniform(rng, n)
    d = rng.normal(size=(n, 6))
    d *= (10.0 ** rng.uniform(-6, 0.5, size=n) / np.linalg.norm(d, axis=1))[:, None]
    d[::7, 3:] = 0.0
    d[::11, :3] = 0.0
    got = sp.step_many(qs, d)
    assert np.array_equal(got, np.array([sp.step(q, x, 1.0) for q, x in zip(qs, d)]))
    assert sp.step_many(qs[:0], d[:0]).shape == (0, 7)


def test_se3_interpolator_is_interpolate_bit_for_bit(se3):
    """``SE3Space.interpolator`` (one float at a time, the FCL mesh walk's) gives the states
    ``interpolate`` gives, exactly: random pairs, nearly equal rotations (slerp's linear case)
    and opposite hemispheres (the shortest arc), at the ends and inside. (Old code: no such
    method.)"""
    rng = np.random.default_rng(11)
    for k in range(3000):
        a, b = se3.sample_uniform(rng, 2)
        if k % 3 == 1:
            b[3:] = quat_normalize(a[3:] + rng.normal(size=4) * 1e-3)
        elif k % 3 == 2:
            b[3:] = -b[3:]
        ts = np.concatenate([[0.0, 1.0], rng.uniform(0, 1, 4)])
        at = se3.interpolator(a, b)
        for t, want in zip(ts.tolist(), se3.interpolate(a, b, ts).tolist()):
            assert at(t) == want


def test_se3_interpolate_at_one_fraction_is_the_array_path_bit_for_bit():
    """``interpolate(a, b, t)`` for one float ``t`` (computed in Python floats) equals the
    vectorised path's state exactly, nearly equal and opposite-hemisphere pairs included."""
    sp = SE3Space((-5, -5, -5), (5, 5, 5), rotation_weight=0.7)
    rng = np.random.default_rng(8)
    A, B = sp.sample_uniform(rng, 4000), sp.sample_uniform(rng, 4000)
    B[:1000] = sp.normalize(A[:1000] + rng.normal(size=(1000, 7)) * 10.0 ** rng.uniform(-9, -1, (1000, 1)))
    B[1000:2000, 3:] *= -1
    ts = rng.uniform(0, 1, 4000)
    ts[::9], ts[::13] = 0.0, 1.0
    for a, b, t in zip(A, B, ts):
        want = sp.interpolate(a, b, np.array([t]))[0]
        assert np.array_equal(sp.interpolate(a, b, float(t)), want)
        assert np.array_equal(sp.interpolate(a, b, np.float64(t)), want)


def test_one_rotation_vector_and_bounds_take_the_batch_values_bit_for_bit():
    """``quat_from_rotvec`` of one vector (Python floats) is the batch's row exactly, zero and
    tiny angles included; ``enforce_bounds`` clips as ``np.clip`` does (signed zeros too)."""
    rng = np.random.default_rng(9)
    V = rng.normal(size=(20000, 3)) * 10.0 ** rng.uniform(-12, 1, size=(20000, 1))
    V[:10], V[10:20, 1:] = 0.0, 0.0
    batch = quat_from_rotvec(V)
    assert all(np.array_equal(quat_from_rotvec(v), row) for v, row in zip(V, batch))
    sp = SE3Space((-1, -2, -3), (1, 2, 3), rotation_weight=0.5)
    Q = rng.normal(size=(5000, 7)) * 3
    Q[::5, 0], Q[::7, 1], Q[::11, 2] = -1.0, 2.0, -0.0
    want = sp.normalize(Q)
    want[:, :3] = np.clip(want[:, :3], sp.low, sp.high)
    got = sp.enforce_bounds(Q)
    assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))
    assert np.array_equal(sp.enforce_bounds(Q[3]), want[3])


def test_quat_mul_is_the_written_out_product_bit_for_bit():
    """``quat_mul``'s permuted, signed terms give the Hamilton product written out component by
    component, summed left to right, exactly: broadcast shapes, signed zeros and magnitudes from
    1e-8 to 1e8 (every rotation in pathmod goes through it)."""
    def written_out(a, b):
        aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
        bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
        return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)
    rng = np.random.default_rng(10)
    A = rng.normal(size=(20000, 4)) * 10.0 ** rng.uniform(-8, 8, (20000, 1))
    B = rng.normal(size=(20000, 4))
    A[:50], A[50:100, 1], B[100:150] = 0.0, -0.0, -0.0
    for a, b in ((A, B), (A, B[:1]), (A[:1], B), (A[5], B[7]), (A[:10, None, :], B[None, :20, :])):
        want, got = written_out(a, b), quat_mul(a, b)
        assert got.shape == want.shape
        assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))
