"""``pathmod secure``: the generated files, and the secure network they make, tried for real.

(Over 400 lines: every role and attack runs on one generated TLS network, a module fixture.)

A real router (the generated router.json5: TLS with mutual authentication, usrpwd, default-deny
ACL) on a free loopback port, and real sessions from the generated configs: the repair service,
the recorder, operators alice and bob and a viewer. Sessions without the right credentials
cannot connect; each role outside its rights is refused; inside them everything works. To show
that a forged message was dropped rather than slow, the forger then sends a message it may send
over the same link to the same receiver (a *sentinel*): links deliver in order, so once the
sentinel is in, the forged message would have been too.
"""

from __future__ import annotations

import base64
import json
import os
import re
import stat
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from conftest import free_port, run_cli
from pathmod.scenes import load_scene
from services.net import capture as messages
from recorder.client import ControlError, control, status, wait_for_recorder
from recorder.devices import make_device
from recorder.service import Recorder, RecorderSettings
from recorder.teleop import teleop
from _lossy import lossy
from services.client import IdentityError, RepairClient, RequestTimeout, request_from_settings
from services.net.keys import Keys
from services.pki import cert_common_name, issue, make_ca
from _support import wait_for, wait_until  # noqa: F401
from services.net.protocol import PathMessage, decode, encode
from services.repair_service import RepairService, RepairServiceSettings
from services.secure import SecureSettings, init
from services.net.zenoh_config import config_identity, make_config

pytest.importorskip("cryptography")
K = Keys()



def load(fn) -> dict:
    with open(fn) as f:
        return json.load(f)  # the generated JSON5 is plain JSON


def open_as(conf: dict):
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


