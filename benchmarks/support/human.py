"""A recording along a given path at a human pace (tests/test_trajectory.py, ``pathmod bench
retime``): where nothing needs repairing, the timed repair must keep exactly this timing."""

from __future__ import annotations

import numpy as np

from pathmod.path import arc_lengths
from pathmod.space import interpolate_pairs


def human_timing(space, path, seconds, rng):
    """A recording along ``path`` at a human pace: speeding up, a 1 s pause, hesitations, and
    a little tremor off the path."""
    u = arc_lengths(path, space)
    n = int(seconds * 1000) + 1
    t = np.arange(n) * 1e-3
    # the time to reach each arc length: a varying pace, slower into each sharp turn (as a hand
    # slows down, and a robot must), then a 1 s pause at 40% of the way
    d = np.diff(path, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    turn = np.concatenate([[0.0], np.arccos(np.clip(np.sum(d[1:] * d[:-1], axis=1), -1, 1)), [0.0]])
    grid = np.linspace(0, u[-1], 20001)
    sharp = u[turn > 0.05]
    near = np.min(np.abs(grid[:, None] - sharp[None]), axis=1) if len(sharp) else np.full(len(grid), np.inf)
    pace = np.clip(near / (0.03 * u[-1]), 0.1, 1.0) * (1.0 + 0.6 * np.sin(2 * np.pi * grid / u[-1] * 3) ** 2)
    T = np.concatenate([[0.0], np.cumsum(np.diff(grid) / pace[1:])])
    T *= (seconds - 1.0) / T[-1]
    at = float(np.interp(0.4 * u[-1], grid, T))
    T[grid > 0.4 * u[-1]] += 1.0
    prog = np.interp(t, T, grid)
    pause = (at, at + 1.0)
    i = np.clip(np.searchsorted(u, prog, side="right") - 1, 0, len(u) - 2)
    f = (prog - u[i]) / np.maximum(u[i + 1] - u[i], 1e-12)
    q = interpolate_pairs(space, path[i], path[i + 1], np.clip(f, 0, 1))
    if space.kind == "se3":
        q[:, :3] += rng.normal(0, 2e-4, size=(n, 3))
    else:
        q += rng.normal(0, 2e-4, size=q.shape)
    return t, q, pause
