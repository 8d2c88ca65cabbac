"""How a search checks motions: at the checker's resolution while it searches, at both
resolutions (``validity.motion``'s strict pair) only on what it keeps. Used by the bridge's
RRT-Connect and hint portals (strategies/) and by the post-processing stages' random probes.

A search (RRT-Connect, the bridge's hint portals) probes many motions and keeps a few. Checking
every probe on both grids (the checker's and the 4x finer strict one) costs about 1.25x the
strict grid's states per probe, five times what OMPL's planners pay (one grid). So searches run
on ``Coarse`` (one grid, early exit) and the solution they return is verified on both grids
(``validity.motion.path_motions_valid``); what fails that is searched again on ``Strict`` (both
grids throughout), so the result is still valid and strict-valid by construction, and
deterministic (bridge.py; a post-processing stage whose result fails runs again on ``Strict``
with the same random draws, postprocess.py).

Any state found invalid, on any grid, proves a motion invalid, so ``Coarse`` may also reject a
chain on a sparser grid first (``chain``): most probed chains collide somewhere.
"""

from __future__ import annotations

import numpy as np

from .validity.motion import (MAX_BATCH, chain_valid, edge_last_valid, edge_valid, edges_valid, motion_last_valid,
                              motion_valid, path_motions_valid, quick_then_full)

#: the sparser grid a coarse chain check tries first, as a multiple of the checker's resolution
SPARSE_FACTOR = 4.0
#: ``k / n`` for k = 1..n, per n up to ``_FRACTIONS_MAX`` (at most ~1 MB in all): the fractions
#: ``Coarse.last_valid`` walks (read-only, shared)
_FRACTIONS: dict[int, np.ndarray] = {}
_FRACTIONS_MAX = 512


class Strict:
    """Both grids on every motion (``validity.motion``'s two-resolution checks)."""
    strict = True

    def __init__(self, checker):
        self.checker = checker

    def valid(self, a, b) -> bool:
        """Motion a -> b (``b`` included, ``a`` assumed valid)."""
        return motion_valid(self.checker, a, b)

    def probe(self, a, b) -> bool:
        """``valid``, for a search whose probes mostly fail (shortcutting): the checker's grid
        first, with early exit, then both."""
        return quick_then_full(self.checker, a, b)

    def last_valid(self, a, b) -> tuple[bool, float]:
        return motion_last_valid(self.checker, a, b)

    def backed_off(self, a, b) -> bool:
        """Whether the motion a -> b, the part of a blocked motion that ``last_valid`` found valid
        (shortened a little), is valid: its own discretisation differs, so it is checked again."""
        return self.valid(a, b)

    def piece(self, a, b) -> bool:
        """Whether a -> b, a part of an edge of a path whose edges are valid, is valid: its own
        discretisation differs, so it is checked again."""
        return self.valid(a, b)

    def chain(self, nodes) -> bool:
        return chain_valid(self.checker, nodes)


class Coarse(Strict):
    """The checker's grid only, coarse to fine with early exit: for probes, not for results."""
    strict = False

    def valid(self, a, b) -> bool:
        return self.checker.is_valid(b) and edge_valid(self.checker, a, b, check_ends=False)

    probe = valid

    #: the grid ``last_valid`` walks (None: the checker's resolution; ``SparseSearch``'s sparser)
    res = None

    def last_valid(self, a, b) -> tuple[bool, float]:
        """``validity.motion.edge_last_valid`` at ``res`` (the checker's resolution), its
        one-chunk case inline (a search calls this for every extension: the layers cost more
        than the checks)."""
        checker = self.checker
        n = checker.segments(a, b, self.res)
        if n > MAX_BATCH:
            return edge_last_valid(checker, a, b, self.res)
        checker.stats.edges += 1
        ts = _FRACTIONS.get(n)
        if ts is None:
            ts = np.arange(1, n + 1) / n
            if n <= _FRACTIONS_MAX:
                ts.flags.writeable = False
                _FRACTIONS[n] = ts
        k = checker.edge_first_invalid(a, b, ts)
        if k == n:
            return True, 1.0
        return False, float(ts[k - 1]) if k > 0 else 0.0

    def backed_off(self, a, b) -> bool:
        return True  # ``last_valid`` walked it at the checker's resolution: enough for a probe

    def piece(self, a, b) -> bool:
        # part of an edge valid on the checker's grid: enough for a probe (a shortcut's two end
        # pieces cost as much as its probe: 3.0k of 6.8k states a repair on ur5_cell)
        return True

    def chain(self, nodes) -> bool:
        checker = self.checker
        nodes = np.asarray(nodes, float)
        ok = checker.valid_batch(nodes)
        if not ok.all():
            return False
        edges = np.arange(len(nodes) - 1)
        if not checker.edges_interior_valid(nodes, edges, (SPARSE_FACTOR * checker.resolution,)).all():
            return False
        return bool(checker.edges_valid(nodes, nodes=ok).all())


