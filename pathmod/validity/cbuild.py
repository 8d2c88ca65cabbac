"""Compiling pathmod's C loops (``_collide.c``, ``_distance.c``, ``pathmod/_feedback.c``,
``pathmod/_topp.c``): at install time beside their sources (``BuildC``, setuptools' ``build_ext``
for pyproject.toml), else at first use into the cache, started early in the background
(``prebuild``).

Each library is compiled with the system C compiler (``cc``, or ``$CC``) against the headers and
``libmujoco`` inside the ``mujoco`` wheel. Installed ones (``prebuilt``) are named by their source,
the shared header, that library's file name and size (a MuJoCo release: its structs' layout), the
platform and the flags; one whose name does not match what is installed now (an edited source in
an editable install, another MuJoCo) is not used. Otherwise the library is compiled into
``pathmod.cache.cache_dir()``, keyed by the same plus the MuJoCo library's path and modification
time. Nothing here imports MuJoCo or numpy, so a command can start the compiler before its own
imports (issue #19: a first run's compile is 0.4 s of CPU, 0.8-1 s of wall on 2 cores, the largest
part of a cold load; an install that built them skips it). ``PATHMOD_NO_PREBUILT=1`` ignores the
installed libraries (to test the fallback).
"""

from __future__ import annotations

import glob
import hashlib
import os
import subprocess
import sys
import tempfile
import threading

# no package-relative import at module level: setuptools loads this file alone, by its path, for
# BuildC (pyproject.toml's cmdclass), in a build environment without pathmod's dependencies

_HERE = os.path.dirname(os.path.abspath(__file__))
COLLIDE_SRC = os.path.join(_HERE, "_collide.c")
DISTANCE_SRC = os.path.join(_HERE, "_distance.c")
LAYOUT_H = os.path.join(_HERE, "_layout.h")
FEEDBACK_SRC = os.path.join(os.path.dirname(_HERE), "_feedback.c")
TOPP_SRC = os.path.join(os.path.dirname(_HERE), "_topp.c")
#: library stem -> its source: every C library pathmod loads (pyproject.toml's ext-modules list
#: the same: pathmod.validity.<stem> for the first two, pathmod.<stem> for the others)
SOURCES = {"pathmod_collide": COLLIDE_SRC, "pathmod_distance": DISTANCE_SRC,
           "pathmod_feedback": FEEDBACK_SRC, "pathmod_topp": TOPP_SRC}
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


def _mujoco_lib(mjdir: str) -> str:
    """The MuJoCo library inside the wheel at ``mjdir`` (OSError without it or its headers)."""
    libs = sorted(glob.glob(os.path.join(mjdir, "libmujoco.so*")) + glob.glob(os.path.join(mjdir, "libmujoco*.dylib")))
    if not os.path.isfile(os.path.join(mjdir, "include", "mujoco", "mujoco.h")) or not libs:
        raise OSError(f"the mujoco package at {mjdir} ships no headers or library")
    return libs[-1]


def _key(src_path: str, mjlib: str) -> "hashlib._Hash":
    """What a library depends on wherever it was built: its source, the shared header, MuJoCo's
    release (its library's file name and size), the platform and the flags."""
    h = hashlib.sha256()
    for f in (src_path, LAYOUT_H):  # the header is included by every source: part of the key
        with open(f, "rb") as fh:
            h.update(fh.read())
    h.update(f"{os.path.basename(mjlib)} {os.path.getsize(mjlib)} {sys.platform} {' '.join(FLAGS)}".encode())
    return h


def prebuilt_name(src_path: str, stem: str, mjdir: str) -> str:
    """The file name an install-time build of ``src_path`` gets (beside the source)."""
    return f"{stem}_{_key(src_path, _mujoco_lib(mjdir)).hexdigest()[:16]}.so"


def prebuilt(src_path: str, stem: str) -> str | None:
    """The library built at install time for this source and this MuJoCo, if there is one."""
    if os.environ.get("PATHMOD_NO_PREBUILT"):
        return None
    try:
        path = os.path.join(os.path.dirname(src_path), prebuilt_name(src_path, stem, _mujoco_dir()))
    except OSError:
        return None
    return path if os.path.isfile(path) else None


