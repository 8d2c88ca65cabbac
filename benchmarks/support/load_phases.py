"""Where ``pathmod repair`` spends its time before its first check (the child of ``pathmod bench
load``'s phase table).

Run as ``python -c "$(cat load_phases.py)" SCENE INPUT`` in a fresh process: it runs the real
``pathmod.cli.main(["repair", SCENE, INPUT, ...])`` with a timer around each loading step
(the functions below, looked up by name: a step the measured code lacks is skipped, so other
checkouts run it too) and stops when ``repair()`` is called, before any repair check. Each
step's time excludes the steps it calls (imports included: the first import of a module,
wherever it happens, is "imports"). Prints one JSON line: seconds per step (wall, and this
process's CPU), the total from the start of this script (the CPU total from the process's start:
the interpreter's own start is in "other"). Standalone (the standard library and pathmod only), so ``--against``
can run it on other code.
"""

import builtins
import contextlib
import io
import json
import os
import sys
import threading
import time

T0 = time.perf_counter()
#: (label, module, attribute path): the steps, in the order ``pathmod repair`` meets them
STEPS = (
    ("parser and plugins", "pathmod.cli", "build_parser"),
    ("path file", "pathmod.cli", "load_path"),
    ("COLLADA parse", "pathmod.scenes.collada", "read_collada"),
    ("COLLADA parse", "pathmod.scenes.collada", "_trimesh_read"),
    ("mesh conversion", "pathmod.scenes.ompl_app", "_convert"),
    ("mesh cache", "pathmod.scenes.collada", "cached_mesh"),
    ("mesh cache", "pathmod.scenes.collada", "_cache_get"),
    ("scene cache", "pathmod.scenes.ompl_app", "_scene_key"),
    ("scene cache", "pathmod.scenes.ompl_app", "_cached_scene"),
    ("scene cache", "pathmod.scenes.ompl_app", "_store_scene"),
    ("MJCF text", "pathmod.scenes.ompl_app", "build_mjcf"),
    ("MuJoCo compile", "pathmod.scene", "Scene.from_xml"),
    ("MuJoCo compile", "pathmod.scene", "Scene.from_file"),
    ("convexity test", "pathmod.scene", "nonconvex_mesh"),
    ("ACM", "pathmod.validity.acm", "allowed_collisions"),
    ("convex parts", "pathmod.convex", "decomposed_model"),
    ("resolution rule", "pathmod.resolution", "resolution_rule"),
    ("BVH build", "pathmod.validity.fcl_checker", "geom_to_fcl"),
    ("FCL checker", "pathmod.validity.fcl_checker", "FclChecker.__init__"),
    ("canary", "pathmod.validity.mujoco_support", "verify"),
    ("C loop build", "pathmod.validity.cloop", "_build"),
    ("MuJoCo checker", "pathmod.validity.mujoco_checker", "MujocoChecker.__init__"),
    ("MuJoCo cost figure", "pathmod.semantics", "mujoco_cost"),
    ("cost estimate", "pathmod.semantics", "check_cost"),
)
#: steps that keep the time of the steps they call (but not of imports, the canary or the C
#: loop's build): the canary's own checkers, the MuJoCo checker built only for the cost figure
ABSORB = {"canary", "MuJoCo cost figure"}
APART = {"imports", "canary", "C loop build"}
_absorbing = 0

_MAIN = threading.main_thread()
spent: dict[str, float] = {}  # wall seconds per step, without the steps it calls
cpu: dict[str, float] = {}  # this process's CPU seconds, likewise (a compiler's are not in it)
_stack: list[list[float]] = []  # the children's wall and CPU time of each open step


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _close(label: str, t: tuple[float, float]) -> None:
    now = _clock()
    dw, dc = now[0] - t[0], now[1] - t[1]
    kids = _stack.pop()
    spent[label] = spent.get(label, 0.0) + dw - kids[0]
    cpu[label] = cpu.get(label, 0.0) + dc - kids[1]
    if _stack:
        _stack[-1][0] += dw
        _stack[-1][1] += dc


def timed(label, fn):
    def wrapper(*a, **kw):
        global _absorbing
        if threading.current_thread() is not _MAIN:  # a background build: the main thread's wait is timed
            return fn(*a, **kw)
        if _absorbing and label not in APART:
            return fn(*a, **kw)
        t = _clock()
        _stack.append([0.0, 0.0])
        was, _absorbing = _absorbing, _absorbing + (label in ABSORB)
        try:
            return fn(*a, **kw)
        finally:
            _absorbing = was
            _close(label, t)
    wrapper.__wrapped__ = fn
    return wrapper


_import = builtins.__import__
_imported = timed("imports", _import)
import importlib  # noqa: E402
_import_module = importlib.import_module
_module_imported = timed("imports", _import_module)


def _timed_import(name, globals=None, locals=None, fromlist=(), level=0):
    if level == 0 and name in sys.modules and not fromlist:
        return _import(name, globals, locals, fromlist, level)
    try:
        return _imported(name, globals, locals, fromlist, level)
    finally:
        if _pending:
            patch()


def _timed_import_module(name, package=None):
    try:
        return _module_imported(name, package)
    finally:
        if _pending:
            patch()


class Stop(Exception):
    """repair() was reached: loading is over."""


def _stop(*a, **kw):
    raise Stop


_pending = [*STEPS, ("stop", "pathmod.repair", "repair")]


def patch() -> None:
    """Wrap each step whose module is imported by now (a module is never imported for this)."""
    for step in list(_pending):
        label, mod, attr = step
        m = sys.modules.get(mod)
        owner, _, name = attr.rpartition(".")
        obj = getattr(m, owner, None) if owner else m
        if obj is None:
            continue
        raw = obj.__dict__.get(name) if owner else getattr(m, name, None)
        if raw is None:
            continue
        _pending.remove(step)
        if label == "stop":
            setattr(obj, name, _stop)
        elif isinstance(raw, classmethod):
            setattr(obj, name, classmethod(timed(label, raw.__func__)))
        else:
            setattr(obj, name, timed(label, raw))


def main(argv) -> int:
    builtins.__import__ = _timed_import
    importlib.import_module = _timed_import_module
    os.environ.setdefault("MUJOCO_GL", "disable")
    t = _clock()
    _stack.append([0.0, 0.0])
    import pathmod.cli
    _close("imports", t)
    patch()
    out = os.path.join(os.path.dirname(os.path.abspath(argv[1])), "phases.out.npy")
    reached = False
    with contextlib.redirect_stdout(io.StringIO()) as text, contextlib.redirect_stderr(io.StringIO()) as err:
        try:
            rc = pathmod.cli.main(["repair", argv[0], argv[1], "-o", out, *argv[2:]])
        except Stop:
            reached, rc = True, 0
    total, total_cpu = time.perf_counter() - T0, time.process_time()
    builtins.__import__, importlib.import_module = _import, _import_module
    kids = os.times()
    print(json.dumps({"total": total, "cpu_total": total_cpu, "cpu_children": kids.children_user + kids.children_system,
                      "reached_repair": reached, "rc": rc, "steps": spent, "cpu": cpu,
                      "other": total - sum(spent.values()), "cpu_other": total_cpu - sum(cpu.values()),
                      "error": None if reached else (err.getvalue() or text.getvalue()).strip()[-300:]}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
