"""Revocation in ``pathmod secure`` (issue 23): a rotated or removed identity's old certificate
can do nothing, identity certificates are for TLS clients only and the router's for servers
only, and ``pathmod secure list`` says what is valid now and what was revoked.

One generated directory, changed the way an administrator would: alice and the viewer rotated,
bob removed and later added again, and carol's certificate made the way the code before serial
names made it (common name ``carol``, client and server usage: a directory from before). One
real router started from the final ``router.json5`` (the ACL is read when it starts) serves
every test here, with real sessions from the generated configs and from their older versions.
"""

from __future__ import annotations

import base64
import datetime
import json
import os

import pytest
import zenoh

from conftest import free_port, run_cli
from _support import wait_for
from services.net.keys import Keys
from services.net.zenoh_config import make_config
from services.pki import Issued, _key_pem, cert_common_name
from services.secure import SecureSettings, init

pytest.importorskip("cryptography")
K = Keys()
OPERATORS = ("alice", "carol", "bob")


def load(fn) -> dict:
    with open(fn) as f:
        return json.load(f)


def open_as(conf: dict):
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def tls(conf: dict) -> dict:
    return conf["transport"]["link"]["tls"]


def with_cert(conf: dict, cert_pem: bytes, key_pem: bytes) -> dict:
    """``conf`` (its endpoint, user and password) presenting another certificate and key."""
    c = json.loads(json.dumps(conf))
    tls(c)["connect_certificate_base64"] = base64.b64encode(cert_pem).decode()
    tls(c)["connect_private_key_base64"] = base64.b64encode(key_pem).decode()
    return c


def cert_of(conf: dict) -> tuple[bytes, bytes]:
    t = tls(conf)
    return base64.b64decode(t["connect_certificate_base64"]), base64.b64decode(t["connect_private_key_base64"])


