"""Post-processing: stages ``(path, ctx) -> Path`` that improve an accepted path (registry kind
``"postprocess"``).

(About 450 lines: the seven stages share the strict edge test and the greedy shortcut, one
section each.)

Each stage follows OMPL's ``PathSimplifier`` routine of the same name (ompl/geometric/src/
PathSimplifier.cpp) and only ever replaces a piece of a valid path by a piece whose every new
edge passed ``validity.motion.motion_valid`` (the checker's resolution and the strict 4x finer one), so a
valid path stays valid and strict-valid. The generic modifier re-evaluates the result and
discards a stage that broke the path anyway. Stages take their parameters from
``ctx.params`` (``--param shortcut.max_steps=500``) and respect the modifier's deadline.
This file runs past 400 lines on purpose: the stages share the checking helpers above them, and
one module keeps every registered stage in the one obvious place.

- ``shortcut``: a greedy pass (from each node, jump as far ahead as a valid straight motion
  allows), then OMPL's ``shortcutPath``: random pairs of points anywhere on the path.
- ``partial-shortcut``: OMPL's ``partialShortcutPath``: interpolate only one component (SE(3):
  position or rotation; joints: one joint) between two random nodes.
- ``reduce-vertices``: OMPL's ``reduceVertices``: drop the nodes between nearby random pairs.
- ``smooth``: OMPL's ``smoothBSpline``: subdivide, then move every other node toward the
  midpoint of its neighbours' midpoints when both new motions are valid.
- ``relax``: move each interior node (SE(3): its rotation, then its position) toward the
  straight motion between its neighbours, as far as stays valid.
- ``resample``: split long edges and merge short ones toward a node spacing.
"""

from __future__ import annotations

import time
from bisect import bisect_right
from dataclasses import dataclass

import numpy as np

from .parts import Context, make_params, OWN_TIME_LIMIT, param, register
from .path import Path, arc_lengths
from .search_checks import SPARSE_FACTOR, Coarse, Sparse, SparseProbes, Strict, edge_keys, new_edges_valid, pairs_valid
from .validity.motion import edge_valid, motion_valid


def _params(cls, ctx: Context, name: str):
    return make_params(cls, dict(ctx.params or {}), name)


def _locate(cum: list, s: float) -> tuple[int, float]:
    """``path.locate`` for one arc length, in Python floats (the same values; ``cum`` as a list:
    a loop over single points pays no numpy call here)."""
    i = min(max(bisect_right(cum, s) - 1, 0), max(len(cum) - 2, 0))
    span = cum[i + 1] - cum[i]
    return i, (min(max((s - cum[i]) / span, 0.0), 1.0) if span > 0 else 0.0)


# --- shortcut ------------------------------------------------------------------------
@dataclass(frozen=True)
class ShortcutParams:
    max_steps: int = param(100, 0, 1_000_000)  # random shortcut attempts
    max_empty_steps: int = param(20, 0, 1_000_000)  # stop after this many attempts in a row that changed nothing
    greedy: bool = True  # run the greedy farthest-jump pass first
    # where the caller judges the last path and bridges what fails there (``Context.sparse``):
    # jumps and probes on the sparse grid alone (``SparseProbes``); jointed robots by default
    sparse_jumps: bool = False  # free body (SE(3))
    joint_sparse_jumps: bool = True  # jointed robots
    # the free body where the checker's contacts are estimates (FCL between triangle meshes, the
    # OMPL.app problems): seeds 0-9, the stage's checks about 60% fewer, a repair's Easy 1,966 ->
    # 1,412, cubicles 7,614 -> 6,149, alpha-1.5 7,088 -> 6,460, spirelli (seeds 1-4, 6, 8, 9)
    # 36,321 -> 34,230, as long or shorter (docs/strategies.md)
    mesh_sparse_jumps: bool = True
    time_limit: float = param(OWN_TIME_LIMIT, 0, 3600)  # seconds of its own, 0: none (only the call's budget)


