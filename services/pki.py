"""A small certificate authority for ``pathmod secure``: one self-signed CA, one certificate per
identity.

Each certificate's common name is its identity's name and its serial number, ``NAME#SERIAL``
(serial in hex): the router's ACL lists exactly the current common names, so a certificate
that was rotated away or whose identity was removed matches no subject and can do nothing,
although the CA still signs it (zenoh has no revocation list). The identity is the part before
``#`` (``cert_identity``): what the usrpwd user, the device ids ``NAME.<...>`` and the services'
per-identity queues use, unchanged. Certificates made before serial names carry the bare name;
they still load (``Issued.identity`` is the name either way).

Identity certificates are for TLS clients only (extended key usage clientAuth), the router's
for TLS servers only (serverAuth): rustls checks the usage both ways, so a router presenting an
operator's certificate is refused by clients, and a router certificate cannot log in.

Keys are ECDSA P-256 (small, fast, accepted by zenoh's rustls). Every file holding a private key
is created with mode 0600 before a byte is written (no window in which it is world-readable).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
import secrets
from dataclasses import dataclass

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

SERIAL_SEP = "#"  # not a name character (services.secure), and what zenoh's ACL compares verbatim
_SERIAL_CN = re.compile(r"(.+)#([0-9a-f]{1,40})")


class CertificateError(ValueError):
    """A certificate that names no identity (unreadable, no common name)."""


def serial_cn(name: str, serial: int) -> str:
    """The common name of ``name``'s certificate with serial number ``serial``."""
    return f"{name}{SERIAL_SEP}{serial:x}"


def cn_identity(common_name: str) -> str:
    """The identity a common name stands for: ``alice#1f...`` and (older certificates) ``alice``
    are both ``alice``."""
    m = _SERIAL_CN.fullmatch(common_name)
    return m.group(1) if m else common_name


def has_serial(common_name: str) -> bool:
    """True when the common name carries its serial (so the ACL can tell rotated ones apart)."""
    return _SERIAL_CN.fullmatch(common_name) is not None


def cert_common_name(cert_pem: bytes) -> str:
    """The common name of a PEM certificate (CertificateError if there is none)."""
    try:
        cert = x509.load_pem_x509_certificate(cert_pem)
    except ValueError as e:
        raise CertificateError(f"not a PEM certificate ({e})") from None
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names or not isinstance(names[0].value, str) or not names[0].value:
        raise CertificateError(f"the certificate ({cert.subject.rfc4514_string() or 'no subject'}) has no common name")
    return names[0].value


def cert_identity(cert_pem: bytes) -> str:
    """The identity a PEM certificate was issued to (its common name without the serial)."""
    return cn_identity(cert_common_name(cert_pem))


def write_private(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` readable by its owner only (0600, also when it already existed)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)


@dataclass(frozen=True)
class Issued:
    """A certificate and its private key, PEM-encoded."""

    cert_pem: bytes
    key_pem: bytes

    def save(self, stem: str) -> None:
        """``stem.pem`` (the certificate, 0644) and ``stem.key`` (the private key, 0600)."""
        with open(stem + ".pem", "wb") as f:
            f.write(self.cert_pem)
        write_private(stem + ".key", self.key_pem)

    @staticmethod
    def load(stem: str) -> "Issued":
        with open(stem + ".pem", "rb") as f, open(stem + ".key", "rb") as g:
            return Issued(f.read(), g.read())

    def common_name(self) -> str:
        return cert_common_name(self.cert_pem)

    def identity(self) -> str:
        return cn_identity(self.common_name())

    def describe(self) -> dict:
        """What ``pathmod secure list`` shows of it: common name, serial (hex), expiry, usages."""
        cert = x509.load_pem_x509_certificate(self.cert_pem)
        try:
            eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
            usage = sorted(u for u, oid in (("client", ExtendedKeyUsageOID.CLIENT_AUTH),
                                            ("server", ExtendedKeyUsageOID.SERVER_AUTH)) if oid in eku)
        except x509.ExtensionNotFound:
            usage = ["client", "server"]  # no EKU extension: good for any use
        return {"cn": self.common_name(), "serial": f"{cert.serial_number:x}",
                "not_after": cert.not_valid_after_utc.strftime("%Y-%m-%dT%H:%M:%SZ"), "usage": usage}

    def signed_by(self, ca: "Issued") -> bool:
        """True when ``ca``'s key signed this certificate."""
        cert = x509.load_pem_x509_certificate(self.cert_pem)
        try:
            cert.verify_directly_issued_by(x509.load_pem_x509_certificate(ca.cert_pem))
            return True
        except (ValueError, TypeError, InvalidSignature):
            return False


def _key_pem(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _now():
    return datetime.datetime.now(datetime.timezone.utc)


def make_ca(name: str = "pathmod CA", days: int = 3650) -> Issued:
    """A self-signed CA that may sign end-entity certificates only (path length 0)."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return Issued(cert.public_bytes(serialization.Encoding.PEM), _key_pem(key))


def issue(ca: Issued, name: str, hosts=(), days: int = 825, *, server: bool = False) -> Issued:
    """A certificate for identity ``name`` signed by ``ca``, common name ``NAME#SERIAL``.

    ``server``: a TLS server certificate (the router's: extended key usage serverAuth only),
    else a client one (clientAuth only). ``hosts`` (DNS names or IP addresses) go in the subject
    alternative names: a client checks the router's certificate against the host it connects to.
    Every certificate carries ``name`` as a DNS name too, so the SAN list is never empty.
    """
    ca_cert = x509.load_pem_x509_certificate(ca.cert_pem)
    ca_key = serialization.load_pem_private_key(ca.key_pem, password=None)
    key = ec.generate_private_key(ec.SECP256R1())
    sans, seen = [], set()
    for h in (name, *hosts):
        if h in seen:
            continue
        seen.add(h)
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    # 79 random bits under a set top bit, so every serial has 20 hex digits (at least 64 random
    # bits are advised; NAME#SERIAL stays within a common name's 64 characters)
    serial = (1 << 79) | secrets.randbits(79)
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    now = _now()
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, serial_cn(name, serial))]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(serial)
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return Issued(cert.public_bytes(serialization.Encoding.PEM), _key_pem(key))
