"""pathmod's cache directory: built C loops, converted meshes, built scenes, mesh thicknesses.

``$PATHMOD_CACHE`` when set, else ``$XDG_CACHE_HOME/pathmod``, else ``~/.cache/pathmod``. Every
entry is keyed by the content it was computed from, so a stale entry is never read; deleting the
directory only costs recomputation.

``load_arrays`` / ``store_arrays``: a content-keyed store of named numpy arrays (``.npz``, one
file an entry). An entry is never trusted blindly: a missing, truncated or corrupt file (the zip's
CRC-32 of every array is checked as it is read), a missing array or one the caller's ``check``
refuses is a miss, rebuilt and written again. Writes go to a private temporary file renamed over
the entry, so a concurrent reader sees a whole entry or none, and two writers of one key both
leave a whole one. ``code_key`` puts the source of the modules that compute an entry into its
key: editing that code retires its entries without a version to bump.
"""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
import zipfile


def cache_dir(sub: str = "") -> str:
    base = os.environ.get("PATHMOD_CACHE")
    if not base:
        xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        base = os.path.join(xdg, "pathmod")
    return os.path.join(base, sub) if sub else base


_code: dict[tuple[str, ...], bytes] = {}


def code_key(*modules: str) -> bytes:
    """A digest of the named modules' source files (read once per process)."""
    if modules not in _code:
        import importlib.util
        h = hashlib.sha256()
        for name in modules:
            mod = sys.modules.get(name)
            path = mod.__file__ if mod is not None else importlib.util.find_spec(name).origin  # not imported for this
            with open(path, "rb") as f:
                h.update(f.read())
        _code[modules] = h.digest()
    return _code[modules]


def file_digest(path: str, h=None):
    """``h`` (default: a new sha256) updated with the file's bytes."""
    h = h or hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h


def _entry(sub: str, key: str) -> str:
    return os.path.join(cache_dir(sub), key + ".npz")


def load_arrays(sub: str, key: str, names, check=None) -> dict | None:
    """The arrays ``names`` of entry ``key`` in ``cache_dir(sub)``, or None when there is no whole,
    valid entry (see the module docstring). ``check(arrays)`` returning False refuses it too."""
    import numpy as np
    try:
        with np.load(_entry(sub, key), allow_pickle=False) as z:
            out = {n: z[n] for n in names}  # reads each array whole: its CRC-32 is checked
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None
    try:
        if check is not None and not check(out):
            return None
    except (IndexError, ValueError, TypeError):
        return None
    return out


def store_arrays(sub: str, key: str, **arrays) -> None:
    """Write entry ``key`` atomically; a cache that cannot be written costs time, not correctness."""
    import numpy as np
    d = cache_dir(sub)
    tmp = None
    try:
        os.makedirs(d, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=d, prefix=f".{key}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, _entry(sub, key))
        tmp = None
    except OSError:
        pass
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
