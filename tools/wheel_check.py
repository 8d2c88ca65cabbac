"""Install pathmod from a wheel into a fresh venv outside the checkout and run it from there.

``python tools/wheel_check.py [--deps-from SITE] [--extras bench] [BENCH ...]`` builds a wheel of
this checkout, makes a venv in a temporary folder, installs the wheel (with its dependencies from
the package index, or with ``--deps-from`` the dependencies already installed in another
environment's site-packages, without fetching anything), then, with the temporary folder as the
working directory and an empty compile cache:

- checks that every module it imports comes from the venv, not the checkout;
- checks that the wheel carries the four C libraries built at install time (the checker's loop
  ``_collide.c``, the distance loop ``_distance.c``, the feedback step ``_feedback.c``, the
  retiming passes ``_topp.c``) and that each C path loads its library from the venv with no
  compiler (``CC=false``) and leaves the compile cache empty;
- runs ``pathmod bench NAME --quick`` for each BENCH named (``all``: every registered one).

Prints one line per check and exits 1 if any failed. tests/test_wheel.py runs it for one benchmark.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: run inside the venv: where the packages come from, and whether each C path loads
_PROBE = r"""
import json, os, sys
import pathmod, recorder, services, benchmarks
from pathmod.validity import cloop
from pathmod.validity.distance import _load as distance_load
from pathmod.feedback import _load as feedback_load
out = {"files": {m.__name__: m.__file__ for m in (pathmod, recorder, services, benchmarks)}}
lib = cloop.load()
out["collide"] = None if lib is not None else (cloop.load.error or "not loaded")
for name, fn in (("distance", distance_load), ("feedback", feedback_load)):
    try:
        fn()
        out[name] = None
    except OSError as e:
        out[name] = str(e)
from pathmod import topp
out["topp"] = None if topp.available() else (topp.error or "not loaded")
from pathmod.validity import cbuild
out["libs"] = {stem: cbuild.prebuilt(src, stem) for stem, src in cbuild.SOURCES.items()}
cache = os.environ["PATHMOD_CACHE"]
out["cache"] = sorted(os.listdir(cache)) if os.path.isdir(cache) else []
print(json.dumps(out))
"""


def run(cmd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, **kw)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python tools/wheel_check.py", description=__doc__.split("\n")[0])
    ap.add_argument("benchmarks", nargs="*", help="benchmarks to run with --quick (all: every registered one)")
    ap.add_argument("--deps-from", metavar="SITE", help="use the dependencies installed in this site-packages")
    ap.add_argument("--extras", default="", help="extras to install with the wheel (e.g. bench)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder (its path is printed)")
    args = ap.parse_args(argv)
    tmp = tempfile.mkdtemp(prefix="pathmod-wheel-")
    failed = []

    def report(ok: bool, what: str, detail: str = "") -> None:
        print(f"{'ok  ' if ok else 'FAIL'} {what}" + (f": {detail}" if detail else ""), flush=True)
        if not ok:
            failed.append(what)

    try:
        dist = os.path.join(tmp, "dist")
        r = run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", dist, ROOT])
        if r.returncode != 0:  # this environment cannot build it (no setuptools): pip fetches the backend
            r = run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", dist, ROOT])
        if r.returncode != 0:
            report(False, "build the wheel", r.stderr.strip()[-600:])
            return 1
        (whl,) = [os.path.join(dist, f) for f in os.listdir(dist) if f.endswith(".whl")]
        report(True, "build the wheel", os.path.basename(whl))
        import zipfile
        libs = sorted(n for n in zipfile.ZipFile(whl).namelist() if n.endswith(".so"))
        report(len(libs) == 4, "the wheel carries the 4 C libraries", ", ".join(libs) or "none")
        venv = os.path.join(tmp, "venv")
        r = run([sys.executable, "-m", "venv", venv])
        if r.returncode != 0:
            report(False, "make the venv", r.stderr.strip()[-600:])
            return 1
        py = os.path.join(venv, "bin", "python")
        target = whl + (f"[{args.extras}]" if args.extras else "")
        if args.deps_from:
            site = run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip()
            with open(os.path.join(site, "_pathmod_deps.pth"), "w") as f:
                f.write(os.path.abspath(args.deps_from) + "\n")  # a path line: its own .pth files are not run
            cmd = [py, "-m", "pip", "install", "-q", "--no-deps", target]
        else:
            cmd = [py, "-m", "pip", "install", "-q", "-c", os.path.join(ROOT, "constraints.txt"), target]
        t0 = time.monotonic()
        r = run(cmd, cwd=tmp)
        report(r.returncode == 0, "install the wheel", r.stderr.strip()[-600:] if r.returncode else f"{time.monotonic() - t0:.0f} s")
        if r.returncode != 0:
            return 1
        # the venv alone: no PYTHONPATH, the checkout nowhere on the path, an empty compile cache
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PATHMOD_NO_CLOOP", "VIRTUAL_ENV")}
        # CC=false: a C path that would compile at first use fails instead
        env.update(PATHMOD_CACHE=os.path.join(tmp, "cache"), PATH=os.path.join(venv, "bin") + os.pathsep + env.get("PATH", ""),
                   CC="false")
        env.pop("PATHMOD_NO_PREBUILT", None)
        r = run([py, "-c", _PROBE], cwd=tmp, env=env)
        if r.returncode != 0:
            report(False, "import from the venv", r.stderr.strip()[-600:])
            return 1
        import json
        probe = json.loads(r.stdout.strip().splitlines()[-1])
        outside = {m: f for m, f in probe["files"].items() if not f.startswith(venv)}
        report(not outside, "every package imports from the venv", ", ".join(f"{m} from {f}" for m, f in outside.items()))
        for name, src in (("collide", "_collide.c"), ("distance", "_distance.c"), ("feedback", "_feedback.c"),
                          ("topp", "_topp.c")):
            lib = probe["libs"][f"pathmod_{name}"]
            ok = probe[name] is None and lib is not None and lib.startswith(venv)
            report(ok, f"the C path {src} loads its library built at install", probe[name] or str(lib))
        compiled = [f for f in probe["cache"] if f.endswith(".so")]
        report(not compiled, "nothing compiled at first use", ", ".join(compiled))
        names = args.benchmarks
        if names == ["all"]:
            r = run([py, "-c", "from importlib.metadata import entry_points; "
                     "print(' '.join(sorted(e.name for e in entry_points(group='pathmod.benchmarks'))))"], cwd=tmp, env=env)
            names = r.stdout.split()
        for name in names:
            t0 = time.monotonic()
            out = os.path.join(tmp, f"bench-{name}.json")
            r = run([os.path.join(venv, "bin", "pathmod"), "bench", name, "--quick", "--json", out], cwd=tmp, env=env)
            tail = (r.stdout + r.stderr).strip().splitlines()[-1:] or [""]
            report(r.returncode == 0 and os.path.isfile(out), f"pathmod bench {name} --quick",
                   f"{time.monotonic() - t0:.0f} s, exit {r.returncode}, wrote {os.path.isfile(out)}: {tail[0][:200]}")
            if r.returncode != 0:
                with open(os.path.join(tmp, f"bench-{name}.log"), "w") as f:
                    f.write(r.stdout + r.stderr)
    finally:
        if args.keep or failed:
            print(f"kept {tmp}")
        else:
            import shutil
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"{'FAILED: ' + ', '.join(failed) if failed else 'all passed'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
