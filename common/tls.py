"""A service's identity on the bus: the directory ``plcsafe certs issue`` writes, read as Zenoh
TLS settings.

An identity directory (``<pki>/<role>.<name>/``) holds ``ca.pem`` (the cell CA),
``cert.pem`` and ``key.pem`` (this service's certificate, its common name ``<role>.<name>``)
and, for a router, ``access_control.json5`` (the cell's access control, keyed on the common
names). ``--tls DIR`` gives it to a session: every link is TLS with client authentication
(mTLS) against the cell CA, no other link protocol is allowed, and a router enforces the
access control on everything its clients send.

This module only reads files and returns configuration values; it never makes a key or a
certificate (``deploy/certs.py`` does) and never opens a session.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

CA_FILE = "ca.pem"
CERT_FILE = "cert.pem"
KEY_FILE = "key.pem"
ACL_FILE = "access_control.json5"

INSECURE_WARNING = ("TLS and access control are OFF: anyone who reaches the router can publish permits, resets and "
                    "joints (development only; see docs/security.md)")


def identity_settings(directory: str | Path, mode: str) -> dict[str, Any]:
    """The Zenoh config values (key -> JSON value) for a session using the identity in
    directory: ``transport/link/tls/*``, ``transport/link/protocols`` and, for a router, its
    ``access_control`` (raw JSON5 text under that key). ValueError naming the missing file."""
    d = Path(directory).resolve()
    missing = [name for name in (CA_FILE, CERT_FILE, KEY_FILE) if not (d / name).is_file()]
    if mode == "router" and not (d / ACL_FILE).is_file():
        missing.append(ACL_FILE)
    if missing:
        raise ValueError(f"--tls {directory}: no {', '.join(missing)} there (an identity directory written by "
                         f"'plcsafe certs issue ROLE NAME'; a router's also holds {ACL_FILE})")
    tls: dict[str, Any] = {
        "root_ca_certificate": str(d / CA_FILE),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        # an expired certificate ends its link at once (the services stop, so do the robots)
        # rather than only at the next reconnection
        "close_link_on_expiration": True,
        "connect_certificate": str(d / CERT_FILE),
        "connect_private_key": str(d / KEY_FILE),
    }
    if mode in ("router", "peer"):
        tls["listen_certificate"] = str(d / CERT_FILE)
        tls["listen_private_key"] = str(d / KEY_FILE)
    out: dict[str, Any] = {"transport/link/tls": tls, "transport/link/protocols": ["tls"]}
    if mode == "router":
        out["access_control"] = (d / ACL_FILE).read_text()
    return out
