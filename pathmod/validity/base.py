"""The validity checker protocol: is a configuration (or a batch) valid?

A checker answers three questions, as OMPL's StateValidityChecker and MotionValidator do:

- ``is_valid(q)``: one configuration (in bounds and collision-free);
- ``valid_batch(Q)``: many configurations at once (a bool array);
- ``edge_valid(a, b)``: the straight motion between two configurations, discretised so that no
  two consecutive checked states are more than ``resolution`` apart (space distance units);
  the edge methods are shortcuts to ``motion.py`` (OMPL's MotionValidator), where every motion
  check lives.

Subclasses implement only ``_collision_free(Q) -> bool array`` for in-bounds states. Counters
in ``stats`` record how many states and edges were checked: a cost measure independent of the
machine. Checkers hold a MuJoCo or FCL scene and are not thread safe: use one per thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..space import Space
from . import motion


@dataclass
class CheckStats:
    states: int = 0
    edges: int = 0

    def snapshot(self) -> "CheckStats":
        return CheckStats(self.states, self.edges)

    def since(self, before: "CheckStats") -> "CheckStats":
        return CheckStats(self.states - before.states, self.edges - before.edges)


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
    #: ``distance(q)`` gives the exact agent-world distance (``quality.Clearance`` uses it)
    supports_distance = False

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
        # in chunks: a checker's own per-state buffers stay bounded on a long path
        for s in range(0, len(qs), motion.MAX_BATCH):
            part = out[s:s + motion.MAX_BATCH]
            if part.any():
                part[part] = self._collision_free(qs[s:s + motion.MAX_BATCH][part])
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
        """True if the whole straight motion a -> b is valid at the resolution (``motion.edge_valid``)."""
        return motion.edge_valid(self, a, b, resolution, check_ends)

    def edge_last_valid(self, a, b, resolution: float | None = None) -> tuple[bool, float]:
        """Walk a -> b in order (``a`` assumed valid); return (whole edge valid, last valid fraction).
        OMPL's ``checkMotion(s1, s2, lastValid)`` (``motion.edge_last_valid``)."""
        return motion.edge_last_valid(self, a, b, resolution)

    def edges_valid(self, qs, resolution: float | None = None, nodes: np.ndarray | None = None) -> np.ndarray:
        """Validity of every consecutive edge of a path (N-1 bools), batched (``motion.edges_valid``);
        ``nodes``: this checker's ``valid_batch(qs)`` when the caller has it already."""
        return motion.edges_valid(self, qs, None if resolution is None else (resolution,), nodes)
