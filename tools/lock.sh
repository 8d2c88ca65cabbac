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
# the install-time build of the C loops compiles against this MuJoCo (pyproject.toml's
# build-system requires): pip gives that build environment no constraints, so the pin is copied
v=$(sed -n 's/^mujoco-core==//p' constraints.txt)
sed -i "s/\"mujoco-core==[^\"]*\"/\"mujoco-core==$v\"/" pyproject.toml
echo "pyproject.toml: the C loops build against mujoco-core==$v"