def greedy_shortcut(q: np.ndarray, checker, deadline: float = float("inf"), motions=None,
                    proven: list | None = None, probe_factor: float = SPARSE_FACTOR) -> np.ndarray:
    """From each kept node, jump to a far node with a valid straight motion (doubling search,
    then bisection back to the first failure): O(n log n) motion probes. Probes are checked on
    a grid ``probe_factor`` (``SPARSE_FACTOR``) times sparser than the checker's (most of them are thrown away:
    a probe that passes is superseded by a longer one); the jump chosen is then checked on the
    checker's grid, and on both unless ``motions`` is ``search_checks.Coarse`` (a caller that
    verifies the result itself), backing off toward the next node while it fails. ``proven``
    (a list): filled with one bool per edge of the result, whether that check passed on it (an
    edge kept from ``q`` as it was is not checked here)."""
    strict = motions is None or motions.strict
    n = len(q)
    if n < 3:
        if proven is not None:
            proven.extend([False] * max(0, n - 1))
        return q
    sparse = probe_factor * checker.resolution
    probe = lambda a, b: edge_valid(checker, a, b, sparse, check_ends=False)  # noqa: E731
    if strict:
        full = lambda a, b: motion_valid(checker, a, b)  # noqa: E731
    elif hasattr(motions, "jump"):  # ``SparseProbes``: the full grid left to the caller
        full = motions.jump
    else:
        full = lambda a, b: edge_valid(checker, a, b, check_ends=False)  # noqa: E731
    out, i = [0], 0
    while i < n - 1 and time.monotonic() < deadline:
        good, bad, k = i + 1, None, 2
        while True:
            j = min(i + k, n - 1)
            if j <= good:
                break
            if not probe(q[i], q[j]):
                bad = j
                break
            good = j
            if j == n - 1:
                break
            k *= 2
        while bad is not None and bad - good > 1:
            mid = (good + bad) // 2
            if probe(q[i], q[mid]):
                good = mid
            else:
                bad = mid
        checked = False
        while good > i + 1:
            if full(q[i], q[good]):
                checked = True
                break
            good = i + 1 + (good - i - 1) // 2  # the finer states failed: back off
        if proven is not None:
            proven.append(checked)
        out.append(good)
        i = good
    if out[-1] != n - 1:  # out of time: keep the rest as it was
        if proven is not None:
            proven.extend([False] * (n - 1 - out[-1]))
        out.extend(range(out[-1] + 1, n))
    return q[out]


def _lazily(search, q: np.ndarray, ctx: Context) -> np.ndarray:
    """``search(motions)``'s result, probing on the checker's grid alone (``Coarse``); its new
    edges are then checked on both grids, and if one fails, it runs again on ``Strict`` with the
    same random draws, so the result is valid and strict-valid by construction, deterministically.
    With ``ctx.coarse`` the caller checks the result itself: no check here."""
    checker, rng = ctx.checker, ctx.rng
    if ctx.coarse:
        return search(Coarse(checker))
    state = rng.bit_generator.state
    out = search(Coarse(checker))
    if new_edges_valid(checker, q, out):
        return out
    rng.bit_generator.state = state
    return search(Strict(checker))


