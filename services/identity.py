"""Whose requests a client sends: under ``pathmod secure``, the identity its certificate names.

A ``pathmod secure`` certificate's common name is ``NAME#SERIAL`` (services.pki) and the
router's ACL lets a session send only in its own NAME (``repair/<service>/NAME``): the name is
read from the client config's certificate (what the router checks), not from the config's
``metadata`` (which nothing checks). zenoh gives a
session no access to its own config or certificate (``session.info.links()`` names only the far
end's), so the client is given its config; a session whose router authenticated as a ``pathmod
secure`` router, given neither config nor identity, is refused at once rather than left to send
requests the router drops.
"""

from __future__ import annotations

import base64
import binascii
import os
import re

from .net.keys import check_id
from .net.zenoh_config import _get, make_config


class IdentityError(ValueError):
    """The client cannot tell whose requests it sends (a ``pathmod secure`` session given
    without its config or identity, or a certificate that names nobody)."""


# the router certificate's common name in a `pathmod secure` network (NAME#SERIAL, or the bare
# name in directories from before serial names)
_SECURE_ROUTER = re.compile(r"router(#[0-9a-f]{1,40})?")


def certificate_identity(conf) -> str | None:
    """The identity named by ``conf``'s client certificate (a ``zenoh.Config`` or a config file's
    path): its common name without the serial, ``alice#1f...`` is ``alice`` (services.pki).
    None when it has no client certificate (open mode). A certificate that cannot be read or
    names nobody raises ``services.pki.CertificateError`` (a ValueError) saying so."""
    from .pki import CertificateError, cert_identity  # cryptography: only when a config is given
    if isinstance(conf, (str, os.PathLike)):
        conf = make_config(config_file=os.fspath(conf))
    inline, fn = (_get(conf, f"transport/link/tls/connect_certificate{k}") for k in ("_base64", ""))
    if inline:
        try:
            pem = base64.b64decode(inline, validate=True)
        except (binascii.Error, ValueError, TypeError):
            raise CertificateError("transport/link/tls/connect_certificate_base64 is not base64") from None
    elif fn:
        try:
            with open(fn, "rb") as f:
                pem = f.read()
        except OSError as e:
            raise CertificateError(f"cannot read the client certificate {fn}: {e.strerror}") from None
    else:
        return None
    return cert_identity(pem)


def _secure_router(session) -> str | None:
    """The common name of this session's router when it is a ``pathmod secure`` router (a TLS
    link whose far end authenticated as ``router#SERIAL``), else None."""
    try:
        links = list(session.info.links())
    except Exception:  # an older zenoh without the links API: cannot tell
        return None
    for link in links:
        auth = getattr(link, "auth_identifier", None)
        if str(link.dst).startswith("tls/") and auth and _SECURE_ROUTER.fullmatch(str(auth)):
            return str(auth)
    return None


def client_identity(session, identity: str | None = None, config=None) -> str:
    """The identity a client's requests name (``repair/<service>/<identity>``): ``identity`` if
    given; else the identity of ``config``'s client certificate (a ``zenoh.Config`` or a config
    file's path; ``certificate_identity``); else, when the session has no such certificate, its
    zenoh id. A session of a ``pathmod secure`` router given neither is an
    IdentityError: the router drops requests in any other name than the certificate's, so they
    would only time out."""
    if identity is None and config is not None:
        try:
            identity = certificate_identity(config)
        except ValueError as e:  # services.pki.CertificateError: unreadable, or no common name
            raise IdentityError(f"cannot tell the client's identity from its config's certificate: {e}") from None
        if identity is not None:
            try:
                return check_id(identity, "identity")
            except ValueError:
                raise IdentityError(f"the config's certificate names {identity!r}, which is not an identity name; "
                                    "give identity=NAME") from None
    if identity is not None:
        return check_id(identity, "identity")
    router = _secure_router(session)
    if router:
        raise IdentityError(f"this session's router is a pathmod secure router ({router!r}): give the client "
                            "config=<the identity's .json5 or zenoh.Config> (the identity is its certificate's "
                            "name) or identity=NAME")
    return str(session.info.zid())
