"""``pathmod secure init DIR``: the files that make a pathmod network secure by default.

(Over 400 lines: ``init`` and ``list`` read and write one directory format, secure.json and
pki/, kept in one place.)

It writes, in ``DIR``:

- ``ca.pem``, ``ca.key``: a self-signed CA (the key stays here; it signs new identities);
- ``pki/<name>.pem``, ``pki/<name>.key``: one certificate per identity, common name
  ``NAME#SERIAL`` (services.pki): the router's ACL matches exactly the current ones, so a
  certificate rotated away or of a removed identity can do nothing;
- ``usrpwd.txt``: the router's ``user:password`` dictionary (one random password per identity);
- one zenoh JSON5 config per identity: ``router.json5`` (listens, mTLS, usrpwd dictionary,
  default-deny ACL from ``services.acl``), ``repair.json5``, ``recorder.json5``, one per viewer
  (``viewer.json5`` by default) and one per operator (``<operator>.json5``). Each client config
  carries its endpoint, its user and password and its certificate, key and the CA inline
  (base64), so ``pathmod <command> -c DIR/<name>.json5`` is all a user types, and one file is all
  an operator needs to be given;
- ``secure.json``: the settings and identities, so running ``init`` again on the same directory
  keeps every existing certificate and password unless it is rotated (``--rotate NAME``), and
  the certificates revoked so far (``pathmod secure list DIR`` shows both).

Every file holding a key or a password is created mode 0600. Every session is a zenoh *client*
of the router with multicast and gossip scouting off: peers that scout each other would bypass
the router's ACL (zenoh #2137).
"""

from __future__ import annotations

import base64
import json
import os
import re
import secrets
import sys
import time
from dataclasses import dataclass

from .acl import acl_config
from .net.zenoh_config import wire_caps

DEFAULT_LISTEN = "tls/127.0.0.1:7447"
SERVICE_ROLES = ("router", "repair", "recorder")  # one identity each, named after the role
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,24}$")  # no '.': an operator's device ids are NAME.<anything>
_RESERVED = {*SERVICE_ROLES, "ca", "pki", "usrpwd", "secure"}


class SecureInitError(ValueError):
    """Settings that cannot make a secure network (a bad name, a clash, a bad endpoint)."""


@dataclass(frozen=True)
class SecureSettings:
    """What ``pathmod secure init`` makes.

    ``listen``: the router's TLS endpoint. ``connect``: what every client connects to (default:
    ``listen``, with a wildcard host 0.0.0.0/:: replaced by 127.0.0.1). ``hosts``: extra names
    or addresses in the router's certificate (clients check the host they connect to against it).
    ``rotate``: identities whose key, certificate and password are made anew (``ca``: the CA
    and so every identity). ``days``: validity of the identities' certificates.
    """

    directory: str
    listen: str = DEFAULT_LISTEN
    connect: str | None = None
    operators: tuple = ("operator",)
    viewers: tuple = ("viewer",)
    hosts: tuple = ()
    prefix: str = "pathmod"
    rotate: tuple = ()
    days: int = 825

    def roles(self) -> dict:
        """``{identity name: role}``, checked (SecureInitError names what is wrong)."""
        split_tls(self.listen)
        if self.connect is not None:
            split_tls(self.connect)
        ids = {r: r for r in SERVICE_ROLES}
        for role, names in (("operator", self.operators), ("viewer", self.viewers)):
            for n in names:
                if not isinstance(n, str) or not _NAME.fullmatch(n):
                    raise SecureInitError(f"{role} name {n!r} must be 1-24 characters of letters, digits, '_', '-'")
                if n in _RESERVED:
                    raise SecureInitError(f"{role} name {n!r} is reserved ({', '.join(sorted(_RESERVED))})")
                if n in ids:
                    raise SecureInitError(f"name {n!r} is given twice")
                ids[n] = role
        if not self.operators:
            raise SecureInitError("at least one --operator is needed (nothing could be recorded)")
        unknown = set(self.rotate) - set(ids) - {"ca"}
        if unknown:
            raise SecureInitError(f"cannot rotate unknown identities: {', '.join(sorted(unknown))}")
        return ids

    @property
    def client_endpoint(self) -> str:
        if self.connect:
            return self.connect
        host, port = split_tls(self.listen)
        return f"tls/{'127.0.0.1' if host in ('0.0.0.0', '::', '[::]') else host}:{port}"

    def router_hosts(self) -> list[str]:
        hosts = [split_tls(self.listen)[0], split_tls(self.client_endpoint)[0], *self.hosts, "localhost", "127.0.0.1"]
        return [h.strip("[]") for h in hosts if h not in ("0.0.0.0", "::", "[::]")]


