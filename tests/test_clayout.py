"""Every ctypes struct mirrored in Python matches the compiled C (sizeof, names, offsets)."""

from __future__ import annotations

import ctypes

import pytest

from pathmod import feedback
from pathmod.validity import clayout, cloop, distance

pytestmark = pytest.mark.skipif(cloop.load() is None, reason="no C loop here (no compiler)")


def _tables():
    collide = ctypes.CDLL(cloop._build())
    dist = ctypes.CDLL(cloop._build(distance._SRC, "pathmod_distance"))
    fb = ctypes.CDLL(cloop._build(feedback._SRC, "pathmod_feedback"))
    return {
        "_collide.c": (clayout.read_table(collide, "pathmod_collide_layout"),
                       {"plan_t": cloop._Plan, "ctx_t": cloop._Ctx, "edge_t": cloop._Edge,
                        "edges_t": cloop._Edges, "contacts_t": cloop._Contacts}),
        "_distance.c": (clayout.read_table(dist, "pathmod_distance_layout"), {"dplan_t": distance._Plan}),
        "_feedback.c": (clayout.read_table(fb, "pathmod_feedback_layout"),
                        {"fb_cfg": feedback._Cfg, "fb_out": feedback._Out, "fb_memo": feedback._Memo}),
    }


def test_every_mirror_matches_the_compiled_c():
    for source, (table, structs) in _tables().items():
        assert set(structs) <= set(table), source
        # every field of every struct is in the table (not only the sizes)
        for cname, py in structs.items():
            assert sum(k.startswith(cname + ".") for k in table) == len(py._fields_) > 0
        clayout.check(table, structs, source)  # raises on any difference


def test_a_changed_mirror_fails_loudly():
    table, _ = _tables()["_collide.c"]
    f = list(cloop._Edge._fields_)

    class Swapped(ctypes.Structure):  # theta and s swapped: same size, same names, other offsets
        _fields_ = f[:-2] + [f[-1], f[-2]]

    class Narrow(ctypes.Structure):  # theta as a float: another size
        _fields_ = [(n, ctypes.c_float if n == "theta" else t) for n, t in f]

    class Extra(ctypes.Structure):
        _fields_ = f + [("spare", ctypes.c_int)]

    with pytest.raises(clayout.LayoutError, match=r"edge_t\.theta: offset 32 in C, 40 in Swapped"):
        clayout.check(table, {"edge_t": Swapped}, "_collide.c")
    with pytest.raises(clayout.LayoutError, match="sizeof"):
        clayout.check(table, {"edge_t": Narrow}, "_collide.c")
    with pytest.raises(clayout.LayoutError, match="spare: in Extra, missing from C"):
        clayout.check(table, {"edge_t": Extra}, "_collide.c")
    with pytest.raises(clayout.LayoutError, match="not in"):
        clayout.check(table, {"nothing_t": Extra}, "_collide.c")


def test_a_mismatch_at_load_is_raised_not_a_fallback(monkeypatch):
    """cloop.load() with a wrong mirror raises (each time), instead of returning None and letting
    the checker fall back to mujoco.batch."""
    monkeypatch.setattr(cloop, "_tried", False)
    monkeypatch.setattr(cloop, "_lib", None)
    monkeypatch.setattr(cloop, "_layout_error", None)
    f = list(cloop._Edge._fields_)

    class Swapped(ctypes.Structure):
        _fields_ = f[:-2] + [f[-1], f[-2]]

    monkeypatch.setattr(cloop, "_Edge", Swapped)
    for _ in range(2):
        with pytest.raises(clayout.LayoutError):
            cloop.load()
