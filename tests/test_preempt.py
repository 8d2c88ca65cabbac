"""Spare workers and pausing (services/preempt.py), over real zenoh sessions on loopback: one
identity's long request no longer makes another's wait for it (issue 23, defect 15)."""

import os
import signal
import threading

import numpy as np
import pytest
import zenoh

from conftest import free_port, run_cli
from _support import wait_until
from pathmod.scenes import load_scene
from services.client import request_from_settings
from services.net.keys import Keys
from services.net.protocol import ErrorReply, Limits, RepairReply, decode, encode
from services.net.zenoh_config import loopback_config
from services.repair_service import RepairService, RepairServiceSettings

PLUGINS = ("service_plugins",)


@pytest.fixture(scope="module")
def narrow():
    return load_scene("narrow")


def _get(session, key, payload, timeout=60.0):
    for r in session.get(key, payload=payload, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
        return decode(r.ok.payload.to_bytes(), Limits(max_bytes=1 << 24))
    return None


def _request(narrow, rid, method, seconds, budget):
    return encode(request_from_settings("narrow", narrow.original_path(),
                                        {"methods": [method], "params": {method: {"seconds": seconds}}},
                                        request_id=rid, time_budget=budget))


def _until(cond, what, timeout=30.0):
    assert wait_until(cond, timeout, 0.005), what


class _Two:
    """A one-worker service (``spare_workers`` spares) and a client session; ``send`` runs one
    identity's request in a thread, recording the order the answers came in."""

    def __init__(self, sid, **cfg):
        self.sid, self.cfg, self.order, self.results, self.threads = sid, cfg, [], {}, []

    def __enter__(self):
        port = free_port()
        self.ss = zenoh.open(loopback_config(port, listen=True))
        self.cs = zenoh.open(loopback_config(port))
        cfg = RepairServiceSettings(service_id=self.sid, workers=1, plugins=PLUGINS, log=lambda m: None, **self.cfg)
        self.svc = RepairService(cfg, self.ss).start()
        with __import__("services.client", fromlist=["RepairClient"]).RepairClient(self.cs) as c:
            _until(lambda: self.sid in c.services(refresh=True), "the service never appeared")
        return self

    def send(self, who, rid, payload):
        def go():
            self.results[rid] = _get(self.cs, Keys().repair_by(self.sid, who), payload)
            self.order.append(rid)
        t = threading.Thread(target=go, daemon=True)
        t.start()
        self.threads.append(t)

    def join(self):
        for t in self.threads:
            t.join(60)

    def __exit__(self, *exc):
        self.join()
        self.svc.close()
        self.cs.close()
        self.ss.close()


def test_a_long_request_is_paused_for_another_identitys_and_keeps_its_budget(narrow):
    """One worker. "hog" asks for 1.5 s of work (a strategy that fails if its deadline comes
    first) on a 4 s budget; "victim" then asks for a 3 s sleep. The victim's request runs on the
    spare while the hog's is paused, so it is answered first; the hog's still finishes its work:
    its 3 s paused are neither charged to its budget (it would run out: 1.5 + 3 > 4 - reserve)
    nor to the overrun kill (budget + 0.05 s grace), its reply says it was paused, and its path
    is the one the same request gives unpaused. Before, the victim waited for the hog."""
    with _Two("t-pause", timeout_grace=0.05, default_time_budget=5.0, max_time_budget=10.0,
              identity_budget=20.0) as t:
        # the worker loads the scene first (not counted against a budget: the pause must fall in the repair)
        assert isinstance(_get(t.cs, Keys().repair_by("t-pause", "hog"), _request(narrow, "w", "test-sleep", 0, 5)),
                          RepairReply)
        t.send("hog", "h0", _request(narrow, "h0", "test-work", 1.5, 4.0))
        _until(lambda: t.svc.busy_workers == 1, "the hog's request never ran")
        t.send("victim", "v0", _request(narrow, "v0", "test-sleep", 3.0, 5.0))
        t.join()
        again = _get(t.cs, Keys().repair_by("t-pause", "hog"), _request(narrow, "h1", "test-work", 1.5, 4.0))
        counts = getattr(t.svc, "_spares", None)
    hog, victim = t.results["h0"], t.results["v0"]
    assert t.order == ["v0", "h0"]
    assert isinstance(victim, RepairReply), victim
    assert isinstance(hog, RepairReply), hog  # not "timeout", not "out of budget"
    assert hog.timings.get("paused", 0) > 0 and "paused" not in victim.timings, hog.timings
    assert isinstance(again, RepairReply) and "paused" not in again.timings
    np.testing.assert_array_equal(hog.path.states, again.path.states)
    assert counts.preempted == 1 and counts.served == 1


def test_no_spares_no_pausing(narrow):
    """``spare_workers`` 0: the victim waits for the hog, as before."""
    with _Two("t-nospare", spare_workers=0) as t:
        t.send("hog", "h0", _request(narrow, "h0", "test-sleep", 1.0, 5.0))
        _until(lambda: t.svc.busy_workers == 1, "the hog's request never ran")
        t.send("victim", "v0", _request(narrow, "v0", "test-sleep", 0.1, 5.0))
        _until(lambda: t.svc._queue.qsize() == 1, "the victim's request never queued")
        t.join()
    assert t.order == ["h0", "v0"] and all(isinstance(r, RepairReply) for r in t.results.values())


def test_a_paused_worker_that_is_killed_answers_worker_crashed(narrow):
    """The hog's worker is SIGKILLed while paused: its request gets ``worker_crashed`` (not
    lost, not a hang), the victim's on the spare is answered, and the service serves again on a
    new worker."""
    with _Two("t-killpaused") as t:
        t.send("hog", "h0", _request(narrow, "h0", "test-sleep", 3.0, 5.0))
        _until(lambda: t.svc.busy_workers == 1, "the hog's request never ran")
        pid = t.svc._handles[0].proc.pid
        t.send("victim", "v0", _request(narrow, "v0", "test-sleep", 1.5, 5.0))
        _until(lambda: t.svc._handles[0].paused(), "the hog's request was never paused")
        os.kill(pid, signal.SIGKILL)
        t.join()
        after = _get(t.cs, Keys().repair_by("t-killpaused", "hog"), _request(narrow, "h1", "test-sleep", 0.05, 5.0))
        assert t.svc._handles[0].proc.pid != pid
    assert isinstance(t.results["h0"], ErrorReply) and t.results["h0"].code == "worker_crashed", t.results["h0"]
    assert isinstance(t.results["v0"], RepairReply), t.results["v0"]
    assert isinstance(after, RepairReply), after


def test_a_spare_that_crashes_answers_worker_crashed_and_the_paused_request_goes_on(narrow):
    """The victim's request kills the spare's process: it gets ``worker_crashed``, the hog's
    paused request is continued and answered, and a new spare serves the next victim."""
    with _Two("t-sparecrash") as t:
        # 3 s: the new spare loads the scene before it takes v1, and the hog runs on meanwhile
        t.send("hog", "h0", _request(narrow, "h0", "test-sleep", 3.0, 5.0))
        _until(lambda: t.svc.busy_workers == 1, "the hog's request never ran")
        t.send("victim", "v0", encode(request_from_settings("narrow", narrow.original_path(),
                                                            {"methods": ["test-crash"]}, request_id="v0")))
        _until(lambda: "v0" in t.results, "the victim was never answered")
        t.send("victim", "v1", _request(narrow, "v1", "test-sleep", 0.05, 5.0))
        t.join()
        served = t.svc._spares.served
    assert isinstance(t.results["v0"], ErrorReply) and t.results["v0"].code == "worker_crashed", t.results["v0"]
    assert isinstance(t.results["h0"], RepairReply) and t.results["h0"].timings.get("paused", 0) > 0, t.results["h0"]
    assert isinstance(t.results["v1"], RepairReply), t.results["v1"]
    assert t.order.index("v1") < t.order.index("h0") and served == 2, (t.order, served)


def test_serve_repair_refuses_negative_spares():
    p = run_cli("serve", "repair", "--spare-workers", "-1", timeout=60)
    assert p.returncode == 2 and "spare_workers >= 0" in p.stderr


def test_a_worker_left_paused_by_a_killed_service_does_not_linger(tmp_path):
    """A service process killed (SIGKILL) while its worker is stopped: the worker dies with the
    fork server (PR_SET_PDEATHSIG) instead of staying stopped, holding its memory, forever (a
    stopped process cannot see its pipe close)."""
    import subprocess
    import sys
    from conftest import ROOT, child_env
    script = ("import os, signal, sys, time\n"
              "from services.workers import WorkerHandle\n"
              "if __name__ == '__main__':\n"
              "    h = WorkerHandle(0); h.start(); h.wait_ready()\n"
              "    os.kill(h.proc.pid, signal.SIGSTOP)\n"
              "    print(h.proc.pid, flush=True)\n"
              "    time.sleep(600)\n")
    (tmp_path / "owner.py").write_text(script)
    p = subprocess.Popen([sys.executable, str(tmp_path / "owner.py")], cwd=ROOT, env=child_env(),
                         stdout=subprocess.PIPE, text=True)
    pid = None
    try:
        pid = int(p.stdout.readline())

        def state():
            try:
                with open(f"/proc/{pid}/stat") as f:
                    return f.read().rsplit(")", 1)[1].split()[0]
            except OSError:
                return "gone"
        _until(lambda: state() == "T", "the worker was never stopped")
        p.kill()
        p.wait(10)
        _until(lambda: state() in ("gone", "Z"), "the stopped worker outlived its service")
    finally:
        p.kill()
        p.stdout.close()
        if pid is not None:  # the old behaviour: do not leave it stopped for ever
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