def split_tls(endpoint: str) -> tuple[str, int]:
    m = re.fullmatch(r"tls/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})", endpoint or "")
    if not m or not 0 < int(m.group(2)) < 65536:
        raise SecureInitError(f"endpoint must be tls/HOST:PORT, got {endpoint!r}")
    return m.group(1), int(m.group(2))


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _scouting() -> dict:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def router_config(s: SecureSettings, ca, cert, common_names: dict | None = None) -> dict:
    """The router: listens on ``s.listen``, requires a CA-signed client certificate and a
    password from the dictionary, and enforces the ACL (``common_names``: each identity's
    current certificate's, ``NAME#SERIAL``; the ACL matches exactly those)."""
    caps = wire_caps(s.prefix, router=True)
    return {"mode": "router", "metadata": {"pathmod": {"role": "router", "name": "router"}},
            "listen": {"endpoints": [s.listen]}, "scouting": _scouting(),
            "transport": {"link": {"tls": {"root_ca_certificate_base64": _b64(ca.cert_pem),
                                           "listen_certificate_base64": _b64(cert.cert_pem),
                                           "listen_private_key_base64": _b64(cert.key_pem), "enable_mtls": True},
                                   **caps["transport"]["link"]},
                          "unicast": caps["transport"]["unicast"],
                          # relative to this file's directory (services.net.zenoh_config resolves it)
                          "auth": {"usrpwd": {"dictionary_file": "usrpwd.txt"}}},
            "low_pass_filter": caps["low_pass_filter"], "downsampling": caps["downsampling"],
            "access_control": acl_config(sorted(s.roles().items()), s.prefix, common_names)}


def client_config(s: SecureSettings, name: str, role: str, ca, cert, password: str) -> dict:
    return {"mode": "client", "metadata": {"pathmod": {"role": role, "name": name}},
            "connect": {"endpoints": [s.client_endpoint]}, "scouting": _scouting(),
            "transport": {"link": {"tls": {"root_ca_certificate_base64": _b64(ca.cert_pem),
                                           "connect_certificate_base64": _b64(cert.cert_pem),
                                           "connect_private_key_base64": _b64(cert.key_pem), "enable_mtls": True},
                                   **wire_caps(s.prefix, router=False)["transport"]["link"]},
                          "auth": {"usrpwd": {"user": name, "password": password}}}}


def _load_state(directory: str) -> dict:
    try:
        with open(os.path.join(directory, "secure.json")) as f:
            return json.load(f)
    except FileNotFoundError:
        return {}


def _read_passwords(directory: str) -> dict:
    try:
        with open(os.path.join(directory, "usrpwd.txt")) as f:
            return dict(line.rstrip("\n").split(":", 1) for line in f if ":" in line)
    except FileNotFoundError:
        return {}


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _read_cert(stem: str):
    """The certificate at ``stem.pem`` (its key not needed), or None."""
    from .pki import Issued
    try:
        with open(stem + ".pem", "rb") as f:
            return Issued(f.read(), b"")
    except FileNotFoundError:
        return None


def _revocation(name: str, role: str, cert, reason: str, when: str) -> dict | None:
    """The ``revoked`` entry for a certificate replaced or dropped (None: unreadable, nothing to list)."""
    try:
        return {"name": name, "role": role, **cert.describe(), "reason": reason, "revoked": when}
    except ValueError:
        return None


