"""The scenes a service can repair in: pathmod's built-ins plus ``<scene dir>/<name>.xml`` (MJCF)
or ``<scene dir>/<name>.cfg`` (an OMPL.app problem, checked with FCL).

A request names a scene; it never carries MJCF or a file name, so it cannot make the server read
an arbitrary file or pull in an ``<include>``: names are single safe words (no separators, no
``..``), and the resolved file must lie inside the configured directory (symlinks included).
Inline scenes are not supported. Scene files themselves are trusted server configuration; their
own includes resolve relative to the scene directory as MuJoCo does.
"""

from __future__ import annotations

import os
import re
import threading

from pathmod.scene import Scene, SceneError  # noqa: F401

_EXTS = (".xml", ".cfg")  # tried in this order

_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_-]{0,63}$")


class UnknownScene(LookupError):
    pass


class SceneRegistry:
    """Thread-safe, caching lookup of scenes by name."""

    def __init__(self, scene_dir: str | None = None, cache: bool = True):
        self.scene_dir = os.path.realpath(scene_dir) if scene_dir else None
        self.cache = cache  # False: every get loads (a caller that bounds its own cache)
        if self.scene_dir and not os.path.isdir(self.scene_dir):
            raise SceneError(f"scene directory {scene_dir!r} does not exist")
        self._cache: dict[str, Scene] = {}
        self._lock = threading.Lock()

    def names(self) -> list[str]:
        from pathmod.scenes import builtin_names
        out = list(builtin_names())
        if self.scene_dir:
            for f in sorted(os.listdir(self.scene_dir)):
                stem, ext = os.path.splitext(f)
                if ext in _EXTS and _NAME.fullmatch(stem) and stem not in out and self._file(stem):
                    out.append(stem)
        return out

    def _file(self, name: str) -> str | None:
        if not self.scene_dir:
            return None
        for ext in _EXTS:
            f = os.path.realpath(os.path.join(self.scene_dir, name + ext))
            # after symlinks, the file must still be directly in the scene directory
            if os.path.dirname(f) == self.scene_dir and os.path.isfile(f) and f.endswith(ext):
                return f
        return None

    def get(self, name: str) -> Scene:
        """The scene called ``name`` (or a scene reference, ``NAME?agent=A,B&joints=...``:
        ``pathmod.scenes.scene_reference``; the options name bodies, joints and keyframes of the
        model, never a file); UnknownScene if there is none (or the name is unsafe); SceneError if
        its file does not load or an option does not fit it."""
        agents, options, base = None, {}, name
        if isinstance(name, str) and "?" in name:
            from pathmod.scenes import parse_reference
            base, agents, options = parse_reference(name)
        if not isinstance(base, str) or not _NAME.fullmatch(base):
            raise UnknownScene(f"invalid scene name {base!r}: scenes are named by one word of A-Z a-z 0-9 _ -")
        with self._lock:
            if name in self._cache:
                return self._cache[name]
        from pathmod.scenes import BUILTIN, load_scene
        if base in BUILTIN:
            scene = load_scene(base, agent=agents, **options)
        else:
            f = self._file(base)
            if f is None:
                raise UnknownScene(f"unknown scene {base!r} (this service has: {', '.join(self.names())})")
            scene = load_scene(f, agent=agents, **options)
        if self.cache:
            with self._lock:
                self._cache[name] = scene
        return scene
