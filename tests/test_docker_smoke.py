"""docker/smoke.sh, for real: the image built with podman (or docker) on a local base image, the
compose stack up in secure mode, one scripted episode recorded, its repaired path checked valid
inside the recorder's container (docker/README.md has a run's output).

It costs minutes on a machine that has no base image yet (debootstrap, the dependencies' layer)
and about a minute with both cached, so it runs where an engine exists and either the base image
is already there or PATHMOD_DOCKER_SMOKE=1 asks for everything; PATHMOD_DOCKER_SMOKE=0 skips it.
Everywhere else it skips, saying why."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

from conftest import ROOT

SMOKE = os.path.join(ROOT, "docker", "smoke.sh")
BASE = "localhost/pathmod-base-bookworm:latest"


def _engine() -> str | None:
    if shutil.which("podman") and shutil.which("podman-compose"):
        return "podman"
    if shutil.which("docker") and subprocess.run(["docker", "info"], capture_output=True).returncode == 0:
        return "docker"
    return None


@pytest.mark.timeout(1500)
def test_smoke_builds_and_runs_the_compose_stack():
    want = os.environ.get("PATHMOD_DOCKER_SMOKE", "")
    if want == "0":
        pytest.skip("PATHMOD_DOCKER_SMOKE=0")
    engine = _engine()
    if engine is None:
        pytest.skip("no container engine: podman (with podman-compose) not installed and no Docker engine answering")
    has_base = subprocess.run([engine, "image", "inspect", BASE], capture_output=True).returncode == 0
    if not has_base and want != "1" and not os.environ.get("BASE"):
        pytest.skip(f"no base image {BASE} yet (docker/smoke.sh makes it with debootstrap, ~2 min): "
                    "run docker/smoke.sh once, or set PATHMOD_DOCKER_SMOKE=1")
    r = subprocess.run([SMOKE], capture_output=True, text=True, timeout=1400, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    out = r.stdout
    # the image has a compiler: the fast paths, built by pip at install, not the fallbacks
    assert "C loops: built at install, loaded" in out
    assert "operator exited with 0" in out and '"status": "complete"' in out and '"lost": 0' in out
    # the repaired path, re-checked in the container with pathmod's own checker
    assert "colliding_nodes 0, invalid_edges 0, components 1" in out
    assert out.rstrip().endswith("PASSED: the stack ran in secure mode and the repaired path came back valid")


def test_smoke_says_why_it_cannot_run_without_an_engine(tmp_path):
    # no podman, no docker on PATH: exit 77 (skipped) with the reason, before building anything
    env = {"PATH": str(tmp_path), "HOME": str(tmp_path)}
    for tool in ("bash", "dirname", "date", "mktemp", "cat", "head", "awk", "grep", "sed"):
        p = shutil.which(tool)
        if p:
            os.symlink(p, tmp_path / tool)
    r = subprocess.run(["bash", SMOKE], capture_output=True, text=True, timeout=60, env=env, cwd=ROOT)
    assert r.returncode == 77, r.stdout + r.stderr
    assert "SKIP: no container engine" in r.stdout