# --- the files -------------------------------------------------------------------------------
def test_init_writes_private_files_and_one_config_per_identity(tmp_path):
    d = tmp_path / "sec"
    files = init(SecureSettings(str(d), operators=("alice", "bob"), viewers=("viewer", "auditor")))
    assert set(files) == {"router", "repair", "recorder", "alice", "bob", "viewer", "auditor"}
    secret = [*files.values(), d / "ca.key", d / "usrpwd.txt", *(d / "pki").glob("*.key")]
    for fn in secret:
        assert stat.S_IMODE(os.stat(fn).st_mode) == 0o600, fn
    assert stat.S_IMODE(os.stat(d).st_mode) == 0o700
    router = load(files["router"])
    acl = router["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == set(files) - {"router"}
    # each subject: the identity's user name and its current certificate's name, NAME#SERIAL
    cns = {n: cert_common_name((d / "pki" / f"{n}.pem").read_bytes()) for n in files}
    assert all(s["usernames"] == [s["id"]] and s["cert_common_names"] == [cns[s["id"]]] for s in acl["subjects"])
    assert all(re.fullmatch(rf"{n}#[0-9a-f]{{20}}", cn) for n, cn in cns.items()) and len(set(cns.values())) == 7
    assert router["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    for name in set(files) - {"router"}:
        c = load(files[name])
        assert c["mode"] == "client" and c["connect"]["endpoints"] == ["tls/127.0.0.1:7447"]
        assert c["transport"]["auth"]["usrpwd"]["user"] == name and c["transport"]["link"]["tls"]["enable_mtls"]
        assert c["scouting"]["multicast"]["enabled"] is False
        conf = make_config(config_file=files[name])  # zenoh takes it as it is
        assert config_identity(conf)[1] == name
    # the router's dictionary is found next to its config whatever the working directory
    rconf = make_config(config_file=files["router"])
    assert json.loads(rconf.get_json("transport/auth/usrpwd/dictionary_file")) == str(d / "usrpwd.txt")
    # the certificate's common name is the identity and the certificate's serial number
    from cryptography import x509
    cert = x509.load_pem_x509_certificate(
        base64.b64decode(load(files["alice"])["transport"]["link"]["tls"]["connect_certificate_base64"]))
    assert cert.subject.rfc4514_string() == f"CN=alice#{cert.serial_number:x}"


def test_init_again_keeps_credentials_rotates_what_is_asked_and_drops_removed_operators(tmp_path):
    d = str(tmp_path / "sec")
    s = dict(operators=("alice", "bob"))
    first = {n: load(f) for n, f in init(SecureSettings(d, **s)).items()}
    again = {n: load(f) for n, f in init(SecureSettings(d, **s)).items()}
    assert again == first
    rotated = {n: load(f) for n, f in init(SecureSettings(d, rotate=("bob",), **s)).items()}
    changed = {n for n in first if rotated[n] != first[n]}
    # the router config embeds no client credentials, only the ACL's common names: bob's is new
    assert changed == {"bob", "router"}
    subjects = lambda conf: {x["id"]: x["cert_common_names"] for x in conf["access_control"]["subjects"]}  # noqa: E731
    before, after = subjects(first["router"]), subjects(rotated["router"])
    assert {n for n in before if before[n] != after[n]} == {"bob"}
    first["router"]["access_control"], rotated["router"]["access_control"] = before, before
    assert rotated["router"] == first["router"]
    pw = lambda c: c["transport"]["auth"]["usrpwd"]["password"]  # noqa: E731
    assert pw(rotated["bob"]) != pw(first["bob"])
    init(SecureSettings(d, operators=("alice", "carol")))
    assert not os.path.exists(os.path.join(d, "bob.json5")) and os.path.exists(os.path.join(d, "carol.json5"))
    with open(os.path.join(d, "usrpwd.txt")) as f:
        users = {line.split(":")[0] for line in f}
    assert users == {"repair", "recorder", "alice", "carol", "viewer"}
    with pytest.raises(ValueError, match="reserved"):
        SecureSettings(d, operators=("router",)).roles()
    with pytest.raises(ValueError, match="letters"):
        SecureSettings(d, operators=("a.b",)).roles()  # '.' separates an operator from its devices
    with pytest.raises(ValueError, match="tls/HOST:PORT"):
        SecureSettings(d, listen="tcp/127.0.0.1:7447").roles()


# --- the network ------------------------------------------------------------------------------
class Net:
    pass


@pytest.fixture(scope="module")
def sec(tmp_path_factory):
    d = tmp_path_factory.mktemp("secure")
    port = free_port()
    files = init(SecureSettings(str(d / "conf"), listen=f"tls/127.0.0.1:{port}", operators=("alice", "bob")))
    n = Net()
    n.files, n.port, n.store = files, port, str(d / "store")
    n.conf = {name: load(f) for name, f in files.items()}
    with zenoh.open(make_config(config_file=files["router"])) as router:
        sessions = {name: zenoh.open(make_config(config_file=files[name]))
                    for name in ("repair", "recorder", "alice", "bob", "viewer")}
        try:
            n.router, n.s = router, sessions
            n.svc = RepairService(RepairServiceSettings(service_id="real", workers=1, log=lambda m: None),
                                  sessions["repair"]).start()
            n.rec = Recorder(sessions["recorder"], RecorderSettings(n.store, recovery_delay=0.01)).start()
            assert wait_for_recorder(sessions["alice"], timeout=20)
            with RepairClient(sessions["alice"], discovery_timeout=0.5, config=files["alice"]) as c:
                wait_for(lambda: c.services(refresh=True) == ["real"], 20)
            yield n
        finally:
            for name in ("rec", "svc"):
                if hasattr(n, name):
                    getattr(n, name).close()
            for s in sessions.values():
                s.close()


def with_auth(conf: dict, user=None, password=None) -> dict:
    c = json.loads(json.dumps(conf))
    if user is None:
        c["transport"].pop("auth")
    else:
        c["transport"]["auth"]["usrpwd"] = {"user": user, "password": password}
    return c


def test_without_the_right_credentials_nobody_connects(sec):
    alice = sec.conf["alice"]
    pw = lambda n: sec.conf[n]["transport"]["auth"]["usrpwd"]["password"]  # noqa: E731
    other_ca = make_ca("another CA")
    stranger = issue(other_ca, "alice")
    forged = json.loads(json.dumps(alice))
    tls = forged["transport"]["link"]["tls"]
    tls["connect_certificate_base64"] = base64.b64encode(stranger.cert_pem).decode()
    tls["connect_private_key_base64"] = base64.b64encode(stranger.key_pem).decode()
    no_cert = json.loads(json.dumps(alice))
    for k in ("connect_certificate_base64", "connect_private_key_base64"):
        no_cert["transport"]["link"]["tls"].pop(k)
    plain = {"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{sec.port}"]},
             "scouting": {"multicast": {"enabled": False}}}
    cases = {"no password": with_auth(alice), "wrong password": with_auth(alice, "alice", "guess"),
             "another's password": with_auth(alice, "alice", pw("bob")),
             "a certificate from another CA": forged, "no client certificate": no_cert, "plain tcp": plain}
    for what, conf in cases.items():
        with pytest.raises(zenoh.ZError):
            open_as(conf).close()
            pytest.fail(f"{what}: connected")
    # a user's password with another identity's certificate connects (both are valid) but matches
    # no ACL subject (the common name and the user must both match): it can do nothing
    seen = []
    sub = sec.s["viewer"].declare_subscriber("pathmod/**", lambda s: seen.append(str(s.key_expr)))
    try:
        with open_as(with_auth(alice, "bob", pw("bob"))) as mixed:
            mixed.put(K.teleop("bob.mixed", "state"), b"x")
            mixed.put(K.teleop("alice.mixed", "state"), b"x")
            assert list(mixed.get(K.recorder("main", "status"), timeout=1.0)) == []
        sec.s["bob"].put(K.teleop("bob.sentinel1", "state"), b"x")  # sentinel
        wait_for(lambda: "pathmod/teleop/bob.sentinel1/state" in seen)
        assert not [k for k in seen if "mixed" in k]
    finally:
        sub.undeclare()


