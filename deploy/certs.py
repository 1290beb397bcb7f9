"""``plcsafe certs``: the cell's certificate authority, its services' certificates and the router's
access control.

A PKI directory (default ``pki/``) holds::

    ca/ca.pem, ca/ca.key        the cell CA (keep ca.key off the cell's machines: see docs/security.md)
    inventory.json              the cell it serves and every certificate issued (serial, expiry, revoked)
    <role>.<name>/              one identity per service instance, what ``--tls DIR`` reads:
        ca.pem cert.pem key.pem   (key.pem mode 0600)
        access_control.json5      (routers only: deploy.acl rendered for the cell and the inventory)

Certificates are ECDSA P-256, the subject ``O=plcsafe, OU=<role>, CN=<role>.<name>``. Only a
router's certificate may serve TLS (extended key usage serverAuth and the router's addresses as
subject alternative names); every other one is a client certificate without names, so a stolen
service key cannot stand in for the router. Every issue or revoke re-renders the access control
of every router identity; a router reads it when it starts.

Commands: ``init`` (the CA; with ``--stack`` also every identity the stack names), ``issue ROLE
NAME`` (or again, to rotate), ``revoke CN``, ``list``, ``acl`` (render again, e.g. after the cell
changed) and ``config CN`` (a Zenoh JSON5 file for other Zenoh tools). Never opens a session.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.errors import ConfigError
from common.tls import ACL_FILE, CA_FILE, CERT_FILE, KEY_FILE
from deploy.acl import ROLES, CellIds, Ros2Ids, check_identity, render_acl, split_cn
from deploy.stackfile import SUPERVISOR_IDENTITY, load_stack, parse_endpoint

INVENTORY = "inventory.json"
CA_DIR = "ca"
CA_DAYS = 3650
LEAF_DAYS = 365


class CertsError(Exception):
    """A certs command cannot do what was asked (the message says what to do instead)."""


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def _write_private(path: Path, data: bytes) -> None:
    """Write a private key readable by its owner only (never briefly world-readable)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _key_pem(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _cert_pem(cert: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _san(hosts: list[str]) -> list[Any]:
    from cryptography import x509

    out: list[Any] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def cell_ids(cell_ref: str) -> CellIds:
    """The ids the ACL needs from a cell (a name in deploy/cells or a path)."""
    from common.config import load_cell

    cell = load_cell(cell_ref)
    ros2 = tuple(
        Ros2Ids(r.id, r.ros2.domain_id, r.ros2.ros_namespace, tuple(s for s in (r.ros2.stop_service, r.ros2.enable_service) if s), r.ros2.topic)
        for r in cell.robots if r.ros2 is not None
    )
    return CellIds(cell.keys.prefix, tuple(r.id for r in cell.robots), tuple(s.id for s in cell.sensors), ros2)


@dataclass
class Pki:
    """A PKI directory: the CA, the inventory and the identity directories."""

    root: Path

    @property
    def inventory_path(self) -> Path:
        return self.root / INVENTORY

    def identity_dir(self, cn: str) -> Path:
        return self.root / cn

    def load(self) -> dict[str, Any]:
        try:
            return json.loads(self.inventory_path.read_text())
        except FileNotFoundError:
            raise CertsError(f"{self.root}: no {INVENTORY}; create the CA first: plcsafe certs init --dir {self.root} --cell CELL") from None
        except (OSError, ValueError) as exc:
            raise CertsError(f"{self.inventory_path}: unreadable ({exc})") from None

    def save(self, inv: dict[str, Any]) -> None:
        tmp = self.inventory_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(inv, indent=1) + "\n")
        os.replace(tmp, self.inventory_path)

    def cell(self, inv: dict[str, Any]) -> CellIds:
        try:
            return cell_ids(inv["cell"])
        except ConfigError as exc:
            raise CertsError(f"{self.inventory_path}: the cell {inv['cell']!r} does not load ({exc}); "
                             f"point it at the cell file: plcsafe certs acl --dir {self.root} --cell CELL") from None

    def _ca(self) -> tuple[Any, Any]:
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization

        key_path = self.root / CA_DIR / "ca.key"
        if not key_path.exists():
            raise CertsError(f"{key_path}: the CA key is not here (issuing needs it; it should live where the PKI directory "
                             f"is kept, off the cell's machines)")
        cert = x509.load_pem_x509_certificate((self.root / CA_DIR / CA_FILE).read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        return cert, key

    # ------------------------------------------------------------------ operations

    def init(self, cell_ref: str, *, days: int = CA_DAYS) -> Path:
        """Create the CA and an empty inventory for the cell. Refuses to overwrite a CA."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        if (self.root / CA_DIR / CA_FILE).exists():
            raise CertsError(f"{self.root / CA_DIR / CA_FILE} exists: a new CA would invalidate every certificate it signed; "
                             f"to replace it (the CA key leaked, or it expires) move {self.root} away first")
        ids = cell_ids(cell_ref)  # refuse a cell that does not load before making anything
        ref = str(Path(cell_ref).resolve()) if ("/" in cell_ref or cell_ref.endswith(".toml")) else cell_ref
        (self.root / CA_DIR).mkdir(parents=True, exist_ok=True, mode=0o700)
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "plcsafe"),
                          x509.NameAttribute(NameOID.COMMON_NAME, f"plcsafe cell CA {ids.prefix}")])
        now = _now()
        cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
                .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                             data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                                             encipher_only=False, decipher_only=False), critical=True)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .sign(key, hashes.SHA256()))
        _write_private(self.root / CA_DIR / "ca.key", _key_pem(key))
        (self.root / CA_DIR / CA_FILE).write_bytes(_cert_pem(cert))
        self.save({"version": 1, "cell": ref, "ca_not_after": cert.not_valid_after_utc.isoformat(), "identities": {}})
        return self.root / CA_DIR / CA_FILE

    def issue(self, role: str, name: str, *, hosts: list[str] = (), days: int = LEAF_DAYS, reinstate: bool = False) -> Path:
        """Issue (or issue again: a new key, for rotation) the certificate of role.name into its
        identity directory; re-render every router's access control. A router needs the
        addresses its clients connect to (hosts). A revoked name only with reinstate: the
        access control keys on the name, so its revoked certificate would be accepted again."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        inv = self.load()
        cell = self.cell(inv)
        try:
            cn = check_identity(cell, role, name)
        except ValueError as exc:
            raise CertsError(str(exc)) from None
        hosts = list(dict.fromkeys(hosts))
        revoked = inv["identities"].get(cn, {}).get("revoked_at")
        if revoked and not reinstate:
            raise CertsError(f"{cn} was revoked at {revoked}: issuing it again lets its revoked certificate in again "
                             f"(the access control keys on the name). Issue under a new name, or --reinstate if the old key is destroyed")
        if role == "router" and not hosts:
            raise CertsError(f"{cn}: a router's certificate names the addresses its clients connect to: --host ADDRESS (repeatable)")
        if role != "router" and hosts:
            raise CertsError(f"{cn}: only a router's certificate carries addresses (its clients verify them); drop --host")
        ca_cert, ca_key = self._ca()
        key = ec.generate_private_key(ec.SECP256R1())
        now = _now()
        not_after = min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc)
        eku = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH] if role == "router" else [ExtendedKeyUsageOID.CLIENT_AUTH]
        b = (x509.CertificateBuilder()
             .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "plcsafe"),
                                      x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role),
                                      x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
             .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(not_after)
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                          data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
                                          encipher_only=False, decipher_only=False), critical=True)
             .add_extension(x509.ExtendedKeyUsage(eku), critical=False)
             .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
        if hosts:
            b = b.add_extension(x509.SubjectAlternativeName(_san(hosts)), critical=False)
        cert = b.sign(ca_key, hashes.SHA256())
        d = self.identity_dir(cn)
        d.mkdir(mode=0o700, exist_ok=True)
        _write_private(d / KEY_FILE, _key_pem(key))
        (d / CERT_FILE).write_bytes(_cert_pem(cert))
        shutil.copyfile(self.root / CA_DIR / CA_FILE, d / CA_FILE)
        inv["identities"][cn] = {"role": role, "name": name, "serial": format(cert.serial_number, "x"), "hosts": hosts,
                                 "issued_at": now.isoformat(timespec="seconds"),
                                 "not_after": cert.not_valid_after_utc.isoformat(timespec="seconds"), "revoked_at": None}
        self.save(inv)
        self.render_acls(inv, cell)
        return d

    def revoke(self, cn: str) -> list[Path]:
        """Take cn out of the access control (its certificate stays valid for TLS until it
        expires: Zenoh checks no revocation list); returns the router identities to reinstall."""
        inv = self.load()
        entry = inv["identities"].get(cn)
        if entry is None:
            raise CertsError(f"{cn}: not issued from {self.root} (issued: {', '.join(sorted(inv['identities'])) or 'none'})")
        entry["revoked_at"] = _now().isoformat(timespec="seconds")
        self.save(inv)
        d = self.identity_dir(cn)
        if d.exists():
            shutil.rmtree(d)
        return self.render_acls(inv, self.cell(inv))

    def active(self, inv: dict[str, Any]) -> list[str]:
        return sorted(cn for cn, e in inv["identities"].items() if not e.get("revoked_at"))

    def render_acls(self, inv: dict[str, Any] | None = None, cell: CellIds | None = None) -> list[Path]:
        """Write access_control.json5 into every active router identity; returns their directories."""
        inv = inv or self.load()
        cell = cell or self.cell(inv)
        active = self.active(inv)
        acl = render_acl(cell, active)
        text = json.dumps(acl, indent=1) + "\n"
        routers = []
        for cn in active:
            if inv["identities"][cn]["role"] == "router" and self.identity_dir(cn).is_dir():
                (self.identity_dir(cn) / ACL_FILE).write_text(text)
                routers.append(self.identity_dir(cn))
        return routers


