"""The C loop behind MujocoChecker's batch path: ``_collide.c``, built on first use.

Why: ``mujoco.batch`` runs ``mj_fwdPosition`` (inertia, factorisation, constraint assembly, ...)
and copies each simulation's state in and out, so on 2 cores it stays well below what
``mj_kinematics`` + ``mj_collision`` cost in C (docs/validity.md has the numbers). The loop in
``_collide.c`` does only those two calls, on ``nthread`` POSIX threads with one ``mjData`` each.

The library is compiled with the system C compiler (``cc``, or ``$CC``) against the headers and
``libmujoco`` that ship inside the installed ``mujoco`` wheel, into a cache directory
(``pathmod.cache.cache_dir()``: ``$PATHMOD_CACHE``, else ``$XDG_CACHE_HOME/pathmod``), keyed by the source and the MuJoCo version.
``load()`` returns None, with the reason in ``load.error``, when that is not possible (no
compiler, no headers, ``PATHMOD_NO_CLOOP=1``): callers then fall back to ``mujoco.batch``.
"""

from __future__ import annotations

import ctypes
import glob
import hashlib
import os
import subprocess
import sys
import tempfile

import mujoco
import numpy as np

from ..cache import cache_dir

_SRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_collide.c")
_lib = None
_tried = False


def _build(src_path: str = _SRC, stem: str = "pathmod_collide") -> str:
    """Compile ``src_path`` into a cached shared library (also used by ``pathmod.feedback``)."""
    mjdir = os.path.dirname(os.path.abspath(mujoco.__file__))
    inc = os.path.join(mjdir, "include")
    libs = sorted(glob.glob(os.path.join(mjdir, "libmujoco.so*")) + glob.glob(os.path.join(mjdir, "libmujoco*.dylib")))
    if not os.path.isfile(os.path.join(inc, "mujoco", "mujoco.h")) or not libs:
        raise OSError(f"the mujoco package at {mjdir} ships no headers or library")
    with open(src_path, "rb") as f:
        src = f.read()
    key = hashlib.sha256(src + mujoco.__version__.encode() + libs[-1].encode() + sys.platform.encode()).hexdigest()[:16]
    out_dir = cache_dir()
    target = os.path.join(out_dir, f"{stem}_{key}.so")
    if os.path.isfile(target):
        return target
    os.makedirs(out_dir, exist_ok=True)
    cc = os.environ.get("CC", "cc")
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out_dir)
    os.close(fd)
    # link the very library the Python bindings loaded, so both share one copy of MuJoCo
    cmd = [cc, "-O2", "-shared", "-fPIC", f"-I{inc}", "-o", tmp, src_path, libs[-1], f"-Wl,-rpath,{mjdir}", "-lpthread", "-lm"]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            raise OSError(f"{cc} failed: {r.stderr.strip()[:500]}")
        os.replace(tmp, target)  # atomic: concurrent builders never see a partial file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


def load():
    """The ctypes function ``pathmod_collision_free``, or None (reason in ``load.error``)."""
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    load.error = None
    if os.environ.get("PATHMOD_NO_CLOOP"):
        load.error = "disabled by PATHMOD_NO_CLOOP"
        return None
    try:
        lib = ctypes.CDLL(_build())
        f = lib.pathmod_collision_free
        f.restype = ctypes.c_int
        f.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p, ctypes.c_int64,
                      ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64]
        _lib = f
    except (OSError, subprocess.SubprocessError, AttributeError) as e:
        load.error = str(e)
        _lib = None
    return _lib


load.error = None


class CLoop:
    """Collision-free flags for many configurations of one model, on ``nthread`` threads.

    Holds one ``MjData`` per thread; like every checker, not for use from several Python threads.
    """

    #: below this many configurations per thread, starting a thread costs more than it saves
    min_per_thread = 256

    def __init__(self, model: mujoco.MjModel, adr, nthread: int):
        fn = load()
        if fn is None:
            raise OSError(f"C loop unavailable: {load.error}")
        self._fn = fn
        self.model = model
        self.nthread = max(1, int(nthread))
        self._datas = [mujoco.MjData(model) for _ in range(self.nthread)]
        self._ptrs = (ctypes.c_void_p * self.nthread)(*[d._address for d in self._datas])
        self._adr = np.ascontiguousarray(adr, dtype=np.int32)

    def collision_free(self, qs: np.ndarray) -> np.ndarray:
        qs = np.ascontiguousarray(qs, dtype=np.float64)
        n = len(qs)
        out = np.empty(n, dtype=np.uint8)
        if n:
            if qs.shape[1] != len(self._adr):
                raise ValueError(f"expected {len(self._adr)} coordinates, got {qs.shape[1]}")
            self._fn(self.model._address, self._ptrs, self.nthread, qs.ctypes.data, n, len(self._adr),
                     self._adr.ctypes.data, out.ctypes.data, self.min_per_thread)
        return out.view(bool)