def _forged_sample(device, seq, run, scene):
    return messages.encode_sample(device, seq, time.monotonic_ns(), time.time_ns(), np.array(scene.start), 0, [], run)


def test_secure_run_records_and_repairs_while_bob_and_the_viewer_attack(sec):
    """Alice records an episode; it is repaired by the real service and stored. Ten of her
    samples never go on the wire: the recorder fetches them from her device's history (its query
    and her reply pass the ACL). Meanwhile bob forges samples (a newer run, sequence numbers
    ahead: attacks 3 and 4), info and control on alice's device, the viewer tries to stop it and
    floods the recorder with device ids (attack 6): the recorder receives none of it. Bob's
    subscriber on everything (attack 2) gets nothing, while the viewer's, beside it, reads all."""
    scene = load_scene("walls")
    dev = "alice.scripted-1"
    got = []  # what reaches the recorder's session from alice's device keys
    tap = sec.s["recorder"].declare_subscriber(K.teleop_all("state"),
                                               lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    started = threading.Event()
    refused = {}
    seen = {"bob": [], "viewer": []}
    def hear(who):
        def on(smp):
            if str(smp.key_expr) == K.teleop(dev, "state"):
                seen[who].append(msgpack.unpackb(smp.payload.to_bytes()))
        return on
    subs = [sec.s[who].declare_subscriber("pathmod/**", hear(who)) for who in seen]

    def attack():
        started.wait(10)
        bob, viewer = sec.s["bob"], sec.s["viewer"]
        run = int(time.time_ns())
        for i in range(20):  # a newer run would end the episode; seqs ahead would replace real samples
            bob.put(K.teleop(dev, "state"), _forged_sample(dev, 5000 + i, run + 10 ** 12, scene))
        bob.put(K.teleop(dev, "info"), messages.pack({"type": "info", "device": dev, "run": run}))
        for who, s in (("bob", bob), ("viewer", viewer)):
            try:
                control(s, "stop", device=dev, timeout=1.0)
            except ControlError as e:
                refused[who] = str(e)
        bob.put(K.teleop("bob.sentinel2", "state"), b"sentinel")
        for i in range(50):
            viewer.put(K.teleop(f"viewer.flood{i}", "state"), _forged_sample(f"viewer.flood{i}", 0, run, scene))
        status(viewer)  # the viewer's sentinel: answered over the same links, so the flood would be in

    t = threading.Thread(target=attack)
    t.start()
    try:
        device = make_device("scripted", scene, seed=1, duration=1.0, operator="alice")
        orig_read = device.read

        def read():
            started.set()
            return orig_read()
        device.read = read
        stats = teleop(sec.s["alice"], device, dev, linger=1.0, channel=lossy(drop=set(range(300, 310))),
                       feedback=False)
        t.join()
        wait_for(lambda: any(k.endswith("bob.sentinel2/state") for k, _ in got))
    finally:
        tap.undeclare()
        for sub in subs:
            sub.undeclare()
    assert stats["samples"] == 1001
    assert not [k for k, _ in got if "flood" in k]
    # bob hears only his own forgeries (a session's puts reach its own subscribers directly), the viewer alice's
    assert len([m for m in seen["viewer"] if m["seq"] < 1001]) == 991
    assert len(seen["bob"]) == 20 and all(m["seq"] >= 5000 for m in seen["bob"])
    assert set(refused) == {"bob", "viewer"} and all("no recorder answered" in m for m in refused.values())
    mine = [msgpack.unpackb(p) for k, p in got if k == f"pathmod/teleop/{dev}/state"]
    assert len(mine) == 991 and all(m["seq"] < 1001 for m in mine)  # none of bob's forgeries
    ep = wait_for(lambda: next((e for e in sec.rec.done.values() if e.get("device") == dev and e.get("repaired")), None))
    d = os.path.join(sec.store, ep["episode"])
    with open(os.path.join(d, "summary.json")) as f:
        summary = json.load(f)
    assert summary["samples"] == 1001 and summary["lost"] == 0 and summary["interrupted"] is False
    assert summary["recovered"] == 10
    assert summary["status"] == "complete" and summary["operator"] == "alice"
    assert os.path.exists(os.path.join(d, "repaired.npy"))
    sec.episode = ep["episode"]

    # attack 5: a forged repair result for alice's episode never reaches the recorder
    # (the real results of alice's episode may still be published here: the recorder's own live
    # repair and the service's; only the forged payload must never arrive)
    repaired_seen = []
    tap = sec.s["recorder"].declare_subscriber(
        K.repaired_all, lambda s: repaired_seen.append((str(s.key_expr), bytes(s.payload.to_bytes()))))
    tap2 = sec.s["recorder"].declare_subscriber(K.teleop_all("state"),
                                                lambda s: repaired_seen.append((str(s.key_expr), b"")))
    try:
        before = np.load(os.path.join(d, "repaired.npy"))
        forged = PathMessage(np.array([scene.start, scene.goal], dtype=float), sec.episode, "walls")
        for s in (sec.s["bob"], sec.s["alice"], sec.s["viewer"]):
            s.put(K.repaired(sec.episode), encode(forged))
        sec.s["bob"].put(K.teleop("bob.sentinel3", "state"), b"sentinel")
        wait_for(lambda: any("bob.sentinel3" in k for k, _ in repaired_seen))
        assert not [k for k, p in repaired_seen if "repaired" in k and p == encode(forged)]
        assert np.array_equal(np.load(os.path.join(d, "repaired.npy")), before)
    finally:
        tap.undeclare()
        tap2.undeclare()


def test_only_the_repair_service_answers_repairs(sec):
    """Bob declares a fake service (a token and queryables, as in attack 5), and a queryable on
    the real service's own key: nobody sees the token, no query reaches his queryables (the
    client asks every queryable on the key, zenoh's QueryTarget.ALL), and every request alice
    sends is served by the real service, with no reply to ignore."""
    scene = load_scene("narrow")
    asked = []
    fake = [sec.s["bob"].declare_queryable(k, lambda q: (asked.append(str(q.key_expr)), q.reply(q.key_expr, b"fake")),
                                           complete=True) for k in (K.repair, K.repair_at("fake"), K.repair_at("real"))]
    token = sec.s["bob"].liveliness().declare_token(K.alive("fake"))
    try:
        path = np.linspace(scene.start, scene.goal, 40)
        with RepairClient(sec.s["alice"], discovery_timeout=0.5, identity="alice") as c:
            assert c.services(refresh=True) == ["real"]
            served = [c.repair("narrow", path, timeout=60, seed=i, time_budget=5).service for i in range(4)]
            assert c.stats.get("ignored", 0) == 0
        assert served == ["real"] * 4
        # the service queues fairly per identity, the last chunk of the key: alice may name only
        # herself (a request in bob's name, to take his share, is dropped at the router)
        with RepairClient(sec.s["alice"], discovery_timeout=0.5, identity="bob") as c:
            assert c.services(refresh=True) == ["real"]
            with pytest.raises(RequestTimeout):
                c.repair("narrow", path, timeout=3, seed=1, time_budget=1)
        # a plain query to every queryable on pathmod/repair: only the real service is asked
        req = encode(request_from_settings("narrow", path, None, seed=9, time_budget=5))
        replies = list(sec.s["alice"].get(K.repair, payload=req, target=zenoh.QueryTarget.ALL, timeout=30,
                                          consolidation=zenoh.ConsolidationMode.NONE))
        assert [r.ok.payload.to_bytes() != b"fake" for r in replies] == [True]
        assert asked == []
        with RepairClient(sec.s["viewer"], discovery_timeout=0.5, config=sec.files["viewer"]) as c:
            assert c.services(refresh=True) == ["real"]  # the viewer sees the real token only
    finally:
        token.undeclare()
        for q in fake:
            q.undeclare()


def test_the_client_names_the_identity_of_its_configs_certificate(sec, tmp_path):
    """``RepairClient(session, config=...)`` sends as its certificate's identity (``alice#SERIAL``
    is alice), and the router lets that through: the real service answers. Without config or
    identity on a secure router's session the client says so at once (a request in its zenoh
    id's name would be dropped at the router and only time out), and a config whose certificate
    names nobody is a clear error too."""
    scene = load_scene("narrow")
    path = np.linspace(scene.start, scene.goal, 30)
    with RepairClient(sec.s["alice"], discovery_timeout=0.5, config=sec.files["alice"]) as c:
        assert c.identity == "alice"
        assert c.repair("narrow", path, timeout=60, seed=3, time_budget=5).service == "real"
    with RepairClient(sec.s["viewer"], discovery_timeout=0.5, config=make_config(config_file=sec.files["viewer"])) as c:
        assert c.identity == "viewer"
    with pytest.raises(IdentityError, match="config="):
        RepairClient(sec.s["alice"], discovery_timeout=0.5)
    as_file = json.loads(json.dumps(sec.conf["alice"]))  # the certificate in a file, not inline
    tls = as_file["transport"]["link"]["tls"]
    (tmp_path / "alice.pem").write_bytes(base64.b64decode(tls.pop("connect_certificate_base64")))
    tls["connect_certificate"] = "alice.pem"  # relative to the config's own directory
    (tmp_path / "file.json5").write_text(json.dumps(as_file))
    with RepairClient(sec.s["alice"], discovery_timeout=0.5, config=str(tmp_path / "file.json5")) as c:
        assert c.identity == "alice"
    bad = json.loads(json.dumps(sec.conf["alice"]))
    bad["transport"]["link"]["tls"]["connect_certificate_base64"] = base64.b64encode(b"not a certificate").decode()
    (tmp_path / "bad.json5").write_text(json.dumps(bad))
    with pytest.raises(IdentityError, match="not a PEM certificate"):
        RepairClient(sec.s["alice"], discovery_timeout=0.5, config=str(tmp_path / "bad.json5"))


@pytest.fixture(scope="module")
def episode(sec):
    """An episode of alice's, repaired: the one the attacks test recorded, or, when that test did
    not run first (this test file run in part), one recorded here."""
    if not getattr(sec, "episode", None):
        dev = "alice.scripted-2"
        teleop(sec.s["alice"], make_device("scripted", load_scene("walls"), seed=2, duration=0.5, operator="alice"), dev,
               linger=0.5, feedback=False)
        ep = wait_for(lambda: next((e for e in sec.rec.done.values() if e.get("device") == dev and e.get("repaired")),
                                   None))
        sec.episode = ep["episode"]
    return sec.episode


def test_the_viewer_reads_but_cannot_request_repairs_or_control(sec, episode):
    v = sec.s["viewer"]
    assert wait_for_recorder(v)
    eps = control(v, "list")["episodes"]
    assert sec.episode in [e["episode"] for e in eps]
    got = control(v, "get", episode=sec.episode, states=True)
    assert got["episode"]["episode"] == sec.episode and "repaired" in got
    # attack 7: the episode id `..` would read the store's parent; the router drops it
    payload = messages.pack({"op": "get", "episode": ".."})
    assert list(v.get(K.recorder("main", "control") + "/get/..", payload=payload, timeout=1.0)) == []
    for op, fields in (("discard", {"device": "alice.scripted-1"}), ("export", {"episode": sec.episode}),
                       ("start", {"device": "alice.scripted-1"})):
        with pytest.raises(ControlError, match="no recorder answered"):
            control(v, op, timeout=1.0, **fields)
    scene = load_scene("narrow")
    with RepairClient(v, discovery_timeout=0.5, config=sec.files["viewer"]) as c:
        with pytest.raises(RequestTimeout):
            c.repair("narrow", np.linspace(scene.start, scene.goal, 20), timeout=1.5)
        assert [s.service for s in c.status(timeout=2)] == ["real"]  # status is reading


def test_operators_control_and_read_only_their_own_episodes(sec, episode):
    alice, bob = sec.s["alice"], sec.s["bob"]
    assert control(alice, "get", episode=sec.episode)["episode"]["episode"] == sec.episode
    with pytest.raises(ControlError, match="no recorder answered"):
        control(bob, "get", episode=sec.episode, timeout=1.0)
    with pytest.raises(ControlError, match="no recorder answered"):
        control(bob, "export", episode=sec.episode, timeout=1.0)
    assert sec.episode in [e["episode"] for e in control(bob, "list")["episodes"]]
    # the key names the target and the recorder checks the payload names the same: a request for
    # bob's own device key carrying alice's device is refused by the recorder itself
    payload = messages.pack({"op": "stop", "device": "alice.scripted-1"})
    (r,) = list(bob.get(K.control("main", "stop", "bob.x"), payload=payload, timeout=5))
    err = decode(r.ok.payload.to_bytes(), expect="error")
    assert err.code == "invalid_field" and "names another" in err.message


def test_the_commands_take_the_generated_configs(sec, tmp_path):
    """`pathmod services`, `recorder list/get` and `request` with nothing but -c FILE."""
    r = run_cli("remote", "list", "-c", sec.files["viewer"], "--json", timeout=60)
    assert r.returncode == 0, r.stderr
    assert [s["service"] for s in json.loads(r.stdout)] == ["real"]
    r = run_cli("recorder", "list", "-c", sec.files["viewer"], timeout=60)
    assert r.returncode == 0, r.stderr
    assert "episodes" in json.loads(r.stdout)
    scene = load_scene("narrow")
    np.save(tmp_path / "in.npy", np.linspace(scene.start, scene.goal, 40))
    r = run_cli("remote", "repair", "narrow", tmp_path / "in.npy", "-o", tmp_path / "out.npy", "--time-budget", "5",
                "-c", sec.files["alice"], timeout=120)
    assert r.returncode in (0, 1) and "served by real" in r.stdout, r.stdout + r.stderr
    r = run_cli("remote", "repair", "narrow", tmp_path / "in.npy", "-o", tmp_path / "out2.npy", "--timeout", "2",
                "-c", sec.files["viewer"], timeout=60)
    assert r.returncode != 0 and not (tmp_path / "out2.npy").exists()
    # teleop under an operator's config refuses a device id the router would drop
    r = run_cli("teleop", "--device", "scripted", "--scene", "walls", "--device-id", "bob.x", "-c", sec.files["alice"])
    assert r.returncode != 0 and "must start with 'alice.'" in r.stderr, r.stderr


def test_secure_init_command_line(tmp_path):
    r = run_cli("secure", "init", tmp_path / "s", "--operator", "alice", "--listen", "tls/0.0.0.0:7448",
                "--host", "lab-router.example")
    assert r.returncode == 0, r.stderr
    assert "alice" in r.stdout and (tmp_path / "s" / "alice.json5").exists()
    assert load(tmp_path / "s" / "alice.json5")["connect"]["endpoints"] == ["tls/127.0.0.1:7448"]
    from cryptography import x509
    cert = x509.load_pem_x509_certificate((tmp_path / "s" / "pki" / "router.pem").read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "lab-router.example" in names.get_values_for_type(x509.DNSName)
    r = run_cli("secure", "init", tmp_path / "t", "--operator", "router")
    assert r.returncode != 0 and "reserved" in r.stderr and "Traceback" not in r.stderr