def legacy_certificate(ca: Issued, name: str) -> Issued:
    """A certificate as ``services.pki.issue`` made it before serial names: common name = the
    name, good for TLS client and server use."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    ca_cert = x509.load_pem_x509_certificate(ca.cert_pem)
    ca_key = serialization.load_pem_private_key(ca.key_pem, password=None)
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=30))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(name)]), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    return Issued(cert.public_bytes(serialization.Encoding.PEM), _key_pem(key))


class Net:
    pass


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    n = Net()
    n.dir = d = str(tmp_path_factory.mktemp("revoke") / "sec")
    n.port = free_port()
    at = dict(listen=f"tls/127.0.0.1:{n.port}")
    files = init(SecureSettings(d, operators=OPERATORS, **at))
    n.old = {name: load(files[name]) for name in ("alice", "bob", "viewer")}
    init(SecureSettings(d, operators=OPERATORS, rotate=("alice", "viewer"), **at))
    init(SecureSettings(d, operators=("alice", "carol"), **at))  # bob removed...
    # carol's certificate as the code before serial names made it (a directory from before)
    legacy_certificate(Issued.load(os.path.join(d, "ca")), "carol").save(os.path.join(d, "pki", "carol"))
    n.files = init(SecureSettings(d, operators=OPERATORS, **at))  # ... and added again: a new certificate
    n.conf = {name: load(f) for name, f in n.files.items()}
    with zenoh.open(make_config(config_file=n.files["router"])) as router:
        n.s = {name: open_as(n.conf[name]) for name in ("recorder", "viewer", *OPERATORS)}
        try:
            n.router = router
            # the recorder's status queryable: what an operator or the viewer may ask
            n.status = n.s["recorder"].declare_queryable(K.recorder("main", "status"),
                                                         lambda q: q.reply(q.key_expr, b"status"))
            n.heard = []
            n.sub = n.s["viewer"].declare_subscriber("pathmod/**", lambda s: n.heard.append(str(s.key_expr)))
            for name in OPERATORS:  # every current identity is let in and heard
                key = K.teleop(f"{name}.hello", "state")
                wait_for(lambda: n.s[name].put(key, b"x") or key in n.heard, 20, 0.1, f"{name} is not heard")
                assert [r.ok.payload.to_bytes() for r in n.s[name].get(K.recorder("main", "status"), timeout=10)] \
                    == [b"status"]
            yield n
        finally:
            for s in n.s.values():
                s.close()


def asks_status(session) -> list:
    return [r.ok.payload.to_bytes() for r in session.get(K.recorder("main", "status"), timeout=1.0) if r.ok]


def test_rotated_and_removed_certificates_can_do_nothing_even_with_the_current_password(net):
    """alice rotated, bob removed and added again: their old certificate (still signed by the CA,
    so TLS lets it in) with their *current* password connects and matches no ACL subject: its
    puts reach nobody and its queries get no answer, where the new certificate's do. The
    viewer's old certificate subscribes and hears nothing. The whole old file (old certificate
    and old password) does not connect at all."""
    for who in ("alice", "bob"):
        with pytest.raises(zenoh.ZError):
            open_as(net.old[who]).close()
            pytest.fail(f"{who}'s old file connected")
        stale = with_cert(net.conf[who], *cert_of(net.old[who]))
        with open_as(stale) as s:
            assert asks_status(s) == []
            s.put(K.teleop(f"{who}.stale", "state"), b"forged")
        assert asks_status(net.s[who]) == [b"status"]
        sentinel = K.teleop(f"{who}.sentinel", "state")
        net.s[who].put(sentinel, b"x")
        wait_for(lambda: sentinel in net.heard)
    assert not [k for k in net.heard if "stale" in k]
    # the viewer's old certificate with its current password: reads nothing
    stale_heard = []
    with open_as(with_cert(net.conf["viewer"], *cert_of(net.old["viewer"]))) as v:
        sub = v.declare_subscriber("pathmod/**", lambda s: stale_heard.append(str(s.key_expr)))
        try:
            assert asks_status(v) == []
            for i in range(20):  # the current viewer's subscriber, declared long before, hears each
                key = K.teleop(f"alice.after{i}", "state")
                net.s["alice"].put(key, b"x")
                wait_for(lambda: key in net.heard)
        finally:
            sub.undeclare()
    assert stale_heard == []


def test_a_directory_from_before_serial_names_keeps_working_and_says_what_to_do(net):
    """carol's certificate is the old kind (plain common name): init kept it, the ACL names it,
    and carol is let in (the fixture heard her). The command says it is the old kind and how to
    reissue it, and ``--rotate carol`` makes a certificate of the new kind."""
    assert cert_common_name(cert_of(net.conf["carol"])[0]) == "carol"
    assert ["carol"] in [s["cert_common_names"] for s in net.conf["router"]["access_control"]["subjects"]]
    r = run_cli("secure", "init", net.dir, timeout=120)  # keeps everything: the same files
    assert r.returncode == 0, r.stderr
    assert "carol" in r.stderr and f"pathmod secure init {net.dir} --rotate ca" in r.stderr
    assert load(net.files["carol"]) == net.conf["carol"] and load(net.files["router"]) == net.conf["router"]


def test_identity_certificates_are_for_clients_and_the_routers_for_servers(net):
    """A rogue router presenting bob's certificate is refused by alice's client even with host
    name verification off and alice's password in its dictionary (only the certificate's usage
    can refuse it; the same client reaches the real router); the router's certificate cannot
    log in as a client."""
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID as EKU
    def usage(pem):
        return list(x509.load_pem_x509_certificate(pem).extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)
    with open(os.path.join(net.dir, "pki", "router.pem"), "rb") as f:
        router_pem = f.read()
    assert usage(router_pem) == [EKU.SERVER_AUTH]
    assert all(usage(cert_of(net.conf[n])[0]) == [EKU.CLIENT_AUTH] for n in ("alice", "bob", "recorder", "viewer"))

    def alice_at(port):
        c = json.loads(json.dumps(net.conf["alice"]))
        c["connect"]["endpoints"] = [f"tls/127.0.0.1:{port}"]
        tls(c)["verify_name_on_connect"] = False  # bob's certificate names no 127.0.0.1
        return c
    with open_as(alice_at(net.port)) as s:  # the real router: the flag alone refuses nothing
        assert asks_status(s) == [b"status"]
    rogue_port = free_port()
    bob_cert, bob_key = cert_of(net.conf["bob"])
    rogue = {"mode": "router", "listen": {"endpoints": [f"tls/127.0.0.1:{rogue_port}"]},
             "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
             "transport": {"link": {"tls": {"root_ca_certificate_base64": tls(net.conf["alice"])["root_ca_certificate_base64"],
                                            "listen_certificate_base64": base64.b64encode(bob_cert).decode(),
                                            "listen_private_key_base64": base64.b64encode(bob_key).decode(),
                                            "enable_mtls": True}},
                           # the real dictionary: a modified router would take any password
                           "auth": {"usrpwd": {"dictionary_file": os.path.join(net.dir, "usrpwd.txt")}}}}
    with open_as(rogue):
        with pytest.raises(zenoh.ZError):
            open_as(alice_at(rogue_port)).close()
            pytest.fail("alice connected to a router presenting bob's certificate")
    with open(os.path.join(net.dir, "pki", "router.key"), "rb") as f:
        router_key = f.read()
    with pytest.raises(zenoh.ZError):
        open_as(with_cert(net.conf["alice"], router_pem, router_key)).close()
        pytest.fail("the router's certificate logged in as a client")


def test_secure_list_shows_what_is_valid_and_what_was_revoked(net, tmp_path):
    r = run_cli("secure", "list", net.dir, "--json", timeout=120)
    assert r.returncode == 0, r.stderr
    inv = json.loads(r.stdout)
    rows = {row["name"]: row for row in inv["identities"]}
    assert set(rows) == {"router", "repair", "recorder", "viewer", *OPERATORS}
    for name, row in rows.items():
        pem = (cert_of(net.conf[name])[0] if name != "router"
               else open(os.path.join(net.dir, "pki", "router.pem"), "rb").read())
        assert row["cn"] == cert_common_name(pem)
        assert row["status"] == ("valid" if name != "carol" else "made before per-certificate names (--rotate it)")
    assert rows["router"]["usage"] == ["server"] and rows["alice"]["usage"] == ["client"]
    assert rows["alice"]["cn"] == f"alice#{rows['alice']['serial']}" and rows["alice"]["not_after"] > "2027"
    revoked = {(x["name"], x["reason"]): x["cn"] for x in inv["revoked"]}
    assert set(revoked) == {("alice", "rotated"), ("viewer", "rotated"), ("bob", "removed")}
    assert revoked[("alice", "rotated")] == cert_common_name(cert_of(net.old["alice"])[0])
    assert revoked[("viewer", "rotated")] == cert_common_name(cert_of(net.old["viewer"])[0])
    assert revoked[("bob", "removed")] == cert_common_name(cert_of(net.old["bob"])[0])
    r = run_cli("secure", "list", net.dir, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "revoked (3)" in r.stdout and rows["bob"]["cn"] in r.stdout and "warning" in r.stdout
    r = run_cli("secure", "list", tmp_path / "nothing", timeout=120)
    assert r.returncode != 0 and "pathmod secure init" in r.stderr and "Traceback" not in r.stderr
