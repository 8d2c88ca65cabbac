"""pathmod's cache directory: built C loops, measured mesh thicknesses.

``$PATHMOD_CACHE`` when set, else ``$XDG_CACHE_HOME/pathmod``, else ``~/.cache/pathmod``. Every
entry is keyed by the content it was computed from, so a stale entry is never read; deleting the
directory only costs recomputation.
"""

from __future__ import annotations

import os


def cache_dir(sub: str = "") -> str:
    base = os.environ.get("PATHMOD_CACHE")
    if not base:
        xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        base = os.path.join(xdg, "pathmod")
    return os.path.join(base, sub) if sub else base