# --------------------------------------------------------------------------- stacks


def stack_identities(stack: Any, *, simulation: bool = True) -> dict[str, list[str]]:
    """Every identity a stack needs -> the addresses of a router's certificate: the identity of
    each service (of the simulation-only ones too when simulation), the readiness session of
    'plcsafe up', and for each router the host of the endpoint it listens on (its host's
    router, else the central one), its host's address, localhost and 127.0.0.1."""
    out: dict[str, list[str]] = {SUPERVISOR_IDENTITY: []}
    for svc in stack.services:
        if not svc.identity or (svc.simulation_only and not simulation):
            continue
        hosts: list[str] = []
        if svc.identity.startswith("router."):
            hosts.append(parse_endpoint(stack.router_of(svc.host))[0])
            if stack.hosts[svc.host].address:
                hosts.append(stack.hosts[svc.host].address)
            hosts += ["localhost", "127.0.0.1"]
        out.setdefault(svc.identity, [])
        out[svc.identity] = list(dict.fromkeys(out[svc.identity] + hosts))
    return out


def issue_stack(pki: Pki, stack: Any, *, simulation: bool = False, days: int = LEAF_DAYS, only_missing: bool = True) -> list[str]:
    """Issue every identity the stack needs (those not issued yet, unless only_missing is
    False); returns the common names issued. The simulation-only services' identities (the
    simulator may put every robot's joints) only with simulation: never for a real cell."""
    inv = pki.load()
    done = []
    for cn, hosts in stack_identities(stack, simulation=simulation).items():
        have = cn in inv["identities"] and not inv["identities"][cn].get("revoked_at") and pki.identity_dir(cn).is_dir()
        if have and only_missing:
            continue
        role, name = split_cn(cn)
        pki.issue(role, name, hosts=hosts, days=days)
        done.append(cn)
    return done


