#!/usr/bin/env bash
# Try the newest releases of every dependency in a throw-away venv: print how they differ from
# constraints.txt (what CI tests), then run the test suite against them. A new MuJoCo, zenoh or
# FCL is adopted on purpose: if this passes, widen the bound in pyproject.toml and run
# tools/lock.sh; if it fails, the bound stays and the reason goes beside it in pyproject.toml.
#   tools/check_latest.sh                 # everything newest
#   tools/check_latest.sh mujoco==4.3.0   # one package at a version, the rest as locked
#   KEEP=1 tools/check_latest.sh          # keep the venv (.venv-latest) for a closer look
set -uo pipefail
cd "$(dirname "$0")/.."
VENV=.venv-latest
rm -rf "$VENV"
python3 -m venv "$VENV"
. "$VENV/bin/activate"
python -m pip install -q --upgrade pip
if [ $# -gt 0 ]; then
    # the named packages as given, everything else as locked
    grep -v -i -E "^($(printf '%s\n' "$@" | sed 's/[=<>!~].*//' | paste -sd'|'))==" constraints.txt > "$VENV/c.txt"
    python -m pip install -q -c "$VENV/c.txt" -e ".[test]" "$@" || exit 2
else
    # newest releases, ignoring the upper bounds in pyproject.toml
    python -m pip install -q -e ".[test]" --no-deps || exit 2
    python - <<'PY' > "$VENV/req.txt"
import re, tomllib
p = tomllib.load(open("pyproject.toml", "rb"))["project"]
for d in p["dependencies"] + p["optional-dependencies"]["test"]:
    print(re.split(r"[<>=!~;\[ ]", d, maxsplit=1)[0])
PY
    python -m pip install -q --upgrade -r "$VENV/req.txt" || exit 2
fi
echo "== drift from constraints.txt (locked -> installed)"
python - <<'PY'
import importlib.metadata as md, re
locked = {}
for line in open("constraints.txt"):
    m = re.match(r"([A-Za-z0-9_.-]+)==(\S+)", line)
    if m:
        locked[re.sub(r"[-_.]+", "-", m[1]).lower()] = m[2]
now = {re.sub(r"[-_.]+", "-", d.metadata["Name"]).lower(): d.version for d in md.distributions()}
drift = [(k, v, now[k]) for k, v in sorted(locked.items()) if k in now and now[k] != v]
for k, a, b in drift:
    print(f"  {k:28s} {a:>12s} -> {b}")
print(f"  {len(drift)} package(s) differ" if drift else "  none")
PY
echo "== test suite on these versions"
python -m pytest -q -p no:cacheprovider -x
rc=$?
[ -n "${KEEP:-}" ] || { deactivate; rm -rf "$VENV"; }
exit $rc