def init(s: SecureSettings) -> dict:
    """Write (or update) ``s.directory``; returns ``{name: config file}``.

    Every certificate replaced (rotated, a changed role or router hosts, a new CA) or dropped
    (an identity removed) is recorded in ``secure.json``'s ``revoked`` list; the router's ACL
    names only the current certificates' common names, so those stop working once the router
    restarts with the new ``router.json5``.
    """
    from .pki import Issued, issue, make_ca, write_private  # cryptography: only when this runs
    ids = s.roles()
    d = s.directory
    os.makedirs(os.path.join(d, "pki"), exist_ok=True)
    os.chmod(d, 0o700)
    rotate_all = "ca" in s.rotate
    if rotate_all or not os.path.exists(os.path.join(d, "ca.key")):
        ca = make_ca(f"pathmod CA ({os.path.basename(os.path.abspath(d))})")
        ca.save(os.path.join(d, "ca"))
        rotate_all = True
    else:
        ca = Issued.load(os.path.join(d, "ca"))
    state = _load_state(d)
    old = state.get("identities", {})
    revoked = [r for r in state.get("revoked", []) if isinstance(r, dict)]
    now = _utc_now()
    passwords = _read_passwords(d)
    certs = {}
    for name, role in ids.items():
        stem = os.path.join(d, "pki", name)
        hosts = s.router_hosts() if role == "router" else ()
        prev = old.get(name, {})
        reason = ("ca rotated" if rotate_all else "rotated" if name in s.rotate
                  else "role changed" if prev.get("role") != role
                  else "hosts changed" if prev.get("hosts", []) != list(hosts)
                  else "key missing" if not os.path.exists(stem + ".key") else None)
        if reason is not None:
            before = _read_cert(stem)
            if before is not None and prev:
                entry = _revocation(name, prev.get("role", role), before, reason, now)
                if entry:
                    revoked.append(entry)
            certs[name] = issue(ca, name, hosts, s.days, server=role == "router")
            certs[name].save(stem)
            passwords[name] = secrets.token_urlsafe(24)
        else:
            certs[name] = Issued.load(stem)
            passwords.setdefault(name, secrets.token_urlsafe(24))
    common_names = {n: c.common_name() for n, c in certs.items()}
    written = {}
    for name, role in ids.items():
        cert = certs[name]
        conf = (router_config(s, ca, cert, common_names) if role == "router"
                else client_config(s, name, role, ca, cert, passwords[name]))
        fn = os.path.join(d, f"{name}.json5")
        write_private(fn, (json.dumps(conf, indent=1) + "\n").encode())
        written[name] = fn
    for name in set(old) - set(ids):  # removed identities: no password, no ACL subject, no files
        before = _read_cert(os.path.join(d, "pki", name))
        entry = before and _revocation(name, old[name].get("role", "?"), before, "removed", now)
        if entry:
            revoked.append(entry)
        for fn in (os.path.join(d, f"{name}.json5"), os.path.join(d, "pki", f"{name}.key"),
                   os.path.join(d, "pki", f"{name}.pem")):
            if os.path.exists(fn):
                os.remove(fn)
    users = {n: p for n, p in passwords.items() if n in ids and n != "router"}
    write_private(os.path.join(d, "usrpwd.txt"), "".join(f"{n}:{p}\n" for n, p in sorted(users.items())).encode())
    state = {"listen": s.listen, "connect": s.connect, "hosts": list(s.hosts), "prefix": s.prefix,
             "identities": {n: {"role": r, "hosts": s.router_hosts() if r == "router" else [], **certs[n].describe()}
                            for n, r in ids.items()},
             "revoked": revoked}
    with open(os.path.join(d, "secure.json"), "w") as f:
        json.dump(state, f, indent=1)
    return written


def legacy_identities(directory: str) -> list[str]:
    """Identities whose certificate predates serial common names and split usages: the ACL
    cannot tell it from an older certificate of the same identity (one rotated away before),
    and it is also a valid server certificate. ``--rotate NAME`` (or ``--rotate ca``) reissues it."""
    from .pki import has_serial
    out = []
    for name in sorted(_load_state(directory).get("identities", {})):
        cert = _read_cert(os.path.join(directory, "pki", name))
        try:
            if cert is not None and (not has_serial(cert.common_name()) or len(cert.describe()["usage"]) > 1):
                out.append(name)
        except ValueError:
            out.append(name)
    return out