class Sparse(Coarse):
    """``Coarse``, but a chain is checked on the sparser grid alone (its nodes, then its edges
    every ``SPARSE_FACTOR`` x the checker's resolution): for a stage whose caller judges the last
    path on both grids and bridges what fails there (``modifier._postprocess``), so that the
    edges a stage changes and a later one replaces are never walked on the full grid.
    ``partial-shortcut``: on the three arms no chain that passed the sparse grid failed the
    checker's, and that second pass was 14% of jaco_shelf's checks (6k a repair). ``kept``: the
    set the edges of a chain that passed go into (``Context.sparse``)."""

    def __init__(self, checker, kept: set):
        super().__init__(checker)
        self.kept = kept

    def chain(self, nodes) -> bool:
        checker = self.checker
        nodes = np.asarray(nodes, float)
        if not checker.valid_batch(nodes).all():
            return False
        edges = np.arange(len(nodes) - 1)
        if not checker.edges_interior_valid(nodes, edges, (SPARSE_FACTOR * checker.resolution,)).all():
            return False
        self.kept.update(edge_keys(nodes))
        return True



class SparseSearch(Coarse):
    """``Coarse`` on a sparser grid (every ``factor`` x the checker's resolution, by default
    ``SPARSE_FACTOR``): for a search whose result is then checked on the checker's grid (and
    bridged again where it fails there: bridge.py), so that a tree's extensions, most of which
    end up in no bridge, cost a fraction of their states. A motion it fails is invalid (any
    state found invalid is); one it passes may still fail the checker's grid."""

    def __init__(self, checker, factor: float = SPARSE_FACTOR):
        super().__init__(checker)
        self.res = factor * checker.resolution

    def valid(self, a, b) -> bool:
        checker = self.checker
        return checker.is_valid(b) and edge_valid(checker, a, b, self.res, check_ends=False)

    probe = valid  # (``last_valid``: Coarse's, on ``res``)


class SparseProbes(Sparse):
    """``Sparse`` for the motions of a straight-shortcut search (``shortcut``): a probe passes on
    the sparser grid alone (its end, then its interior every ``SPARSE_FACTOR`` x the checker's
    resolution), and a piece of an edge (a random shortcut's two ends) costs only its new node;
    what passed goes into ``kept``, the full grid left to the caller's judgement of the last path
    (most of these edges are replaced by a later shortcut or stage), which bridges one that
    fails there (``modifier._strict_fix``)."""

    def valid(self, a, b) -> bool:
        checker = self.checker
        if not (checker.is_valid(b) and edge_valid(checker, a, b, SPARSE_FACTOR * checker.resolution,
                                                   check_ends=False)):
            return False
        self.kept.add(edge_key(a, b))
        return True

    probe = valid

    def piece(self, a, b) -> bool:
        if not self.checker.valid_batch(np.array([a, b])).all():  # the new node is a point of an edge
            return False
        self.kept.add(edge_key(a, b))
        return True

    def jump(self, a, b) -> bool:
        """A greedy jump that passed its sparse probe: kept as it is (see above)."""
        self.kept.add(edge_key(a, b))
        return True


def pairs_valid(checker, a, b, resolutions=None, ends_valid: bool = False) -> np.ndarray:
    """Per pair ``a[k] -> b[k]``: both ends and the motion valid at ``resolutions`` (default:
    both grids), in large batches (``validity.motion.edges_valid`` over the pairs laid end to
    end, a NaN row between pairs, so the joining edges are invalid without a check and memory
    stays bounded). ``ends_valid``: the caller knows every end is valid, so they are not checked
    again (the motions' interiors are)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) == 0:
        return np.zeros(0, bool)
    rows = np.full((3 * len(a), a.shape[1]), np.nan)
    rows[0::3], rows[1::3] = a, b
    rows = rows[:-1]
    nodes = None
    if ends_valid:
        nodes = np.ones(len(rows), bool)
        nodes[2::3] = False  # the NaN separators
    if resolutions is None:
        return path_motions_valid(checker, rows, nodes)[0::3]
    return edges_valid(checker, rows, resolutions, nodes)[0::3]


def edge_keys(q) -> list[bytes]:
    """One key per edge of ``q``: its two nodes' bytes (the same motion, bit for bit, has the
    same checked states, so a deterministic checker gives it the same answer)."""
    q = np.ascontiguousarray(q, dtype=np.float64)
    if len(q) < 2:
        return []
    raw, w = q.tobytes(), q[0].nbytes  # one copy, sliced: the same bytes as each row's tobytes()
    return [raw[i * w:(i + 2) * w] for i in range(len(q) - 1)]


def edge_key(a, b) -> bytes:
    """``edge_keys(np.array([a, b]))[0]``, without building the array."""
    return np.ascontiguousarray(a, dtype=np.float64).tobytes() + np.ascontiguousarray(b, dtype=np.float64).tobytes()


def new_edges_valid(checker, before, after) -> bool:
    """Whether every edge of the path ``after`` that is not an edge of ``before`` (same two nodes,
    bit for bit) is valid on both grids: what a stage that searched on ``Coarse`` must pass (the
    edges of ``before``, an accepted path, passed already)."""
    old = set(edge_keys(before))
    new = [i for i, k in enumerate(edge_keys(after)) if k not in old]
    after = np.asarray(after, float)
    return bool(pairs_valid(checker, after[new], after[np.array(new, int) + 1]).all()) if new else True
