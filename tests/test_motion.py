"""Motion checks: their fraction lists (Python for short edges, numpy for long ones) and their
answers against materialised states (checked one by one)."""

from __future__ import annotations

import numpy as np
import pytest

from pathmod.scenes import load_scene
from pathmod.validity import motion


def test_short_and_long_fraction_lists_agree():
    for n in [*range(2, 140), 257, 1000]:
        i = np.arange(1, n, dtype=np.int64)
        grid = 1 << int(n - 1).bit_length()
        j = (i * grid) // n
        np.testing.assert_array_equal(motion.bisection_order(n), i[np.argsort(-(j & -j), kind="stable")])
    for n, m in [(1, 1), (1, 4), (3, 12), (5, 17), (30, 97), (31, 124), (40, 160), (300, 1200)]:
        ref = np.union1d(np.arange(1, n + 1) / n, np.arange(1, m + 1) / m)
        got = motion._grid(n, m)
        np.testing.assert_array_equal(got, ref)
        first = motion.bisection_order(n) / n
        for f in (None, first):
            out = motion._levels(got, f)
            assert sorted(out.tolist()) == sorted(ref.tolist())  # each fraction once
            if f is not None:
                np.testing.assert_array_equal(out[:len(f)], f)
            idx = np.arange(len(got))  # the numpy levels, as the long-edge path builds them
            order = np.concatenate([idx[idx % 64 == 0], idx[(idx % 16 == 0) & (idx % 64 != 0)],
                                    idx[(idx % 4 == 0) & (idx % 16 != 0)], idx[idx % 4 != 0]])
            levels = got[order]
            if f is not None:
                levels = np.concatenate([f, levels[~np.isin(levels, f)]])
            np.testing.assert_array_equal(out, levels)


def test_cached_bisection_fractions_are_the_computed_ones_and_read_only():
    for n in [*range(1, 140), 511, 512, 513, 1000]:
        got = motion.bisection_fractions(n)
        assert got.tobytes() == (motion.bisection_order(n) / n).tobytes()
        assert motion.bisection_fractions(n) is got or n > motion._ORDERED_MAX
    with pytest.raises(ValueError):
        motion.bisection_fractions(40)[0] = 0.0  # shared between calls: nobody may change it


@pytest.mark.parametrize("name", ["walls", "arm_shelf"])
def test_motion_answers_equal_state_by_state_checks(name):
    scene = load_scene(name)
    c = scene.checker("mujoco", nthread=1)
    ref = scene.checker("mujoco", engine="loop")
    sp = scene.space
    P = scene.original_path().states
    pairs = list(zip(P[:-1:3], P[1::3])) + list(zip(P[:-9:50], P[9::50]))  # short and long edges
    for a, b in pairs:
        n, m = c.segment_counts(a, b)
        assert (n, m) == (c.segments(a, b), c.segments(a, b, motion.fine_resolution(c)))
        grid = motion._grid(n, m)
        states = sp.interpolate(a, b, grid)
        ok = ref.valid_batch(states)
        assert motion.motion_valid(c, a, b) == bool(ok.all())
        coarse = ref.valid_batch(sp.interpolate(a, b, np.arange(1, n) / n))
        assert motion.quick_then_full(c, a, b) == bool(ok.all() and coarse.all())
        assert c.edge_valid(a, b) == bool(ref.valid_batch(np.stack([a, b])).all() and coarse.all())
        whole, frac = motion.motion_last_valid(c, a, b)
        k = len(ok) if ok.all() else int(np.argmin(ok))
        assert whole == bool(ok.all()) and frac == (1.0 if ok.all() else (grid[k - 1] if k else 0.0))
