"""Shared test helpers: scenes, and free loopback ports for zenoh sessions."""

from __future__ import annotations

import os
import sys

import pytest

from _support import child_env, free_port  # noqa: F401  (tests import them from here too)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# shared/ sits beside the clone (CI, /work/main); git worktrees sit one level deeper (/work/wt/NAME)
SHARED = next((d for d in (os.path.join(os.path.dirname(ROOT), "shared"),
                           os.path.join(os.path.dirname(os.path.dirname(ROOT)), "shared")) if os.path.isdir(d)),
              os.path.join(os.path.dirname(ROOT), "shared"))


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture(scope="session")
def shared_dir() -> str:
    if not os.path.isdir(SHARED):
        pytest.skip("../shared is not beside the checkout")
    return SHARED


def run_cli(*args, timeout=300, env=None):
    """Run ``python -m pathmod.cli ARGS`` in a subprocess; returns CompletedProcess."""
    import subprocess
    return subprocess.run([sys.executable, "-m", "pathmod.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=child_env(**(env or {})), cwd=ROOT)
