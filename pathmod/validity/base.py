"""The validity checker protocol and the edge (motion) checking every checker shares.

A checker answers three questions, as OMPL's StateValidityChecker and MotionValidator do:

- ``is_valid(q)``: one configuration (in bounds and collision-free);
- ``valid_batch(Q)``: many configurations at once (a bool array);
- ``edge_valid(a, b)``: the straight motion between two configurations, discretised so that no
  two consecutive checked states are more than ``resolution`` apart (space distance units),
  checked in bisection order (midpoint first) so a collision is usually found after a few checks.

Subclasses implement only ``_collision_free(Q) -> bool array`` for in-bounds states. Counters
in ``stats`` record how many states and edges were checked: a cost measure independent of the
machine. Checkers hold a MuJoCo or FCL scene and are not thread safe: use one per thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..space import Space


@dataclass
class CheckStats:
    states: int = 0
    edges: int = 0

    def snapshot(self) -> "CheckStats":
        return CheckStats(self.states, self.edges)

    def since(self, before: "CheckStats") -> "CheckStats":
        return CheckStats(self.states - before.states, self.edges - before.edges)


def bisection_order(n: int) -> np.ndarray:
    """Indices 1..n-1 of an edge split into n parts, coarse to fine (n/2, then n/4 and 3n/4, ...).

    Each index is mapped onto the next power-of-two grid and ordered by its lowest set bit,
    largest first: exact bisection when n is a power of two, a close coarse-to-fine order
    otherwise. Vectorised, so long edges cost nothing here.
    """
    if n <= 1:
        return np.zeros(0, dtype=np.int64)
    i = np.arange(1, n, dtype=np.int64)
    grid = 1 << int(n - 1).bit_length()
    j = (i * grid) // n
    return i[np.argsort(-(j & -j), kind="stable")]


class Checker:
    """Base class: bounds, counting, edge discretisation. See the module docstring."""

    name = "base"
    #: Capabilities a strategy may ask for, declared, never guessed from ``hasattr``:
    #: ``supports_contacts``: ``contacts(q)`` is implemented. Such a checker also has ``scene``
    #: (its ``model``, default ``scene.model``, is the MjModel the contacts' geom ids refer to);
    #: retraction and bridge's contact-guided corrections need it and do without it otherwise.
    supports_contacts = False
    #: ``mj_collision`` on ``model`` makes exactly the contacts that make a state invalid (the
    #: retractor then reads MuJoCo's contact arrays directly instead of calling ``contacts``)
    contacts_from_model = False
    #: the constructor takes ``nthread=`` (batches are split over that many threads)
    threaded = False
    #: first chunk sizes when checking an edge: small first for early exit, then all the rest
    _edge_chunks = (1, 7, 24)
    #: most interpolated states held at once when checking a whole path
    _max_batch = 65536

    def __init__(self, space: Space, resolution: float):
        if not (resolution > 0 and math.isfinite(resolution)):
            raise ValueError(f"resolution must be a positive length, got {resolution}")
        self.space = space
        self.resolution = float(resolution)
        self.stats = CheckStats()
        # bounded coordinates (SE(3): position; joints: all), as Python floats for is_valid
        self._bounds = list(zip(map(float, space.low), map(float, space.high)))

    # --- to implement ----------------------------------------------------------------
    def _collision_free(self, qs: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    # --- states ----------------------------------------------------------------------
    def valid_batch(self, qs) -> np.ndarray:
        qs = np.asarray(qs, dtype=np.float64)
        if qs.ndim == 1:
            qs = qs[None, :]
        out = self.space.in_bounds_many(qs)
        self.stats.states += len(qs)
        if out.any():
            out[out] = self._collision_free(qs[out])
        return out

    def contacts(self, q) -> list:
        """Agent-world contacts at ``q`` (depth, separating normal, point, geoms); checkers that
        can compute them override this and set ``supports_contacts = True``."""
        raise NotImplementedError(f"the {self.name} checker does not report contacts")

    def penetration(self, q) -> tuple[float, np.ndarray]:
        """Deepest penetration and its separating normal (0 and zeros when free)."""
        cs = self.contacts(q)
        if not cs:
            return 0.0, np.zeros(3)
        c = max(cs, key=lambda c: c.depth)
        return c.depth, c.normal

    def is_valid(self, q) -> bool:
        """One configuration, without the batch machinery (same answer as ``valid_batch``)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.space.dim,):
            return bool(self.valid_batch(q)[0])  # shape errors as valid_batch reports them
        self.stats.states += 1
        for x, (lo, hi) in zip(q.tolist(), self._bounds):
            if not lo <= x <= hi:  # also False for NaN
                return False
        return self._collision_free_one(q)

    def _collision_free_one(self, q: np.ndarray) -> bool:
        """Override when one configuration has a cheaper path than a batch of one."""
        return bool(self._collision_free(q[None])[0])

    # --- edges -----------------------------------------------------------------------
    def segments(self, a, b, resolution: float | None = None) -> int:
        """Number of parts an edge is split into (at least 1)."""
        res = self.resolution if resolution is None else resolution
        return max(1, math.ceil(self.space.distance(a, b) / res - 1e-9))

    def edge_valid(self, a, b, resolution: float | None = None, check_ends: bool = True) -> bool:
        """True if the whole straight motion a -> b is valid at the resolution."""
        self.stats.edges += 1
        if check_ends and not self.valid_batch(np.stack([np.asarray(a, float), np.asarray(b, float)])).all():
            return False
        n = self.segments(a, b, resolution)
        if n <= 1:
            return True
        order = bisection_order(n)
        ts = order / n
        start = 0
        for size in (*self._edge_chunks, len(ts)):
            if start >= len(ts):
                break
            stop = min(len(ts), start + size)
            if not self.valid_batch(self.space.interpolate(a, b, ts[start:stop])).all():
                return False
            start = stop
        return True

    def edge_last_valid(self, a, b, resolution: float | None = None) -> tuple[bool, float]:
        """Walk a -> b in order (``a`` assumed valid); return (whole edge valid, last valid fraction).

        OMPL's ``checkMotion(s1, s2, lastValid)``: used by planners that extend toward a target.
        """
        self.stats.edges += 1
        n = self.segments(a, b, resolution)
        ts = np.arange(1, n + 1) / n
        chunk = 8
        for s in range(0, n, chunk):
            part = ts[s:s + chunk]
            ok = self.valid_batch(self.space.interpolate(a, b, part))
            if not ok.all():
                k = int(np.argmin(ok))
                return False, float(part[k - 1]) if k > 0 else (float(ts[s - 1]) if s > 0 else 0.0)
        return True, 1.0

    def edges_valid(self, qs, resolution: float | None = None, nodes: np.ndarray | None = None) -> np.ndarray:
        """Validity of every consecutive edge of a path (N-1 bools).

        Nodes are checked once (pass ``nodes``, this checker's ``valid_batch(qs)``, when you have
        it already), and the interior states of all edges go to the checker in one batch: for
        whole-path metrics throughput matters more than early exit.
        """
        qs = np.asarray(qs, float)
        if len(qs) < 2:
            return np.zeros(0, dtype=bool)
        nodes = self.valid_batch(qs) if nodes is None else np.asarray(nodes, bool)
        out = nodes[:-1] & nodes[1:]
        todo = np.flatnonzero(out)
        self.stats.edges += len(todo)
        owners, states, pending = [], [], 0

        def flush():
            ok = self.valid_batch(np.concatenate(states))
            out[np.unique(np.concatenate(owners)[~ok])] = False
            owners.clear(), states.clear()

        res = self.resolution if resolution is None else resolution
        # the same counts as segments(), computed for all edges at once (a Python loop of
        # distance() calls costs about 40 ms per 1000 edges)
        counts = np.maximum(1, np.ceil(self.space.distance_many(qs[todo], qs[todo + 1]) / res - 1e-9)).astype(int)
        for i, n in zip(todo, counts):
            if n > 1:
                states.append(self.space.interpolate(qs[i], qs[i + 1], np.arange(1, n) / n))
                owners.append(np.full(n - 1, i))
                pending += n - 1
                if pending >= self._max_batch:  # bound memory on long edges at fine resolution
                    flush()
                    pending = 0
        if states:
            flush()
        return out
