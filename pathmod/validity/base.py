"""The validity checker protocol: is a configuration (or a batch) valid?

A checker answers three questions, as OMPL's StateValidityChecker and MotionValidator do:

- ``is_valid(q)``: one configuration (in bounds and collision-free);
- ``valid_batch(Q)``: many configurations at once (a bool array); ``first_invalid(Q)``: the
  first one in order that is not valid (early exit), and ``edge_first_invalid(a, b, ts)`` the
  same over the states of an edge at fractions ``ts`` (what every motion check asks);
- ``edge_valid(a, b)``: the straight motion between two configurations, discretised so that no
  two consecutive checked states are more than ``resolution`` apart (space distance units);
  the edge methods are shortcuts to ``motion.py`` (OMPL's MotionValidator), where every motion
  check lives.

Subclasses implement only ``_collision_free(Q) -> bool array`` for in-bounds states; the
others have defaults built on it, which a checker with a faster way overrides (the MuJoCo C
loop: bounds, interpolation and early exit in C). Counters in ``stats`` record how many states
and edges were checked: a cost measure independent of the machine (early-exit calls count the
states up to the first invalid one, as a walk in order would). Checkers hold a MuJoCo or FCL scene and are not thread safe: use one per thread.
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


@dataclass
class ContactBatch:
    """The contacts of many configurations (``Checker.contacts_batch``), flattened state by state
    in the order the collision test made them."""
    count: np.ndarray  # (n,) contacts per configuration
    depth: np.ndarray  # (total,) penetration depth, >= 0
    normal: np.ndarray  # (total, 3) unit vectors: moving the agent along one separates its pair
    pos: np.ndarray  # (total, 3) contact points
    agent_geom: np.ndarray  # (total,) the agent's geom of each pair
    xmat: np.ndarray | None = None  # (n, 9) the orientation of the body asked for, per configuration
    xanchor: np.ndarray | None = None  # (n, 3) the anchor of the joint asked for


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
    #: ``contacts`` gives estimates, not the penetration (FCL between two triangle meshes: a
    #: per-triangle depth and normal), so a step along them need not free a state (the bridge
    #: then tries no contact-corrected hints, ``BridgeParams.mesh_shift_fraction``)
    contacts_estimated = False
    #: the C loop behind this checker (``validity.cloop.CLoop`` over ``model``), for callers that
    #: run their own C routines on the same model (the retractor's steps); None when there is none
    c_loop = None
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
        # in chunks: a checker's own per-state buffers stay bounded on a long path; each counted
        # as it is checked, so that a time budget's hard stop (``pathmod.budget``: smaller
        # chunks) falls between two of them, not after the whole batch
        step = getattr(self.stats, "chunk", motion.MAX_BATCH)
        for s in range(0, len(qs), step):
            self.stats.states += len(out[s:s + step])
            part = out[s:s + step]
            if part.any():
                part[part] = self._collision_free(qs[s:s + step][part])
        return out

    def first_invalid(self, qs) -> int:
        """Index of the first of ``qs`` (in order) that is not valid, else ``len(qs)``: the motion
        checks' early exit. Counts the states a walk in order checks up to that one (``k + 1``,
        or all), whatever a checker checks ahead. This default asks ``valid_batch`` in growing
        chunks (1, 7, 24, then x4), so a blocked motion costs a few states; checkers with a
        cheaper way (the MuJoCo C loop stops inside one call) override it."""
        qs = np.asarray(qs, dtype=np.float64)
        if qs.ndim == 1:
            qs = qs[None, :]
        before = self.stats.states
        s, size = 0, 1
        while s < len(qs):
            ok = self.valid_batch(qs[s:s + size])
            if not ok.all():
                k = s + int(np.argmin(ok))
                self.stats.states = before + k + 1
                return k
            s += size
            size = 7 if size == 1 else (24 if size == 7 else 4 * size)
        self.stats.states = before + len(qs)
        return len(qs)

    def edge_first_invalid(self, a, b, ts) -> int:
        """``first_invalid`` of the states of a -> b at fractions ``ts`` (in the given order):
        the motion checks' one primitive. This default interpolates the first ``EDGE_FIRST`` in
        one call, then the rest in chunks growing x8, so a blocked edge interpolates few states;
        a checker that interpolates inside its own loop (the MuJoCo C loop) overrides it."""
        ts = np.asarray(ts, dtype=np.float64)
        s, size = 0, motion.EDGE_FIRST
        while s < len(ts):
            part = ts[s:s + size]
            k = self.first_invalid(self.space.interpolate(a, b, part))
            if k < len(part):
                return s + k
            s += len(part)
            size = min(8 * size, motion.MAX_BATCH)
        return len(ts)

    def edges_interior_valid(self, states, edges, resolutions) -> np.ndarray:
        """Per edge ``states[i] -> states[i + 1]`` of ``edges``: every interior state each of
        ``resolutions`` checks (``motion.edge_states``) valid; the ends are not checked. This
        default materialises them in blocks (``motion.edges_interior_valid``); the MuJoCo C loop
        interpolates them itself and stops each edge at its first invalid state."""
        return motion.edges_interior_valid(self, states, edges, resolutions)

    def invalid_states(self, chain, resolutions, nodes: bool = True) -> np.ndarray:
        """The invalid states among ``chain``'s nodes (if ``nodes``), then among the interior
        states each of ``resolutions`` checks on its edges (``motion.edge_states``), in that
        order, as rows. This default materialises them; the MuJoCo C loop collects them itself."""
        chain = np.asarray(chain, dtype=np.float64)
        dense = motion.edge_states(self.space, chain, np.arange(len(chain) - 1), resolutions)[0]
        if nodes:
            dense = np.vstack([chain, dense])
        return dense[~self.valid_batch(dense)] if len(dense) else dense

    def contacts(self, q) -> list:
        """Agent-world contacts at ``q`` (depth, separating normal, point, geoms); checkers that
        can compute them override this and set ``supports_contacts = True``."""
        raise NotImplementedError(f"the {self.name} checker does not report contacts")

    def contacts_batch(self, qs, body: int = -1, joint: int = -1) -> ContactBatch | None:
        """The contacts of many configurations at once (the same as ``contacts`` state by state),
        with the world pose of MuJoCo body ``body`` and the anchor of joint ``joint`` where asked
        for (>= 0); None when this checker has no batch path: then ask ``contacts`` per state."""
        return None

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

    def segment_counts(self, a, b) -> tuple[int, int]:
        """``segments`` at the checker's resolution and at the strict re-check's (``resolution /
        motion.STRICT_FACTOR``), from one distance."""
        d = self.space.distance(a, b)
        fine = self.resolution / motion.STRICT_FACTOR
        return max(1, math.ceil(d / self.resolution - 1e-9)), max(1, math.ceil(d / fine - 1e-9))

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
