"""docker/, as far as it can be checked without a Docker engine: the compose file's pathmod
commands are valid and work together exactly as written, in secure mode (`secure init` writes
the configs into the shared volume, every other process a zenoh client of one router with its
generated config), run here as local processes with the router's host name mapped to loopback
and the volume to a directory; and the image copies every package the console script loads."""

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
from _support import stop_process, wait_until
from services.net.zenoh_config import make_config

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


VOLUME = "/home/pathmod/secure"


def test_compose_services_work_together_as_written_in_secure_mode(tmp_path):
    with open(COMPOSE) as f:
        services = yaml.safe_load(f)["services"]
    assert set(services) == {"secure-init", "router", "repair", "recorder", "operator"}
    port = free_port()
    here = f"tls/127.0.0.1:{port}"
    conf_dir = str(tmp_path / "secure")
    # the router's listen and the containers' connect endpoint both map to loopback here
    local = lambda cmd: [a.replace(VOLUME, conf_dir) if a.startswith(VOLUME) else  # noqa: E731
                         here if a in ("tls/0.0.0.0:7447", "tls/router:7447") else a for a in cmd]
    init = services["secure-init"]["command"]
    assert init[:3] == ["secure", "init", VOLUME] and "tls/router:7447" in init
    r = subprocess.run([sys.executable, "-m", "pathmod.cli", *local(init)], cwd=tmp_path, env=child_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    for name in ("router", "repair", "recorder", "operator"):
        cmd = services[name]["command"]
        # each service is started by its generated config alone (endpoint, credentials, mTLS in it)
        assert cmd[cmd.index("-c") + 1] == f"{VOLUME}/{name}.json5" and "-e" not in cmd and "-m" not in cmd
        assert f"secure:{VOLUME}:ro" in services[name]["volumes"]
        assert os.path.exists(os.path.join(conf_dir, f"{name}.json5"))
    assert services["router"]["depends_on"]["secure-init"]["condition"] == "service_completed_successfully"
    procs, logs = [], []
    try:
        # the compose file's dependency order, nothing waited for: as Docker starts them, the
        # router may not listen yet when the others connect (they must retry, not fail)
        for name in ("router", "repair", "recorder", "operator"):
            log = open(tmp_path / f"{name}.log", "w")
            logs.append(log)
            procs.append(_spawn(local(services[name]["command"]), tmp_path, log))
        # the recorder's default store, in its working directory as in the image
        found = wait_until(lambda: glob.glob(str(tmp_path / "recordings" / "*" / "repaired.npy")), 120, 0.2)
        assert found, "no repaired path stored; logs:\n" + "\n".join(
            f"--- {f.name}\n{_tail(f.name)}" for f in logs)
        d = os.path.dirname(found[0])
        with open(os.path.join(d, "summary.json")) as f:
            summary = json.load(f)
        assert summary["scene"] == "walls" and summary["lost"] == 0
        # the operator's identity names its devices and its episodes
        assert summary["device"].startswith("operator.") and summary["operator"] == "operator"
        scene = load_scene("walls")
        m = evaluate(Path(np.load(found[0]), scene.space), scene.checker())
        assert m.colliding_nodes == 0 and m.invalid_edges == 0
        # from the host: the generated viewer config works, a plain tcp session does not connect
        r = subprocess.run([sys.executable, "-m", "pathmod.cli", "remote", "list", "--json", "-c",
                            os.path.join(conf_dir, "viewer.json5")], env=child_env(), capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0 and len(json.loads(r.stdout)) == 1, r.stdout + r.stderr
        import zenoh
        with pytest.raises(zenoh.ZError):
            zenoh.open(make_config("client", connect=(f"tcp/127.0.0.1:{port}",), multicast=False)).close()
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
    entry_modules = {v.split(".")[0] for group in project["project"]["entry-points"].values() for v in group.values()}
    assert packages <= copied and entry_modules <= copied, (packages, entry_modules, copied)
    assert "pyproject.toml" in text and "README.md" in text  # the build needs both
