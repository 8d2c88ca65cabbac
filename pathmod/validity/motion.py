"""Motion checking: is the straight motion between configurations valid? OMPL's MotionValidator.

A checker (``base.Checker``) answers for states; everything about edges is here, as functions
of a checker, so every strategy, stage and metric checks motions the same way:

- one resolution (what ``Checker.edge_valid``, ``edge_last_valid`` and ``edges_valid`` run):
  the edge is split so that no two consecutive checked states are more than ``resolution``
  apart; ``edge_valid`` checks them in bisection order (a collision is usually found after a
  few checks), ``edge_last_valid`` walks from ``a`` (OMPL's ``checkMotion(s1, s2, lastValid)``),
  ``edges_valid`` checks every edge of a path in large batches (throughput over early exit);
- two resolutions (``motion_valid``, ``quick_then_full``, ``motion_last_valid``, ``chain_valid``,
  ``path_motions_valid``): the checker's and the strict re-check's (``STRICT_FACTOR`` x finer).

Why two: the path evaluator checks an edge at the checker's resolution ``r`` and the strict
re-check at ``r / 4``. The two discretisations put their states at different fractions of the
edge (``k / ceil(d / r)`` and ``j / ceil(4 d / r)``), so neither implies the other. Every edge a
strategy or stage creates is therefore checked at both: a path built only from such edges passes
``valid`` and ``strict`` by construction, for a deterministic checker.

Every function counts one edge per motion in ``checker.stats.edges``. The states of one motion
go through one primitive, ``checker.edge_first_invalid(a, b, fractions)``: the states at those
fractions, in the given order, up to the first invalid one (the MuJoCo C loop interpolates and
checks them in one call and stops there; other checkers interpolate in chunks); a path's edges
go through ``checker.valid_batch``. The checker counts the states. Not thread safe (the checker
is not).
"""

from __future__ import annotations

from itertools import chain

import numpy as np

from ..space import interpolate_pairs

#: the strict re-check's refinement (OMPL's "correct solution strict" uses 4)
STRICT_FACTOR = 4.0
#: states of an edge that ``Checker.edge_first_invalid``'s default interpolates first (a
#: blocked edge rarely needs more); then chunks growing x8
EDGE_FIRST = 32
#: most interpolated states held at once by any check (a whole path, or one long edge): about
#: 4 MB of SE(3) states, so memory stays bounded whatever the path or the resolution
MAX_BATCH = 65536


def fine_resolution(checker) -> float:
    """The strict re-check's resolution."""
    return checker.resolution / STRICT_FACTOR


#: below this many states, the fraction lists of a motion are built in plain Python (the same
#: values in the same order as the numpy versions, without their fixed cost per call)
SMALL = 128