def random_shortcut(q: np.ndarray, checker, rng, max_steps: int, max_empty: int,
                    deadline: float = float("inf"), motions=None) -> np.ndarray:
    """OMPL's shortcutPath: two random points on the path; if the straight motion between them
    is valid and shorter, it replaces the piece between them. ``motions``: how probes are
    checked (``search_checks.Strict`` by default)."""
    space = checker.space
    motions = motions or Strict(checker)
    empty = 0
    min_gain = 1e-3 * float(np.sum(space.distance_many(q[:-1], q[1:]))) if len(q) > 1 else 0.0
    cum = None
    for _ in range(max_steps):
        if len(q) < 3 or empty >= max_empty or time.monotonic() > deadline:
            break
        if cum is None:  # the path changed
            cum = arc_lengths(q, space).tolist()
        s1, s2 = sorted(rng.uniform(0, cum[-1], size=2).tolist())  # np.sort's order, without its call
        (i, t1), (j, t2) = _locate(cum, s1), _locate(cum, s2)
        if j <= i:
            empty += 1
            continue
        # snap to a node when the point is close to it (fewer, cleaner nodes)
        tol = 1e-3 * cum[-1]
        left = s1 - cum[i] > tol
        right = cum[j + 1] - s2 > tol
        a = space.interpolate(q[i], q[i + 1], t1) if left else q[i]
        b = space.interpolate(q[j], q[j + 1], t2) if right else q[j + 1]
        old_len = (s2 if right else cum[j + 1]) - (s1 if left else cum[i])
        if space.distance(a, b) >= old_len - min_gain:  # not worth its motion checks
            empty += 1
            continue
        ok = motions.probe(a, b)
        ok = ok and (not left or motions.piece(q[i], a)) and (not right or motions.piece(b, q[j + 1]))
        if not ok:
            empty += 1
            continue
        piece = ([a] if left else [q[i]]) + ([b] if right else [q[j + 1]])
        q = np.vstack([q[:i + 1] if left else q[:i], np.array(piece), q[j + 1:] if right else q[j + 2:]])
        cum, empty = None, 0
    return q


@register("postprocess", "shortcut", params=ShortcutParams)
def shortcut(path: Path, ctx: Context) -> Path:
    p = _params(ShortcutParams, ctx, "shortcut")
    deadline = ctx.deadline_within(p.time_limit)
    q = path.states

    def search(motions):
        sparse = p.sparse_jumps if path.space.kind == "se3" else p.joint_sparse_jumps
        if path.space.kind == "se3" and getattr(ctx.checker, "contacts_estimated", False):
            sparse = p.mesh_sparse_jumps
        if sparse and ctx.coarse and ctx.sparse is not None:
            motions = SparseProbes(ctx.checker, ctx.sparse)
        out = greedy_shortcut(q, ctx.checker, deadline, motions) if p.greedy else q
        return random_shortcut(out, ctx.checker, ctx.rng, p.max_steps, p.max_empty_steps, deadline, motions)
    return Path(_lazily(search, q, ctx), path.space, dict(path.metadata))


# --- partial shortcut ----------------------------------------------------------------
@dataclass(frozen=True)
class PartialShortcutParams:
    max_steps: int = param(100, 0, 1_000_000)
    max_empty_steps: int = param(30, 0, 1_000_000)
    min_gain: float = param(0.005, 0, 1)  # skip a change that saves less than this fraction of the path's length (not worth its checks)
    time_limit: float = param(OWN_TIME_LIMIT, 0, 3600)  # seconds of its own, 0: none (only the call's budget)


def _components(space) -> list[np.ndarray]:
    if space.kind == "se3":
        return [np.arange(0, 3), np.arange(3, 7)]
    return [np.array([k]) for k in range(space.dim)]


@register("postprocess", "partial-shortcut", params=PartialShortcutParams)
def partial_shortcut(path: Path, ctx: Context) -> Path:
    """OMPL's partialShortcutPath: between two random nodes, one component of the intermediate
    nodes is set to its interpolation between the two; kept when valid and shorter. Probes on
    the checker's grid (``_lazily``), like ``shortcut``."""
    p = _params(PartialShortcutParams, ctx, "partial-shortcut")
    deadline = ctx.deadline_within(p.time_limit)
    space, checker, rng = path.space, ctx.checker, ctx.rng
    comps = _components(space)
    joints = space.kind != "se3"  # a component is one joint: nothing to normalise

    def search(motions):
        # a caller that judges the result and bridges what fails (``ctx.sparse``) is left the
        # checker's full grid: ``Sparse``
        chain = Sparse(checker, ctx.sparse).chain if ctx.coarse and ctx.sparse is not None else motions.chain
        q = path.states.copy()
        min_gain = max(1e-9, p.min_gain * path.length())
        empty = 0
        for _ in range(p.max_steps):
            n = len(q)
            if n < 3 or empty >= p.max_empty_steps or time.monotonic() > deadline:
                break
            i, j = sorted(rng.choice(n, size=2, replace=False).tolist())
            if j - i < 2:
                empty += 1
                continue
            comp = comps[int(rng.integers(len(comps)))]
            cum = arc_lengths(q[i:j + 1], space)
            ts = cum[1:-1] / cum[-1] if cum[-1] > 0 else np.linspace(0, 1, j - i + 1)[1:-1]
            if joints:  # one joint's column of space.interpolate (the same values), in place
                c = comp[0]
                piece = q[i:j + 1].copy()
                piece[1:-1, c] = q[i, c] + ts * (q[j, c] - q[i, c])
                new = piece[1:-1]
            else:
                interp = space.interpolate(q[i], q[j], ts)
                new = q[i + 1:j].copy()
                new[:, comp] = interp[:, comp]
                new = space.normalize(new)
                piece = np.vstack([q[i][None], new, q[j][None]])
            if np.cumsum(space.distance_many(piece[:-1], piece[1:]))[-1] >= cum[-1] - min_gain:  # not worth its checks
                empty += 1
                continue
            if chain(piece):  # nodes, then all edges coarse to fine (early exit)
                q[i + 1:j] = new
                empty = 0
            else:
                empty += 1
        return q
    return Path(_lazily(search, path.states, ctx), space, dict(path.metadata))


