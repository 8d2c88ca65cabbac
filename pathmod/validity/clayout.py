"""ctypes mirrors of C structs, checked against the compiled C when a library loads.

Each of ``_collide.c``, ``_distance.c`` and ``_feedback.c`` exports a table of ``sizeof`` and
``offsetof`` for every struct Python fills in (``_layout.h``). ``check`` compares a
``ctypes.Structure`` with it: the same size, the same field names, each at the same offset. A
mismatch (a field added on one side only, a type changed, a reordered struct) raises
``LayoutError`` at load: it must never degrade into a silent fallback, since a wrong layout
gives wrong answers, not a crash.
"""

from __future__ import annotations

import ctypes


class LayoutError(RuntimeError):
    """A ctypes struct does not match the compiled C struct it mirrors."""


class _Entry(ctypes.Structure):
    _fields_ = [("name", ctypes.c_char_p), ("value", ctypes.c_int64)]


def read_table(lib: ctypes.CDLL, symbol: str) -> dict[str, int]:
    """The layout table ``symbol()`` of ``lib`` returns: {"T": sizeof, "T.f": offsetof}."""
    fn = getattr(lib, symbol)
    fn.restype = ctypes.POINTER(_Entry)
    fn.argtypes = []
    p, out, i = fn(), {}, 0
    while p[i].name is not None:
        out[p[i].name.decode()] = int(p[i].value)
        i += 1
    return out


def check(table: dict[str, int], structs: dict[str, type[ctypes.Structure]], source: str) -> None:
    """Raise ``LayoutError`` unless each ``structs[c_name]`` has the C struct's size and fields."""
    problems = []
    for cname, py in structs.items():
        if cname not in table:
            problems.append(f"{cname}: not in {source}'s layout table")
            continue
        if ctypes.sizeof(py) != table[cname]:
            problems.append(f"{cname}: sizeof {table[cname]} in C, {ctypes.sizeof(py)} in {py.__name__}")
        c_fields = {k.split(".", 1)[1]: v for k, v in table.items() if k.startswith(cname + ".")}
        py_fields = {f[0]: getattr(py, f[0]).offset for f in py._fields_}
        for name in sorted(set(c_fields) | set(py_fields)):
            if name not in py_fields:
                problems.append(f"{cname}.{name}: in C, missing from {py.__name__}")
            elif name not in c_fields:
                problems.append(f"{cname}.{name}: in {py.__name__}, missing from C")
            elif c_fields[name] != py_fields[name]:
                problems.append(f"{cname}.{name}: offset {c_fields[name]} in C, {py_fields[name]} in {py.__name__}")
    if problems:
        raise LayoutError(f"ctypes layouts differ from {source} (fix the mirror): " + "; ".join(problems))