def bisection_order(n: int) -> np.ndarray:
    """Indices 1..n-1 of an edge split into n parts, coarse to fine (n/2, then n/4 and 3n/4, ...).

    Each index is mapped onto the next power-of-two grid and ordered by its lowest set bit,
    largest first: exact bisection when n is a power of two, a close coarse-to-fine order
    otherwise. Vectorised, so long edges cost nothing here.
    """
    if n <= 1:
        return np.zeros(0, dtype=np.int64)
    grid = 1 << int(n - 1).bit_length()
    if n <= SMALL:  # the same stable sort on the same keys
        return np.array(sorted(range(1, n), key=lambda i: -((i * grid // n) & -(i * grid // n))), dtype=np.int64)
    i = np.arange(1, n, dtype=np.int64)
    j = (i * grid) // n
    return i[np.argsort(-(j & -j), kind="stable")]


#: ``bisection_order(n) / n`` per n up to ``_ORDERED_MAX``, read-only and shared: the fractions
#: ``edge_valid`` and ``quick_then_full`` walk for a short edge (computing them each call in
#: Python was 5% of an arm's repair)
_ORDERED: dict[int, np.ndarray] = {}
_ORDERED_MAX = 512


def bisection_fractions(n: int) -> np.ndarray:
    """``bisection_order(n) / n`` (the same values), cached for short edges; read-only."""
    ts = _ORDERED.get(n)
    if ts is None:
        ts = bisection_order(n) / n
        if n <= _ORDERED_MAX:
            ts.flags.writeable = False
            _ORDERED[n] = ts
    return ts


def coarse_to_fine_chunks(n: int, size: int | None = None):
    """Indices 1..n-1 of an edge split into n parts, coarse to fine (every 2^L-th index, then the
    odd multiples of 2^(L-1), ... down to the odd indices), in chunks of at most ``size``
    (default ``MAX_BATCH``): ``bisection_order`` without ever holding all n indices."""
    size = size or MAX_BATCH
    if n <= 1:
        return
    top = 1 << (int(n - 1).bit_length() - 1)  # the largest power of two <= n - 1
    st = top
    while st >= 1:
        first, step = st, (st if st == top else 2 * st)
        count = (n - 1 - first) // step + 1
        for j in range(0, count, size):
            yield first + step * np.arange(j, min(count, j + size), dtype=np.int64)
        st //= 2


def fraction_chunks(ns, size: int | None = None):
    """The fractions ``k / n`` (0 excluded, 1 included) of the union of the grids of ``ns``,
    increasing, in chunks of roughly ``size`` (default ``MAX_BATCH``) per grid: windows of the
    finest grid, so memory stays bounded whatever the edge's length."""
    size = size or MAX_BATCH
    ns = [int(n) for n in ns]
    m = max(ns)
    for j0 in range(0, m, size):
        j1 = min(m, j0 + size)
        parts = [np.arange(j0 * n // m + 1, j1 * n // m + 1) / n for n in ns]
        yield np.unique(np.concatenate(parts))


# --- one resolution ------------------------------------------------------------------------
def edge_valid(checker, a, b, resolution: float | None = None, check_ends: bool = True) -> bool:
    """True if the whole straight motion a -> b is valid at ``resolution`` (default: the checker's)."""
    checker.stats.edges += 1
    if check_ends and checker.first_invalid(np.stack([np.asarray(a, float), np.asarray(b, float)])) < 2:
        return False
    n = checker.segments(a, b, resolution)
    if n <= 1:
        return True
    if n > MAX_BATCH:  # a long edge: never hold its whole discretisation
        return all(_ordered_valid(checker, a, b, idx / n) for idx in coarse_to_fine_chunks(n))
    return _ordered_valid(checker, a, b, bisection_fractions(n))


def _ordered_valid(checker, a, b, ts: np.ndarray) -> bool:
    """Every state at fractions ``ts`` of a -> b valid, checked in the given order."""
    return checker.edge_first_invalid(a, b, ts) == len(ts)


def last_valid(checker, a, b, ts: np.ndarray) -> tuple[bool, float]:
    """Walk the fractions ``ts`` (increasing, ending at 1) of a -> b in order, ``a`` assumed valid:
    (all valid, the last valid fraction before the first invalid state, 0 if the first one is)."""
    checker.stats.edges += 1
    return _walk(checker, a, b, [ts])


def _walk(checker, a, b, chunks) -> tuple[bool, float]:
    """Check increasing fractions chunk by chunk: (all valid, last valid fraction)."""
    prev = 0.0
    for ts in chunks:
        if not len(ts):
            continue
        k = checker.edge_first_invalid(a, b, ts)
        if k < len(ts):
            return False, float(ts[k - 1]) if k > 0 else prev
        prev = float(ts[-1])
    return True, 1.0


def edge_last_valid(checker, a, b, resolution: float | None = None) -> tuple[bool, float]:
    """``last_valid`` at one resolution (default: the checker's)."""
    n = checker.segments(a, b, resolution)
    if n > MAX_BATCH:
        checker.stats.edges += 1
        return _walk(checker, a, b, fraction_chunks([n]))
    return last_valid(checker, a, b, np.arange(1, n + 1) / n)


def part_counts(d, resolution: float) -> np.ndarray:
    """Parts per edge of length ``d`` (an array) at ``resolution``: ``Checker.segments`` for many
    edges at once (1.0, not 1: a Python int there costs numpy a slow type promotion)."""
    return np.maximum(1.0, np.ceil(d / resolution - 1e-9)).astype(np.int64)


def edge_states(space, states: np.ndarray, edges: np.ndarray, resolutions) -> tuple[np.ndarray, np.ndarray]:
    """The interior states that each resolution checks on the given ``edges`` (indices ``i`` of
    ``states[i] -> states[i + 1]``), in one array, and the edge index each belongs to."""
    a, b = states[edges], states[edges + 1]
    d = space.distance_many(a, b) if len(edges) else np.zeros(0)
    idx, ts = [], []
    for res in resolutions:
        # the same counts as Checker.segments(), for all edges at once
        n = part_counts(d, res)
        cnt = n - 1
        if cnt.sum() == 0:
            continue
        e = np.repeat(np.arange(len(d)), cnt)
        first = np.cumsum(cnt) - cnt
        k = np.arange(cnt.sum()) - np.repeat(first, cnt) + 1
        idx.append(e)
        ts.append(k / n[e])
    if not idx:
        return np.zeros((0, space.dim)), np.zeros(0, np.int64)
    e, t = np.concatenate(idx), np.concatenate(ts)
    return interpolate_pairs(space, a[e], b[e], t), np.asarray(edges)[e]


def edges_valid(checker, states, resolutions=None, nodes: np.ndarray | None = None) -> np.ndarray:
    """Per edge of a path (N-1 bools): both nodes valid and every interior state each of
    ``resolutions`` (default: the checker's) would check valid. Nodes are checked once (pass
    ``nodes``, the checker's ``valid_batch(states)``, when you have it already); the interior
    states go to the checker in batches of up to ``MAX_BATCH``."""
    states = np.asarray(states, float)
    if len(states) < 2:
        return np.zeros(0, dtype=bool)
    nodes = checker.valid_batch(states) if nodes is None else np.asarray(nodes, bool)
    out = nodes[:-1] & nodes[1:]
    todo = np.flatnonzero(out)
    checker.stats.edges += len(todo)
    resolutions = tuple(resolutions or (checker.resolution,))
    if not len(todo):
        return out
    # states per edge, to cut the edges into blocks of bounded size (memory on long paths)
    d = checker.space.distance_many(states[todo], states[todo + 1])
    counts = [part_counts(d, r) for r in resolutions]
    per_edge = sum(counts) - len(counts)
    long = per_edge > MAX_BATCH
    for i in np.flatnonzero(long):  # a long edge alone, streamed: never all its states at once
        e = todo[i]
        ns = [int(c[i]) for c in counts]
        out[e] = _walk(checker, states[e], states[e + 1], fraction_chunks(ns))[0]
    rest = todo[~long]
    out[rest] = checker.edges_interior_valid(states, rest, resolutions)
    return out


def edges_interior_valid(checker, states, edges, resolutions) -> np.ndarray:
    """``Checker.edges_interior_valid``'s default: the edges' interior states (``edge_states``)
    in blocks of about ``MAX_BATCH`` through ``valid_batch``."""
    edges = np.asarray(edges, dtype=np.int64)
    out = np.ones(len(edges), dtype=bool)
    if not len(edges):
        return out
    d = checker.space.distance_many(states[edges], states[edges + 1])
    per_edge = sum(part_counts(d, r) - 1 for r in resolutions)
    block = np.cumsum(per_edge) // MAX_BATCH
    for k in np.unique(block):
        qs, owner = edge_states(checker.space, states, edges[block == k], resolutions)
        if len(qs):
            ok = checker.valid_batch(qs)
            out[np.isin(edges, owner[~ok])] = False
    return out


# --- two resolutions: the checker's and the strict re-check's -------------------------------
def _grid(n: int, m: int) -> np.ndarray:
    """Fractions of an edge (0 excluded, 1 included) that ``n`` and ``m`` parts check: the union
    of both discretisations, increasing (``k / n`` in Python and in numpy are the same double)."""
    if n + m <= SMALL:
        return np.array(sorted({k / n for k in range(1, n + 1)} | {k / m for k in range(1, m + 1)}))
    return np.union1d(np.arange(1, n + 1) / n, np.arange(1, m + 1) / m)


def _levels(ts: np.ndarray, first: np.ndarray | None = None) -> np.ndarray:
    """``ts`` coarse to fine: every 64th, then every 16th, 4th, and the rest (``first``, fractions
    already in that order, go before all of them and are not repeated)."""
    if len(ts) <= SMALL:
        t = ts.tolist()
        out = (t[::64] + [x for i, x in enumerate(t) if i % 16 == 0 and i % 64]
               + [x for i, x in enumerate(t) if i % 4 == 0 and i % 16] + [x for i, x in enumerate(t) if i % 4])
        if first is not None and len(first):
            f = first.tolist()
            seen = set(f)
            out = f + [x for x in out if x not in seen]
        return np.array(out)
    idx = np.arange(len(ts))
    order = np.concatenate([idx[idx % 64 == 0], idx[(idx % 16 == 0) & (idx % 64 != 0)],
                            idx[(idx % 4 == 0) & (idx % 16 != 0)], idx[idx % 4 != 0]])
    out = ts[order]
    if first is not None and len(first):
        out = np.concatenate([first, out[~np.isin(out, first)]])
    return out


def motion_valid(checker, a, b) -> bool:
    """Edge a -> b (``b`` included, ``a`` assumed valid) valid at the checker's resolution and at
    the strict one. Coarse to fine (every 64th state, 16th, 4th, all), so a blocked edge is
    usually rejected after a few states."""
    n, m = checker.segment_counts(a, b)
    if n + m > MAX_BATCH:  # a long edge: each resolution coarse to fine, in bounded chunks
        checker.stats.edges += 1
        return all(_ordered_valid(checker, a, b, idx / k)
                   for k in (n, m) for idx in chain([np.array([k])], coarse_to_fine_chunks(k)))
    checker.stats.edges += 1
    return _ordered_valid(checker, a, b, _levels(_grid(n, m)))


def quick_then_full(checker, a, b) -> bool:
    """``motion_valid``, the states of the checker's resolution first (in bisection order), then
    the strict ones: for searches that probe many edges that turn out invalid (shortcutting),
    the strict states are only checked on the probes whose coarse states pass. The same answer
    as ``edge_valid(check_ends=False) and motion_valid``, in one pass over the union of states."""
    n, m = checker.segment_counts(a, b)
    if n + m > MAX_BATCH:
        return bool(edge_valid(checker, a, b, check_ends=False) and motion_valid(checker, a, b))
    checker.stats.edges += 1
    coarse = bisection_fractions(n)
    return _ordered_valid(checker, a, b, _levels(_grid(n, m), coarse))


def motion_last_valid(checker, a, b) -> tuple[bool, float]:
    """``last_valid`` over both resolutions' states: (whole edge valid, the last valid fraction)."""
    n, m = checker.segment_counts(a, b)
    if n + m > MAX_BATCH:
        checker.stats.edges += 1
        return _walk(checker, a, b, fraction_chunks([n, m]))
    return last_valid(checker, a, b, _grid(n, m))


def path_motions_valid(checker, states, nodes: np.ndarray | None = None) -> np.ndarray:
    """Per edge of ``states``: valid at both resolutions (nodes included), batched."""
    return edges_valid(checker, states, (checker.resolution, fine_resolution(checker)), nodes)


def chain_valid(checker, nodes) -> bool:
    """Every node and every edge of a chain valid at both resolutions: nodes first (one batch),
    then the edges' states."""
    nodes = np.asarray(nodes, float)
    ok = checker.valid_batch(nodes)
    return bool(ok.all() and path_motions_valid(checker, nodes, ok).all())
