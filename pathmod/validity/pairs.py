"""Which geom pairs a checker tests: exactly the pairs ``mj_collision`` would test between the
agent and the world (both checkers and the default resolution rule use this one function).

A pair (agent geom, world geom) is tested iff ``(ct1 & ca2) || (ct2 & ca1)``, the two geoms are
not on the same weld body, not parent and child through welds (unless ``filterparent`` is
disabled; the world body is exempt), and not excluded by ``<exclude>``; explicit ``<pair>``
elements are added regardless; ``mjDSBL_CONTACT`` / ``mjDSBL_CONSTRAINT`` switch every pair off.
Agent-agent (self-collision) pairs are not tested by either checker, so they are not returned.
"""

from __future__ import annotations

import mujoco


def allowed_pairs(m: mujoco.MjModel, agent_geoms, world_geoms) -> set[tuple[int, int]]:
    """(agent geom, world geom) pairs that ``mj_collision`` would test (see module docstring)."""
    pairs: set[tuple[int, int]] = set()
    if m.opt.disableflags & (mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT):
        return pairs
    filterparent = not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    excluded = set()
    for sig in m.exclude_signature:
        b1, b2 = int(sig) >> 16, int(sig) & 0xFFFF
        excluded.add((b1, b2)); excluded.add((b2, b1))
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