def _legacy_advice(directory: str, names: list[str]) -> str:
    return (f"{len(names)} identit{'y' if len(names) == 1 else 'ies'} ({', '.join(names)}) still have "
            "certificates made before per-certificate names: an older certificate of theirs rotated away "
            "before is still accepted with the current password, and each serves for TLS client and server use. "
            f"Reissue them: pathmod secure init {directory} --rotate ca (everyone gets a new file), "
            "or --rotate NAME for each, then restart the router")


def inventory(directory: str) -> dict:
    """What ``pathmod secure list`` shows: the CA, every current certificate with its status
    (``valid``, or what is wrong with it), and the revoked ones."""
    from .pki import CertificateError, Issued, has_serial
    state = _load_state(directory)
    if not state.get("identities"):
        raise SecureInitError(f"{directory} holds no pathmod secure files (no secure.json): "
                              f"run pathmod secure init {directory}")
    ca = _read_cert(os.path.join(directory, "ca"))
    if ca is None:
        raise SecureInitError(f"{directory}/ca.pem is missing: run pathmod secure init {directory} --rotate ca")
    try:
        with open(os.path.join(directory, "router.json5")) as f:
            acl = json.load(f).get("access_control", {})
        in_acl = {cn for sub in acl.get("subjects", []) for cn in sub.get("cert_common_names", [])}
    except (OSError, ValueError):
        in_acl = None
    now = _utc_now()
    current = []
    order = (*SERVICE_ROLES, "operator", "viewer")
    for name, info in sorted(state["identities"].items(), key=lambda kv: (
            order.index(kv[1].get("role")) if kv[1].get("role") in order else len(order), kv[0])):
        role = info.get("role", "?")
        cert = _read_cert(os.path.join(directory, "pki", name))
        row = {"name": name, "role": role}
        try:
            if cert is None:
                raise CertificateError(f"pki/{name}.pem is missing")
            row.update(cert.describe())
            problems = []
            if not cert.signed_by(Issued(ca.cert_pem, b"")):
                problems.append("not signed by this CA")
            if row["not_after"] <= now:
                problems.append("expired")
            if role != "router" and in_acl is not None and row["cn"] not in in_acl:
                problems.append("not in router.json5's ACL (run init again)")
            if not has_serial(row["cn"]) or len(row["usage"]) > 1:
                problems.append("made before per-certificate names (--rotate it)")
            row["status"] = "; ".join(problems) or "valid"
        except CertificateError as e:
            row["status"] = str(e)
        current.append(row)
    return {"directory": os.path.abspath(directory), "ca": ca.describe(), "identities": current,
            "revoked": state.get("revoked", [])}


def _table(headers, rows) -> None:
    if not rows:
        return
    widths = [max(len(str(x)) for x in col) for col in zip(headers, *rows)]
    for row in (headers, *rows):
        print("  " + "  ".join(str(x).ljust(w) for x, w in zip(row[:-1], widths)) + "  " + str(row[-1]))


def cmd_secure_list(args) -> int:
    from pathmod.cli import CliError
    try:
        inv = inventory(args.dir)
    except SecureInitError as e:
        raise CliError(str(e)) from None
    if args.json:
        print(json.dumps(inv, indent=1))
        return 0
    print(f"{inv['directory']}: CA {inv['ca']['cn']!r}, expires {inv['ca']['not_after']}")
    print("current certificates (the router enforces router.json5 as it was when it started: restart it "
          "after init):")
    _table(("role", "identity", "common name", "expires", "usage", "status"),
           [(r["role"], r["name"], r.get("cn", "-"), r.get("not_after", "-"), ",".join(r.get("usage", [])) or "-",
             r["status"]) for r in inv["identities"]])
    rev = inv["revoked"]
    print(f"revoked ({len(rev)}): no ACL subject names these common names"
          + (", or their CA is gone" if any(r.get("reason") == "ca rotated" for r in rev) else ""))
    _table(("role", "identity", "common name", "expires", "why", "when"),
           [(r.get("role", "?"), r.get("name", "?"), r.get("cn", "?"), r.get("not_after", "?"), r.get("reason", "?"),
             r.get("revoked", "?") + ("  (clients still accept a replaced router certificate of this CA until it "
                                      "expires; --rotate ca ends that)"
                                      if r.get("role") == "router" and r.get("reason") != "ca rotated" else ""))
            for r in rev])
    legacy = legacy_identities(args.dir)
    if legacy:
        print("warning: " + _legacy_advice(args.dir, legacy))
    return 0