def throwaway_pki(stack: Any, *extra: str) -> Path:
    """A CA and every identity of a stack (and the extra common names) in its tls_dir, for one
    simulated run (the demo, the experiments); returns the directory of the last extra one."""
    pki = Pki(Path(stack.tls_dir))
    pki.init(stack.cell)
    issue_stack(pki, stack, simulation=True)
    for cn in extra:
        pki.issue(*split_cn(cn))
    return pki.identity_dir(extra[-1]) if extra else pki.root


# --------------------------------------------------------------------------- zenoh config


def zenoh_config_text(identity_dir: Path, *, mode: str, endpoints: list[str]) -> str:
    """A standalone Zenoh JSON5 configuration using an identity (absolute paths), for Zenoh tools
    that take a config file (the ``zenoh`` command of zenoh-cli, zenohd)."""
    from common.tls import identity_settings

    settings = identity_settings(identity_dir, mode)
    link = {"tls": settings["transport/link/tls"], "protocols": settings["transport/link/protocols"]}
    conf: dict[str, Any] = {"mode": mode, "scouting": {"multicast": {"enabled": False}}, "transport": {"link": link}}
    conf["listen" if mode == "router" else "connect"] = {"endpoints": endpoints}
    if "access_control" in settings:
        conf["access_control"] = json.loads(settings["access_control"])
    return json.dumps(conf, indent=1) + "\n"


# --------------------------------------------------------------------------- command


def _table(pki: Pki) -> None:
    inv = pki.load()
    now = _now()
    print(f"PKI {pki.root}: cell {inv['cell']}, CA valid until {inv.get('ca_not_after', '?')[:10]}")
    print(f"{'common name':<28} {'serial':<18} {'expires':<11} {'days':>5}  status")
    for cn in sorted(inv["identities"]):
        e = inv["identities"][cn]
        left = (dt.datetime.fromisoformat(e["not_after"]) - now).days
        status = f"revoked {e['revoked_at'][:10]}" if e.get("revoked_at") else ("EXPIRED" if left < 0 else "renew soon" if left < 30 else "ok")
        hosts = f"  (serves {', '.join(e['hosts'])})" if e["hosts"] else ""
        print(f"{cn:<28} {e['serial'][:16]:<18} {e['not_after'][:10]:<11} {left:>5}  {status}{hosts}")