# --- reduce vertices -----------------------------------------------------------------
@dataclass(frozen=True)
class ReduceVerticesParams:
    max_steps: int = param(0, 0, 10_000_000)  # 0: as many as the path has nodes (OMPL's default)
    max_empty_steps: int = param(0, 0, 10_000_000)  # 0: as many as the path has nodes
    range_ratio: float = param(0.33, 0, 1)  # how far apart (in nodes, as a fraction of the path) a pair may be
    time_limit: float = param(OWN_TIME_LIMIT, 0, 3600)  # seconds of its own, 0: none (only the call's budget)


@register("postprocess", "reduce-vertices", params=ReduceVerticesParams)
def reduce_vertices(path: Path, ctx: Context) -> Path:
    """OMPL's reduceVertices: random pairs of nodes at most ``range_ratio`` of the path apart;
    the nodes between them go when the straight motion is valid."""
    p = _params(ReduceVerticesParams, ctx, "reduce-vertices")
    deadline = ctx.deadline_within(p.time_limit)
    checker, rng = ctx.checker, ctx.rng
    q0 = path.states

    def search(motions):
        q = q0
        steps = p.max_steps or len(q)
        max_empty = p.max_empty_steps or len(q)
        empty = 0
        for _ in range(steps):
            n = len(q)
            if n < 3 or empty >= max_empty or time.monotonic() > deadline:
                break
            reach = max(2, int(p.range_ratio * n))
            i = int(rng.integers(n - 2))
            j = int(rng.integers(i + 2, min(n - 1, i + reach) + 1))
            if motions.probe(q[i], q[j]):
                q = np.vstack([q[:i + 1], q[j:]])
                empty = 0
            else:
                empty += 1
        return q
    return Path(_lazily(search, q0, ctx), path.space, dict(path.metadata))


# --- B-spline-style smoothing --------------------------------------------------------
@dataclass(frozen=True)
class SmoothParams:
    max_steps: int = param(3, 0, 20)  # subdivide-and-smooth rounds (OMPL: 5)
    min_change: float = param(0.0, 0, 1e6)  # skip moves smaller than this (space distance units)
    max_nodes: int = param(2000, 2, 1_000_000)  # stop subdividing beyond this many nodes
    time_limit: float = param(OWN_TIME_LIMIT, 0, 3600)  # seconds of its own, 0: none (only the call's budget)


def _subdivide(q: np.ndarray, checker) -> np.ndarray:
    """Insert each edge's midpoint where both halves pass the motion check (they lie on a valid
    edge, but the halves are checked at a different discretisation, so they are re-checked)."""
    space = checker.space
    out = [q[0]]
    for a, b in zip(q[:-1], q[1:]):
        m = space.interpolate(a, b, 0.5)
        if motion_valid(checker, a, m) and motion_valid(checker, m, b):
            out.append(m)
        out.append(b)
    return np.array(out)