def settings_from_args(args) -> SecureSettings:
    """Flags not given keep what a previous ``init`` of the same directory chose."""
    prev = _load_state(args.dir)
    ids = prev.get("identities", {})
    pick = lambda role: tuple(n for n, v in ids.items() if v["role"] == role)  # noqa: E731
    return SecureSettings(
        directory=args.dir, listen=args.listen or prev.get("listen") or DEFAULT_LISTEN,
        connect=args.connect or prev.get("connect"), operators=tuple(args.operator) or pick("operator") or ("operator",),
        viewers=tuple(args.viewer) or pick("viewer") or ("viewer",), hosts=tuple(args.host) or tuple(prev.get("hosts", ())),
        prefix=args.prefix or prev.get("prefix") or "pathmod", rotate=tuple(args.rotate), days=args.days)


def cmd_secure_init(args) -> int:
    from pathmod.cli import CliError
    try:
        s = settings_from_args(args)
        written = init(s)
    except SecureInitError as e:
        raise CliError(str(e)) from None
    print(f"wrote a CA, {len(written)} identities and their configs in {os.path.abspath(s.directory)} "
          f"(router listens on {s.listen}, clients connect to {s.client_endpoint})")
    for name, fn in written.items():
        print(f"  {s.roles()[name]:<9} {name:<24} {fn}")
    print(f"start: pathmod router -c {written['router']}   then every command with -c {s.directory}/<name>.json5")
    legacy = legacy_identities(s.directory)
    if legacy:
        print("warning: " + _legacy_advice(s.directory, legacy), file=sys.stderr)
    return 0


def register(sub) -> None:
    p = sub.add_parser("secure", help="secure a pathmod network: certificates, passwords, access control")
    ssub = p.add_subparsers(dest="secure_command", metavar="COMMAND", required=True)
    q = ssub.add_parser("init", help="write a CA, one certificate and zenoh config per identity, and the "
                        "router's default-deny ACL (again on the same DIR: keep what exists, rotate what is asked)")
    q.add_argument("dir", help="directory for the files (created; mode 0700)")
    q.add_argument("--listen", help=f"the router's endpoint, tls/HOST:PORT (default {DEFAULT_LISTEN})")
    q.add_argument("--connect", help="the endpoint clients connect to (default: --listen; 0.0.0.0 becomes 127.0.0.1)")
    q.add_argument("--host", action="append", default=[], help="another name or address for the router's certificate")
    q.add_argument("--operator", action="append", default=[], metavar="NAME",
                   help="an operator identity (repeatable; default: one named 'operator')")
    q.add_argument("--viewer", action="append", default=[], metavar="NAME",
                   help="a read-only identity (repeatable; default: one named 'viewer')")
    q.add_argument("--prefix", help="key expression prefix (default pathmod)")
    q.add_argument("--rotate", action="append", default=[], metavar="NAME",
                   help="make a new key, certificate and password for NAME ('ca': a new CA and everything)")
    q.add_argument("--days", type=int, default=825, help="validity of the identities' certificates")
    q.set_defaults(fn=cmd_secure_init)
    q = ssub.add_parser("list", help="what is valid now (each identity's certificate: common name, serial, expiry, "
                        "usage) and what was revoked")
    q.add_argument("dir", help="a directory written by pathmod secure init")
    q.add_argument("--json", action="store_true", help="print it as JSON")
    q.set_defaults(fn=cmd_secure_list)
