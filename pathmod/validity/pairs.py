"""Which geom pairs a checker tests: exactly the pairs ``mj_collision`` would test between the
agent and the world (both checkers and the default resolution rule use this one function).

A pair (agent geom, world geom) is tested iff ``(ct1 & ca2) || (ct2 & ca1)``, the two geoms are
not on the same weld body, not parent and child through welds (unless ``filterparent`` is
disabled; the world body is exempt), and not excluded by ``<exclude>``; explicit ``<pair>``
elements are added regardless; ``mjDSBL_CONTACT`` / ``mjDSBL_CONSTRAINT`` switch every pair off.
Agent-agent (self-collision) pairs are ``self_pairs``: the same filters between two agent geoms
(so parent and child links never pair, as in MuJoCo), minus the bodies an allowed-collision
matrix lets touch (``validity.acm``).
"""

from __future__ import annotations

import mujoco


def _filters(m: mujoco.MjModel):
    """(filterparent, excluded body pairs) of ``m``, or None when contacts are switched off."""
    if m.opt.disableflags & (mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT):
        return None
    filterparent = not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    excluded = set()
    for sig in m.exclude_signature:
        b1, b2 = int(sig) >> 16, int(sig) & 0xFFFF
        excluded.add((b1, b2)); excluded.add((b2, b1))
    return filterparent, excluded


def mujoco_tests(m: mujoco.MjModel, g1: int, g2: int, filterparent: bool, excluded) -> bool:
    """Whether ``mj_collision``'s filters let geoms ``g1`` and ``g2`` through (explicit
    ``<pair>``s aside): bits, same weld body, parent-child, ``<exclude>``."""
    ct, ca, weld = m.geom_contype, m.geom_conaffinity, m.body_weldid
    if not ((ct[g1] & ca[g2]) or (ct[g2] & ca[g1])):
        return False
    b1, b2 = int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])
    w1, w2 = int(weld[b1]), int(weld[b2])
    if w1 == w2:
        return False
    p1, p2 = int(weld[m.body_parentid[w1]]), int(weld[m.body_parentid[w2]])
    if filterparent and w1 != 0 and w2 != 0 and (w1 == p2 or w2 == p1):
        return False
    return (b1, b2) not in excluded


def body_pair(m: mujoco.MjModel, g1: int, g2: int) -> tuple[int, int]:
    """The bodies of two geoms, lower id first (how an allowed-collision matrix names a pair)."""
    b1, b2 = int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])
    return (b1, b2) if b1 <= b2 else (b2, b1)


def self_pairs(m: mujoco.MjModel, agent_geoms, allowed_bodies=frozenset()) -> list[tuple[int, int]]:
    """Agent-agent geom pairs (lower id first) that ``mj_collision`` would test, explicit
    ``<pair>``s between agent geoms included, minus those whose bodies are in ``allowed_bodies``
    (pairs of body ids, lower first: the allowed-collision matrix)."""
    f = _filters(m)
    if f is None:
        return []
    filterparent, excluded = f
    agent = sorted(int(g) for g in agent_geoms)
    out = set()
    for i, a in enumerate(agent):
        for b in agent[i + 1:]:
            if body_pair(m, a, b) not in allowed_bodies and mujoco_tests(m, a, b, filterparent, excluded):
                out.add((a, b))
    aset = set(agent)
    for p in range(m.npair):
        g1, g2 = int(m.pair_geom1[p]), int(m.pair_geom2[p])
        if g1 != g2 and g1 in aset and g2 in aset and body_pair(m, g1, g2) not in allowed_bodies:
            out.add((min(g1, g2), max(g1, g2)))
    return sorted(out)


def allowed_pairs(m: mujoco.MjModel, agent_geoms, world_geoms) -> set[tuple[int, int]]:
    """(agent geom, world geom) pairs that ``mj_collision`` would test (see module docstring)."""
    pairs: set[tuple[int, int]] = set()
    f = _filters(m)
    if f is None:
        return pairs
    filterparent, excluded = f
    ct, ca = m.geom_contype, m.geom_conaffinity
    weld = m.body_weldid
    for a in agent_geoms:
        ba = int(m.geom_bodyid[a])
        wa = int(weld[ba]); pa = int(weld[m.body_parentid[wa]])
        for w in world_geoms:
            bw = int(m.geom_bodyid[w])
            ww = int(weld[bw]); pw = int(weld[m.body_parentid[ww]])
            if not ((ct[a] & ca[w]) or (ct[w] & ca[a])):
                continue
            if wa == ww:
                continue
            if filterparent and wa != 0 and ww != 0 and (wa == pw or ww == pa):
                continue
            if (ba, bw) in excluded:
                continue
            pairs.add((int(a), int(w)))
    agent = set(int(g) for g in agent_geoms)
    for p in range(m.npair):
        g1, g2 = int(m.pair_geom1[p]), int(m.pair_geom2[p])
        if (g1 in agent) != (g2 in agent):
            pairs.add((g1, g2) if g1 in agent else (g2, g1))
    return pairs
