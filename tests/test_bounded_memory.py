"""Bounded memory: no check holds more than ``motion.MAX_BATCH`` states at once, whatever the
edge's length or the path's (issue #9 item 3). Peaks are measured with tracemalloc (numpy's
allocations are traced) against what materialising the states would take."""

import tracemalloc

import numpy as np

from pathmod.path import Path, resample
from pathmod.metrics import evaluate
from pathmod.scenes import load_scene
from pathmod.space import JointSpace
from pathmod.validity import motion
from pathmod.validity.base import Checker


class Ball(Checker):
    """A 7-D joint space with one ball obstacle, vectorised: cheap enough to check millions of
    states, so the test measures the motion code's memory, not the time of a collision engine."""

    name = "ball"

    def __init__(self, resolution, centre, radius):
        super().__init__(JointSpace((-10.0,) * 7, (10.0,) * 7), resolution)
        self.centre, self.radius = np.asarray(centre, float), radius

    def _collision_free(self, qs):
        return np.linalg.norm(qs - self.centre, axis=1) > self.radius


def peak_mb(fn):
    tracemalloc.start()
    try:
        out = fn()
        return out, tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


A, B = np.full(7, -5.0), np.full(7, 5.0)  # 26.5 apart
# 3.3 million states at the checker's resolution (185 MB materialised), 13 million strict (740 MB)
RES = 8e-6


def test_long_free_edge_streams_at_every_check():
    c = Ball(RES, centre=np.full(7, 9.0), radius=0.5)  # off the segment: everything is checked
    n = c.segments(A, B)
    assert n * 7 * 8 / 1e6 > 150  # what one array of its states would take
    for name, fn in (("edge_valid", lambda: c.edge_valid(A, B)),
                     ("edge_last_valid", lambda: c.edge_last_valid(A, B)),
                     ("edges_valid", lambda: bool(c.edges_valid(np.stack([A, B]))[0]))):
        before = c.stats.states
        ok, peak = peak_mb(fn)
        assert ok in (True, (True, 1.0)), name
        assert c.stats.states - before >= n - 1, name  # every state was checked
        assert peak < 40, (name, peak)


def test_long_edges_at_both_resolutions_stream_and_find_the_obstacle():
    mid = (A + B) / 2 + 0.01
    c = Ball(RES, centre=mid, radius=0.3)
    for name, fn in (("motion_valid", lambda: motion.motion_valid(c, A, B)),
                     ("path_motions_valid", lambda: bool(motion.path_motions_valid(c, np.stack([A, B]))[0]))):
        ok, peak = peak_mb(fn)
        assert ok is False and peak < 40, (name, peak)
    (ok, frac), peak = peak_mb(lambda: motion.motion_last_valid(c, A, B))
    assert not ok and peak < 40
    # the last valid fraction is just before the ball's surface (its centre is on the edge,
    # 0.01 * sqrt(7) past the middle)
    d = np.linalg.norm(B - A)
    entry = 0.5 + (0.01 * np.sqrt(7) - 0.3) / d
    assert entry - RES / d <= frac <= entry
    q = A + frac * (B - A)
    assert c.is_valid(q) and not c.is_valid(A + (frac + 2 * RES / d) * (B - A))


def test_streamed_and_materialised_checks_agree():
    # short enough to materialise: compare every entry point with a chunk size that forces streaming
    c = Ball(0.01, centre=np.zeros(7) + 0.02, radius=2.5)
    rng = np.random.default_rng(3)
    pairs = [(rng.uniform(-3, 3, 7), rng.uniform(-3, 3, 7)) for _ in range(40)]
    plain = [(c.edge_valid(a, b), c.edge_last_valid(a, b), motion.motion_valid(c, a, b),
              motion.motion_last_valid(c, a, b)) for a, b in pairs]
    q = np.array([p for ab in pairs for p in ab])
    plain_path = motion.path_motions_valid(c, q)
    old = motion.MAX_BATCH
    motion.MAX_BATCH = 50
    try:
        streamed = [(c.edge_valid(a, b), c.edge_last_valid(a, b), motion.motion_valid(c, a, b),
                     motion.motion_last_valid(c, a, b)) for a, b in pairs]
        assert np.array_equal(motion.path_motions_valid(c, q), plain_path)
    finally:
        motion.MAX_BATCH = old
    assert streamed == plain
    assert any(not p[0] for p in plain) and any(p[0] for p in plain)


def test_60000_node_path_is_evaluated_in_bounded_memory():
    scene = load_scene("walls")
    path = scene.original_path()
    dense = resample(path.states, scene.space, path.length() / 60000)
    assert len(dense) >= 60000
    checker = scene.checker()
    # the states themselves are 3.4 MB; the node check and the edge checks add a bounded amount
    m, peak = peak_mb(lambda: evaluate(Path(dense, scene.space), checker, scene.start, scene.goal))
    assert m.nodes == len(dense) and m.colliding_nodes > 0
    assert peak < 60, peak
