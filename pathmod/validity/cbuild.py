"""Compiling pathmod's C loops (``_collide.c``, ``_distance.c``, ``pathmod/_feedback.c``) into the
cache, and starting that early in the background (``prebuild``).

Each library is compiled with the system C compiler (``cc``, or ``$CC``) against the headers and
``libmujoco`` inside the installed ``mujoco`` wheel, into ``pathmod.cache.cache_dir()``, keyed by
its source, the shared header, that library file (path, size, modification time: a new MuJoCo
release is a new file), the platform and the flags. Nothing here imports MuJoCo or numpy, so a
command can start the compiler before its own imports (issue #19: a first run's compile is 0.4 s
of CPU, 0.8-1 s of wall on 2 cores, the largest part of a cold load).
"""

from __future__ import annotations

import glob
import hashlib
import os
import subprocess
import sys
import tempfile
import threading

from ..cache import cache_dir

_HERE = os.path.dirname(os.path.abspath(__file__))
COLLIDE_SRC = os.path.join(_HERE, "_collide.c")
DISTANCE_SRC = os.path.join(_HERE, "_distance.c")
LAYOUT_H = os.path.join(_HERE, "_layout.h")
#: -ffp-contract=off: no fused multiply-adds, so C arithmetic rounds as numpy's does
FLAGS = ("-O2", "-ffp-contract=off", "-shared", "-fPIC")


def _mujoco_dir() -> str:
    m = sys.modules.get("mujoco")
    if m is not None:
        return os.path.dirname(os.path.abspath(m.__file__))
    import importlib.util
    spec = importlib.util.find_spec("mujoco")  # where it is, without importing it
    if spec is None or not spec.submodule_search_locations:
        raise OSError("the mujoco package is not installed")
    return os.path.abspath(list(spec.submodule_search_locations)[0])


def plan(src_path: str, stem: str) -> tuple[str, list[str], list[str]]:
    """(the cached library's path, the compiler's arguments before ``-o OUT`` and after it)."""
    mjdir = _mujoco_dir()
    inc = os.path.join(mjdir, "include")
    libs = sorted(glob.glob(os.path.join(mjdir, "libmujoco.so*")) + glob.glob(os.path.join(mjdir, "libmujoco*.dylib")))
    if not os.path.isfile(os.path.join(inc, "mujoco", "mujoco.h")) or not libs:
        raise OSError(f"the mujoco package at {mjdir} ships no headers or library")
    h = hashlib.sha256()
    for f in (src_path, LAYOUT_H):  # the header is included by every source: part of the key
        with open(f, "rb") as fh:
            h.update(fh.read())
    st = os.stat(libs[-1])
    h.update(f"{libs[-1]} {st.st_size} {st.st_mtime_ns} {sys.platform} {' '.join(FLAGS)}".encode())
    target = os.path.join(cache_dir(), f"{stem}_{h.hexdigest()[:16]}.so")
    cc = os.environ.get("CC", "cc")
    # link the very library the Python bindings load, so both share one copy of MuJoCo
    return (target, [cc, *FLAGS, f"-I{inc}", f"-I{_HERE}"],
            [src_path, libs[-1], f"-Wl,-rpath,{mjdir}", "-lpthread", "-lm"])


#: library path -> the thread compiling it in the background (``prebuild``)
_building: dict[str, threading.Thread] = {}


def build(src_path: str = COLLIDE_SRC, stem: str = "pathmod_collide") -> str:
    """Compile ``src_path`` into a cached shared library, or wait for ``prebuild``'s compile of it;
    its path. OSError when the compiler fails or there are no headers."""
    target, pre, post = plan(src_path, stem)
    pending = _building.get(target)
    if pending is not None and pending is not threading.current_thread():
        pending.join()  # prebuild() is compiling it: wait (an error there is ours to raise below)
    if os.path.isfile(target):
        return target
    out_dir = os.path.dirname(target)
    os.makedirs(out_dir, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out_dir)
    os.close(fd)
    try:
        r = subprocess.run([*pre, "-o", tmp, *post], capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            raise OSError(f"{pre[0]} failed: {r.stderr.strip()[:500]}")
        os.replace(tmp, target)  # atomic: concurrent builders never see a partial file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


def prebuild() -> None:
    """Start compiling, in a background thread, the C loops a check loads (the collision loop,
    the distance loop) that this machine has not built yet, so the compiler runs on another
    core while the command imports and reads its scene. Whoever loads one waits for it
    (``build``); a compiler that fails there fails again in that ``build``, which raises."""
    if os.environ.get("PATHMOD_NO_CLOOP"):
        return
    todo = []
    for src, stem in ((COLLIDE_SRC, "pathmod_collide"), (DISTANCE_SRC, "pathmod_distance")):
        try:
            target = plan(src, stem)[0]
        except OSError:
            return  # no MuJoCo headers: the loader says why when it is asked
        if not os.path.isfile(target) and target not in _building:
            todo.append((target, src, stem))
    if not todo:
        return

    def build_all():
        for target, src, stem in todo:
            try:
                build(src, stem)
            except (OSError, subprocess.SubprocessError):
                pass  # the loader's own build tries again and reports it
            finally:
                _building.pop(target, None)
    # not a daemon: an interpreter that exits meanwhile waits for the compiler, which would
    # otherwise leave its temporary file behind
    t = threading.Thread(target=build_all, name="pathmod-cc")
    for target, _, _ in todo:
        _building[target] = t
    t.start()
