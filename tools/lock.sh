#!/usr/bin/env bash
# Regenerate constraints.txt: every package (with every extra) at the versions CI tests, for
# CPython 3.11 on x86_64 Linux. Run after adopting a new release on purpose (tools/check_latest.sh
# shows what would change), then run the suite with the new file before committing it.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install -q "uv>=0.5"
python -m uv pip compile pyproject.toml --all-extras --python-version 3.11 \
    --python-platform x86_64-unknown-linux-gnu --no-header --upgrade -o constraints.txt "$@"
echo "constraints.txt: $(grep -c '==' constraints.txt) pinned packages"