def main(argv: list[str]) -> int:
    """``plcsafe certs init|issue|revoke|list|acl|config``."""
    ap = argparse.ArgumentParser(prog="plcsafe certs", description="The cell CA, service certificates and the router's access control.")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--dir", default="pki", type=Path, help="the PKI directory (default: pki)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    add = lambda name, **kw: sub.add_parser(name, parents=[common], **kw)  # noqa: E731
    p = add("init", help="create the cell CA (and, with --stack, every identity the stack names)")
    p.add_argument("--cell", default=None, help="cell name or file (default: the stack's cell, else testbed)")
    p.add_argument("--stack", default=None, help="also issue every identity of this stack (file or name in deploy/stacks)")
    p.add_argument("--simulation", action="store_true", help="with --stack: the simulation-only services' too (testbed_sim; never for a real cell)")
    p.add_argument("--days", type=int, default=LEAF_DAYS, help=f"validity of the service certificates (default {LEAF_DAYS})")
    p.add_argument("--ca-days", type=int, default=CA_DAYS, help=f"validity of the CA (default {CA_DAYS})")
    p = add("issue", help="issue (or rotate) one certificate: ROLE NAME, or --stack for all of a stack")
    p.add_argument("role", nargs="?", choices=ROLES)
    p.add_argument("name", nargs="?")
    p.add_argument("--host", action="append", default=[], metavar="ADDRESS", help="router only: an address or DNS name its clients connect to (repeatable)")
    p.add_argument("--stack", default=None, help="issue every identity of this stack not issued yet")
    p.add_argument("--simulation", action="store_true", help="with --stack: the simulation-only services' too (testbed_sim; never for a real cell)")
    p.add_argument("--days", type=int, default=LEAF_DAYS)
    p.add_argument("--reinstate", action="store_true", help="issue a revoked name again (its old certificate is accepted again too)")
    p = add("revoke", help="take an identity out of the access control")
    p.add_argument("cn", help="common name, e.g. operator.alice")
    add("list", help="every certificate issued, its expiry and status")
    p = add("acl", help="render the routers' access control again (e.g. after the cell changed)")
    p.add_argument("--cell", default=None, help="serve this cell from now on (name or file)")
    p = add("config", help="print a Zenoh JSON5 config for an identity (for other Zenoh tools)")
    p.add_argument("cn")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="e.g. tls/192.168.10.1:7447 (a router: --listen)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    args = ap.parse_args(argv)
    pki = Pki(args.dir)
    try:
        if args.cmd == "init":
            stack = load_stack(args.stack) if args.stack else None
            cell = args.cell or (stack.cell if stack else "testbed")
            ca = pki.init(cell, days=args.ca_days)
            print(f"CA {ca} for cell {cell}; its key {pki.root / CA_DIR / 'ca.key'} signs every certificate: keep it off the cell")
            if stack is not None:
                for cn in issue_stack(pki, stack, simulation=args.simulation, days=args.days):
                    print(f"issued {pki.identity_dir(cn)}")
        elif args.cmd == "issue":
            if args.stack:
                issued = issue_stack(pki, load_stack(args.stack), simulation=args.simulation, days=args.days)
                print("\n".join(f"issued {pki.identity_dir(cn)}" for cn in issued) or "every identity of the stack is issued already")
            elif not (args.role and args.name):
                ap.error("issue: ROLE NAME, or --stack STACK")
            else:
                d = pki.issue(args.role, args.name, hosts=args.host, days=args.days, reinstate=args.reinstate)
                print(f"issued {d} (install it on the service's host, then restart the service; see docs/deploy.md)")
        elif args.cmd == "revoke":
            routers = pki.revoke(args.cn)
            print(f"{args.cn}: revoked; install the new access control and restart the router(s): "
                  + (", ".join(str(r / ACL_FILE) for r in routers) or "no router identity issued yet"))
            print("its certificate still completes a TLS handshake until it expires (no revocation list in Zenoh): "
                  "if its key leaked, see docs/security.md 'Revocation'")
        elif args.cmd == "list":
            _table(pki)
        elif args.cmd == "acl":
            inv = pki.load()
            if args.cell:
                cell_ids(args.cell)
                inv["cell"] = str(Path(args.cell).resolve()) if ("/" in args.cell or args.cell.endswith(".toml")) else args.cell
                pki.save(inv)
            for r in pki.render_acls(inv):
                print(f"wrote {r / ACL_FILE}")
        elif args.cmd == "config":
            mode = "router" if args.cn.startswith("router.") else "client"
            print(zenoh_config_text(pki.identity_dir(args.cn), mode=mode, endpoints=args.listen or args.connect), end="")
    except (CertsError, ConfigError, ValueError) as exc:
        print(f"plcsafe certs: {exc}", file=sys.stderr)
        return 2
    return 0