@register("postprocess", "smooth", params=SmoothParams)
def smooth(path: Path, ctx: Context) -> Path:
    """OMPL's smoothBSpline, with every moved node's two new motions re-checked."""
    p = _params(SmoothParams, ctx, "smooth")
    deadline = ctx.deadline_within(p.time_limit)
    space, checker = path.space, ctx.checker
    q = path.states
    if len(q) < 3:
        return path
    for _ in range(p.max_steps):
        if time.monotonic() > deadline or 2 * len(q) > p.max_nodes:
            break
        q = _subdivide(q, checker)
        moved = 0
        for i in range(2, len(q) - 1, 2):
            if time.monotonic() > deadline:
                break
            t1 = space.interpolate(q[i - 1], q[i], 0.5)
            t2 = space.interpolate(q[i], q[i + 1], 0.5)
            t = space.interpolate(t1, t2, 0.5)
            if space.distance(t, q[i]) <= p.min_change:
                continue
            if checker.is_valid(t) and motion_valid(checker, q[i - 1], t) and motion_valid(checker, t, q[i + 1]):
                q[i] = t
                moved += 1
        if not moved:
            break
    return Path(q, space, dict(path.metadata))


# --- relax -------------------------------------------------------------------------
@dataclass(frozen=True)
class RelaxParams:
    sweeps: int = param(4, 0, 100)  # passes over the interior nodes (each stops early once nothing moves)
    tries: int = param(3, 1, 20)  # blends tried per node and component: 1, 1/2, 1/4, ...
    time_limit: float = param(OWN_TIME_LIMIT, 0, 3600)  # seconds of its own, 0: none (only the call's budget)


@register("postprocess", "relax", params=RelaxParams)
def relax(path: Path, ctx: Context) -> Path:
    """Each interior node in turn, one component at a time (SE(3): rotation, then position;
    joints: all at once), moves toward its place on the straight motion between its neighbours
    (at its arc-length fraction), fully or by 1/2, 1/4, ... of the way, the first blend that is
    shorter and whose node and two motions are valid. A node that random shortcuts keep because
    no straight motion past it is valid (a recording's turn of the wrist, say) still loses the
    part of its detour that obstacles allow. Deterministic: no random draws."""
    p = _params(RelaxParams, ctx, "relax")
    deadline = ctx.deadline_within(p.time_limit)
    space, checker = path.space, ctx.checker
    q = path.states.copy()
    comps = [np.arange(3, 7), np.arange(0, 3)] if space.kind == "se3" else [np.arange(space.dim)]
    for _ in range(p.sweeps):
        moved = False
        for i in range(1, len(q) - 1):
            for comp in comps:
                if time.monotonic() > deadline:
                    return Path(q, space, dict(path.metadata))
                a, b = space.distance(q[i - 1], q[i]), space.distance(q[i], q[i + 1])
                if a + b <= 0:
                    continue
                aim = space.interpolate(q[i - 1], q[i + 1], a / (a + b))
                for k in range(p.tries):
                    t = space.interpolate(q[i], aim, 0.5 ** k)
                    new = q[i].copy()
                    new[comp] = t[comp]
                    new = space.normalize(new)
                    if space.distance(q[i - 1], new) + space.distance(new, q[i + 1]) >= a + b - 1e-9:
                        break  # no shorter (a smaller blend would not be either)
                    if (checker.is_valid(new) and motion_valid(checker, q[i - 1], new)
                            and motion_valid(checker, new, q[i + 1])):
                        q[i], moved = new, True
                        break
        if not moved:
            break
    return Path(q, space, dict(path.metadata))


# --- resample ------------------------------------------------------------------------
@dataclass(frozen=True)
class ResampleParams:
    spacing: float = param(0.0, 0, 1e6)  # target node spacing (space distance units); 0: 8 x the checker's resolution
    time_limit: float = param(OWN_TIME_LIMIT, 0, 3600)  # seconds of its own, 0: none (only the call's budget)
    # False: split long edges without checking the parts, for a caller that runs the strict
    # path evaluator on the result right after (pathmod.stringpull: one vectorised check, not
    # four coarse-to-fine ones per part) and keeps the unsplit edge if it fails
    check_splits: bool = True


