"""docker/, as far as it can be checked without a Docker engine: the compose file's pathmod
commands are valid and work together exactly as written (every process a zenoh client of one
router, explicit tcp endpoint, no multicast), run here as local processes with the router's
host name mapped to loopback; and the image copies every package the console script loads."""

from __future__ import annotations

import glob
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, child_env, free_port
from pathmod.metrics import evaluate
from pathmod.path import Path
from pathmod.scenes import load_scene
from services.procs import stop_process, wait_until

yaml = pytest.importorskip("yaml")
COMPOSE = os.path.join(ROOT, "docker", "compose.yaml")
DOCKERFILE = os.path.join(ROOT, "docker", "Dockerfile")


def _spawn(args, cwd, log):
    env = child_env()
    return subprocess.Popen([sys.executable, "-m", "pathmod.cli", *args], cwd=cwd, env=env,
                            stdout=log, stderr=subprocess.STDOUT)


def _tail(fn: str, n: int = 2000) -> str:
    with open(fn) as f:
        return f.read()[-n:]


def test_compose_services_work_together_as_written(tmp_path):
    with open(COMPOSE) as f:
        services = yaml.safe_load(f)["services"]
    assert set(services) == {"router", "repair", "recorder", "operator"}
    port = free_port()
    here = f"tcp/127.0.0.1:{port}"
    # zenohd's flags in the router's command are ones `pathmod router` shares: run it as the stand-in
    router = [here if re.fullmatch(r"tcp/0\.0\.0\.0:7447", a) else a for a in services["router"]["command"]]
    assert here in router and "--no-multicast-scouting" in router
    procs, logs = [], []
    try:
        # the compose file's dependency order, nothing waited for: as Docker starts them, the
        # router may not listen yet when the others connect (they must retry, not fail)
        for name in ("router", "repair", "recorder", "operator"):
            cmd = router if name == "router" else services[name]["command"]
            if name != "router":
                assert "tcp/router:7447" in cmd and "--no-multicast-scouting" in cmd and cmd[cmd.index("-m") + 1] == "client"
                cmd = [here if a == "tcp/router:7447" else a for a in cmd]
            log = open(tmp_path / f"{name}.log", "w")
            logs.append(log)
            procs.append(_spawn(["router", *cmd] if name == "router" else cmd, tmp_path, log))
        # the recorder's default store, in its working directory as in the image
        found = wait_until(lambda: glob.glob(str(tmp_path / "recordings" / "*" / "repaired.npy")), 120, 0.2)
        assert found, "no repaired path stored; logs:\n" + "\n".join(
            f"--- {f.name}\n{_tail(f.name)}" for f in logs)
        d = os.path.dirname(found[0])
        with open(os.path.join(d, "summary.json")) as f:
            summary = json.load(f)
        assert summary["scene"] == "walls" and summary["lost"] == 0
        scene = load_scene("walls")
        m = evaluate(Path(np.load(found[0]), scene.space), scene.checker())
        assert m.colliding_nodes == 0 and m.invalid_edges == 0
    finally:
        for p in reversed(procs):
            stop_process(p, 20)
        for f in logs:
            f.close()
    assert all(p.returncode in (0, -2, 130) for p in procs[1:]), [p.returncode for p in procs]


def test_the_image_copies_every_package_the_command_loads():
    with open(DOCKERFILE) as f:
        text = f.read()
    copied = set(re.findall(r"^COPY (\w+) \./\1$", text, flags=re.M))
    import tomllib
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)
    packages = {p.rstrip("*") for p in project["tool"]["setuptools"]["packages"]["find"]["include"]}
    entry_modules = {v.split(".")[0] for v in project["project"]["entry-points"]["pathmod.commands"].values()}
    assert packages <= copied and entry_modules <= copied, (packages, entry_modules, copied)
    assert "pyproject.toml" in text and "README.md" in text  # the build needs both
