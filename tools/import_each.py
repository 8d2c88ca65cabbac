"""Import every module of pathmod, recorder, services and benchmarks alone, first, in a fresh interpreter.

``python tools/import_each.py`` prints one line per module that fails and exits 1 if any did.
A module that only imports after some other module of ours was imported (an import circle, a
missing registration) fails here. Each module gets its own process, forked from this one
before any module of ours is imported; the third-party libraries (numpy, MuJoCo, zenoh, ...) are
imported here first, so each fork costs only our own imports (their order is not ours to test).
``--spawn`` starts a new interpreter per module instead (exact, about 1 s a module).
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import traceback

PACKAGES = ("pathmod", "recorder", "services", "benchmarks")
THIRD_PARTY = ("numpy", "mujoco", "msgpack", "fcl", "zenoh")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def modules() -> list[str]:
    """Every module of the packages, found on disk (nothing of ours is imported to list them)."""
    out = []
    for pkg in PACKAGES:
        for d, subdirs, files in os.walk(os.path.join(ROOT, pkg)):
            if "__init__.py" not in files:
                subdirs[:] = []
                continue
            subdirs[:] = [s for s in subdirs if not s.startswith((".", "_"))]
            parts = os.path.relpath(d, ROOT).split(os.sep)
            out.extend(".".join(parts + ([] if f == "__init__.py" else [f[:-3]]))
                       for f in files if f.endswith(".py") and f != "__main__.py")
    return sorted(out)


def _ours_loaded() -> list[str]:
    return [m for m in sys.modules if m.split(".")[0] in PACKAGES]


def import_in_fork(name: str) -> str | None:
    """None if ``name`` imports in a forked child with none of our modules loaded; else why not."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        os.close(r)
        code, msg = 0, b""
        try:
            importlib.import_module(name)
        except BaseException:
            code, msg = 1, traceback.format_exc().encode()
        os.write(w, msg[-4000:])
        os._exit(code)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        msg = f.read().decode(errors="replace")
    _, status = os.waitpid(pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        return msg.strip().splitlines()[-1] if msg.strip() else f"exit status {status}"
    return None


def import_in_new_interpreter(name: str) -> str | None:
    r = subprocess.run([sys.executable, "-c", f"import {name}"], capture_output=True, text=True, cwd=ROOT)
    return None if r.returncode == 0 else (r.stderr.strip().splitlines() or ["failed"])[-1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python tools/import_each.py")
    ap.add_argument("--spawn", action="store_true", help="a new interpreter per module (slow, exact)")
    args = ap.parse_args(argv)
    sys.path.insert(0, ROOT)
    names = modules()
    if not args.spawn:
        for lib in THIRD_PARTY:
            importlib.import_module(lib)
        assert not _ours_loaded(), _ours_loaded()
    run = import_in_new_interpreter if args.spawn else import_in_fork
    failed = 0
    for name in names:
        why = run(name)
        if why:
            failed += 1
            print(f"{name}: {why}")
    print(f"{len(names) - failed} of {len(names)} modules import alone")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