def command(src_path: str, mjdir: str, out: str, rpath: bool = True) -> list[str]:
    """The compiler's command line that builds ``src_path`` into ``out``. Linked against the very
    library the Python bindings load, so both share one copy of MuJoCo: by its path (``rpath``),
    or, for a library built at install time in a build environment that is then deleted, by its
    name alone (``load_prebuilt`` loads MuJoCo's library first)."""
    mjlib = _mujoco_lib(mjdir)
    cc = os.environ.get("CC", "cc")
    return [cc, *FLAGS, f"-I{os.path.join(mjdir, 'include')}", f"-I{_HERE}", "-o", out, src_path, mjlib,
            *([f"-Wl,-rpath,{mjdir}"] if rpath else []), "-lpthread", "-lm"]


def plan(src_path: str, stem: str) -> tuple[str, list[str], list[str]]:
    """(the cached library's path, the compiler's arguments before ``-o OUT`` and after it)."""
    from ..cache import cache_dir
    mjdir = _mujoco_dir()
    mjlib = _mujoco_lib(mjdir)
    h = _key(src_path, mjlib)
    st = os.stat(mjlib)  # the cache is per machine: a replaced file of the same name is rebuilt
    h.update(f"{mjlib} {st.st_mtime_ns}".encode())
    target = os.path.join(cache_dir(), f"{stem}_{h.hexdigest()[:16]}.so")
    cmd = command(src_path, mjdir, "OUT")
    i = cmd.index("-o")
    return target, cmd[:i], cmd[i + 2:]


def _load_mujoco_lib() -> None:
    """Load the installed MuJoCo library (once; a no-op after ``import mujoco``), so that a library
    built at install time, which names it without a path, links against this one."""
    import ctypes
    ctypes.CDLL(_mujoco_lib(_mujoco_dir()))


#: library path -> the thread compiling it in the background (``prebuild``)
_building: dict[str, threading.Thread] = {}


def build(src_path: str = COLLIDE_SRC, stem: str = "pathmod_collide") -> str:
    """Compile ``src_path`` into a cached shared library, or wait for ``prebuild``'s compile of it;
    its path. The library built at install time when there is one. OSError when the compiler
    fails or there are no headers."""
    done = prebuilt(src_path, stem)
    if done is not None:
        _load_mujoco_lib()
        return done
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
        if prebuilt(src, stem) is not None:
            continue  # built at install time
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


def __getattr__(name: str):
    # BuildC on demand: setuptools is imported only by the build that asks for it
    if name == "BuildC":
        return _build_c_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _build_c_class():
    """setuptools' ``build_ext`` that builds the C libraries (pyproject.toml's ext-modules) with
    the command the first-use build runs (same compiler, flags and headers, so the same
    arithmetic), named as ``prebuilt`` looks for them. A library that cannot be built (no
    compiler, no MuJoCo in the build environment) is skipped with a warning: it is then compiled at
    first use, as before."""
    from setuptools.command.build_ext import build_ext
    from setuptools.errors import CompileError

    class BuildC(build_ext):
        def get_ext_filename(self, fullname: str) -> str:
            *pkg, stem = fullname.split(".")
            try:
                name = prebuilt_name(SOURCES[stem], stem, _mujoco_dir())
            except OSError:
                name = f"{stem}.so"  # cannot be built: build_extension says why
            return os.path.join(*pkg, name)

        def build_extension(self, ext) -> None:
            stem = ext.name.rsplit(".", 1)[-1]
            out = self.get_ext_fullpath(ext.name)
            os.makedirs(os.path.dirname(out), exist_ok=True)
            try:
                cmd = command(SOURCES[stem], _mujoco_dir(), out, rpath=False)
                r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
            except (OSError, subprocess.SubprocessError) as e:
                raise CompileError(f"{stem}: {e}") from None
            if r.returncode != 0:
                raise CompileError(f"{stem}: {cmd[0]} failed: {r.stderr.strip()[:500]}")
            # a build directory reused after the source changed still holds the library built
            # for the old source (another name): it would go into the wheel too
            for old in glob.glob(os.path.join(os.path.dirname(out), f"{stem}_*.so")):
                if os.path.abspath(old) != os.path.abspath(out):
                    os.unlink(old)

    return BuildC
