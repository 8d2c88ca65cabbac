#!/usr/bin/env bash
# Time the README's first command on a fresh clone, as a new user runs it:
#   python3 -m venv .venv && . .venv/bin/activate && pip install -c constraints.txt -e ".[plot]" && pathmod demo
# then `pathmod scenes` (must exit 0 after that install). Writes JSON (default
# benchmarks/results/first-command.json): the install's and the demo's seconds, the load, and
# the demo's own demo.json; README.md quotes these figures (tests/test_readme_timings.py checks
# that it does).
#   tools/time_first_command.sh [OUT.json] [REPO]      # REPO: what to clone (default: this checkout)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-benchmarks/results/first-command.json}
REPO=${2:-$(pwd)}
WORK=$(mktemp -d /tmp/pathmod-first.XXXXXX)
trap 'rm -rf "$WORK"' EXIT
git clone -q "$REPO" "$WORK/pathmod"
cd "$WORK/pathmod"
COMMIT=$(git rev-parse --short HEAD)
LOAD0=$(cut -d' ' -f1 /proc/loadavg)
t0=$(date +%s.%N)
python3 -m venv .venv && . .venv/bin/activate && pip install -q -c constraints.txt -e ".[plot]"
t1=$(date +%s.%N)
pathmod demo --out demo-out
t2=$(date +%s.%N)
SCENES_RC=0
pathmod scenes >scenes.txt || SCENES_RC=$?
LOAD1=$(cut -d' ' -f1 /proc/loadavg)
cd - >/dev/null
python3 - "$OUT" "$WORK/pathmod/demo-out/demo.json" "$t0" "$t1" "$t2" "$LOAD0" "$LOAD1" "$COMMIT" "$SCENES_RC" <<'EOF'
import json, sys, time
out, demo, t0, t1, t2, l0, l1, commit, rc = sys.argv[1:]
t0, t1, t2 = float(t0), float(t1), float(t2)
rec = {"date": time.strftime("%Y-%m-%d", time.gmtime()), "commit": commit,
       "command": 'python3 -m venv .venv && . .venv/bin/activate && pip install -c constraints.txt -e ".[plot]" '
                  '&& pathmod demo',
       "install_seconds": round(t1 - t0, 1), "demo_seconds": round(t2 - t1, 1), "total_seconds": round(t2 - t0, 1),
       "load_start": float(l0), "load_end": float(l1), "scenes_exit": int(rc), "demo": json.load(open(demo))}
json.dump(rec, open(out, "w"), indent=1)
print(f"first command: install {rec['install_seconds']} s, demo {rec['demo_seconds']} s, total "
      f"{rec['total_seconds']} s (load {l0} -> {l1}); pathmod scenes exit {rc}; wrote {out}")
EOF
