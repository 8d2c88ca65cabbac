"""Why a query end (start or goal) is invalid, in words: which joint is outside its limits, or
which bodies touch. A repair cannot move an end, so ``pathmod repair`` refuses an invalid one up
front ("goal is in collision: fr3_link7 touches fr3_link3") instead of searching until its
budget runs out."""

from __future__ import annotations

import numpy as np


def why_invalid(scene, checker, q) -> str | None:
    """None when ``q`` is valid for ``checker``; else what is wrong, e.g. "outside the joint
    limits: fr3_joint4 = 0 (range -3.042 .. -0.1518)" or "in collision: a touches b"."""
    q = np.asarray(q, float)
    if checker.is_valid(q):
        return None
    space = scene.space
    lo, hi = np.asarray(space.low, float), np.asarray(space.high, float)
    x = q[:len(lo)]
    out = np.flatnonzero(~((x >= lo) & (x <= hi)))  # NaN too
    if len(out):
        names = getattr(space, "names", None) or ("x", "y", "z")
        bad = [f"{names[i]} = {x[i]:.4g} (range {lo[i]:.4g} .. {hi[i]:.4g})" for i in out[:3]]
        what = "joint limits" if space.kind == "joints" else "bounds"
        return f"outside the {what}: " + ", ".join(bad) + (f" and {len(out) - 3} more" if len(out) > 3 else "")
    if not getattr(checker, "supports_contacts", False):
        return "in collision"
    m = getattr(checker, "model", None) or scene.model
    pairs = []
    for c in checker.contacts(q):
        a = m.body(int(m.geom_bodyid[c.agent_geom])).name
        w = m.body(int(m.geom_bodyid[c.world_geom])).name or "the world"
        if (a, w) not in pairs:
            pairs.append((a, w))
    if not pairs:
        return "in collision"
    text = f"{pairs[0][0]} touches {pairs[0][1]}"
    if len(pairs) > 1:
        text += "; " + "; ".join(f"{a} touches {w}" for a, w in pairs[1:3])
        text += f" (and {len(pairs) - 3} more pairs)" if len(pairs) > 3 else ""
    return f"in collision: {text}"


def end_problems(scene, checker, start, goal) -> list[str]:
    """``["start is in collision: ...", "goal is outside the joint limits: ..."]`` for the query
    ends that are invalid (an end that is None is not checked). A diagnosis, not part of the
    path's check: ``checker.stats`` is left as it was."""
    out = []
    states = checker.stats.states
    try:
        for name, q in (("start", start), ("goal", goal)):
            if q is not None:
                why = why_invalid(scene, checker, q)
                if why:
                    out.append(f"{name} is {why}")
    finally:
        checker.stats.states = states
    return out