@register("postprocess", "resample", params=ResampleParams)
def resample(path: Path, ctx: Context) -> Path:
    """Toward one node every ``spacing``: merge nodes closer than half of it (when the merged
    motion is valid) and split edges longer than 1.5x it into equal parts (each part re-checked,
    unless ``check_splits`` is off; an edge whose parts fail stays whole)."""
    p = _params(ResampleParams, ctx, "resample")
    deadline = ctx.deadline_within(p.time_limit)
    space, checker = path.space, ctx.checker
    spacing = p.spacing or 8 * checker.resolution
    q = path.states
    if len(q) < 2:
        return path
    # merge: drop node k when it is close to the last kept node and the jump over it is valid
    keep = [q[0]]
    for k in range(1, len(q) - 1):
        if (space.distance(keep[-1], q[k]) < spacing / 2 and time.monotonic() < deadline
                and motion_valid(checker, keep[-1], q[k + 1])):
            continue
        keep.append(q[k])
    keep.append(q[-1])
    # split long edges: every part of every split edge checked in one batch
    keep = np.array(keep)
    mids = {}
    for k, (a, b) in enumerate(zip(keep[:-1], keep[1:])):
        d = space.distance(a, b)
        parts = int(np.ceil(d / spacing - 1e-9))
        if parts >= 2 and d > 1.5 * spacing:
            mids[k] = np.vstack([a[None], space.interpolate(a, b, np.arange(1, parts) / parts), b[None]])
    # coarse, with ``sweep`` to come on a checker it can certify: the parts lie on motions that
    # were valid whole, and the certificate proves each part free or detours it (the path's
    # judgement then checks what it did not cover), so checking them here proves nothing more
    swept = ctx.coarse and "sweep" in ctx.later and getattr(checker, "supports_distance", False)
    if mids and p.check_splits and not swept and time.monotonic() < deadline:
        chains = list(mids.values())
        grids = (checker.resolution,) if ctx.coarse else None  # None: both (see _lazily for coarse)
        ok = pairs_valid(checker, np.concatenate([c[:-1] for c in chains]), np.concatenate([c[1:] for c in chains]),
                         grids)
        owner = np.repeat(np.arange(len(chains)), [len(c) - 1 for c in chains])
        bad = set(np.unique(owner[~ok]).tolist())
        mids = {k: c[1:-1] for n, (k, c) in enumerate(mids.items()) if n not in bad}  # a failed edge stays whole
    elif swept and mids:
        # ... but an edge may be valid on the checker's grid alone (its strict grid deferred,
        # ``Context.deferred``): a split node off that grid can collide, which no certificate
        # detours (maze seed 0: the whole post-processing redone strictly, 4x its checks). The
        # split nodes are checked (one batch); an edge with a colliding one stays whole
        # (the ones of edges proven on both grids, ``Context.verified``, are left to the sweep)
        mids = {k: c[1:-1] for k, c in mids.items()}
        keys = edge_keys(keep)
        todo = [k for k in mids if ctx.verified is None or keys[k] not in ctx.verified]
        if todo:
            ok = checker.valid_batch(np.concatenate([mids[k] for k in todo]))
            owner = np.repeat(todo, [len(mids[k]) for k in todo])
            for k in set(np.unique(owner[~ok]).tolist()):
                del mids[k]
    elif not p.check_splits:  # the caller judges the result at once (see ResampleParams)
        mids = {k: c[1:-1] for k, c in mids.items()}
    else:
        mids = {}
    out = [keep[0]]
    for k in range(len(keep) - 1):
        out.extend(mids.get(k, ()))
        out.append(keep[k + 1])
    return Path(np.array(out), space, dict(path.metadata))


__all__ = ["shortcut", "partial_shortcut", "reduce_vertices", "smooth", "relax", "resample", "greedy_shortcut",
           "random_shortcut"]
