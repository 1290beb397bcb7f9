"""Who may say what, against a real router: mTLS with the cell CA and the access control that
``plcsafe certs`` renders from the cell (issue 16).

A router in router mode on a free loopback port (127.0.0.1 only, scouting off) with the
``router.main`` identity; clients with the identities of the roles. What "cannot put" means
here: a subscriber never receives it. A put the router drops is silent for the sender, so each
negative test flushes the sender's link with a put it may make (same session, same QoS: same
order) and waits for that marker before it asserts the refused one did not arrive.
"""

from __future__ import annotations

import json
import shutil
import stat
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.bus import free_loopback_port, loopback, zenoh_config
from common.keys import Keys
from conftest import wait_until
from deploy.acl import CellIds, render_acl
from deploy.certs import CertsError, Pki, stack_identities
from deploy.stackfile import load_stack

REPO = Path(__file__).resolve().parent.parent
KEYS = Keys("plcsafe/testbed")
IDENTITIES = [("arbiter", "main"), ("operator", "alice"), ("planner", "plc-blue"), ("planner", "plc-red"),
              ("driver", "plc-blue"), ("observer", "viewer"), ("sim", "main"), ("bridge", "gp4-a1"),
              ("reconstructor", "main"), ("operator", "mallory")]


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Pki:
    p = Pki(tmp_path_factory.mktemp("pki"))
    p.init("testbed")
    p.issue("router", "main", hosts=["127.0.0.1", "localhost"])
    for role, name in IDENTITIES:
        p.issue(role, name)
    shutil.copytree(p.identity_dir("operator.mallory"), p.root / "kept-by-mallory")  # what a revoked holder keeps
    p.revoke("operator.mallory")
    return p


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> Pki:
    """Another CA, with an arbiter of the same name: the router must refuse it."""
    p = Pki(tmp_path_factory.mktemp("foreign"))
    p.init("testbed")
    p.issue("router", "main", hosts=["127.0.0.1"])
    p.issue("arbiter", "main")
    return p


@pytest.fixture(scope="module")
def tls_router(pki):
    port = free_loopback_port()
    with zenoh.open(zenoh_config(loopback(port, mode="router", tls_dir=str(pki.identity_dir("router.main"))))) as session:
        yield port, session


def client(pki: Pki, port: int, cn: str):
    return zenoh.open(zenoh_config(loopback(port, tls_dir=str(pki.identity_dir(cn)))))


class Inbox:
    """Payloads received on a key expression (the callback only appends)."""

    def __init__(self, session, key: str):
        self.got: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [p for _k, p in self.got]


def settle(session) -> None:
    """Give a new session's declarations time to reach the router (no readiness signal for
    a subscriber declaration exists; the flush markers make the assertions exact)."""
    time.sleep(0.3)


# --------------------------------------------------------------------------- the transport


def test_a_client_without_a_certificate_is_refused(pki, tls_router):
    port, _ = tls_router
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(pki.root / "ca" / "ca.pem")))
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_a_plain_tcp_client_is_refused(tls_router):
    port, _ = tls_router
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config(loopback(port)))


def test_a_certificate_of_another_ca_is_refused(foreign, tls_router):
    port, _ = tls_router
    with pytest.raises(zenoh.ZError):
        client(foreign, port, "arbiter.main")


def test_a_client_refuses_a_router_whose_certificate_is_not_the_cells(pki, foreign):
    """A stand-in router (another CA's certificate for the same address) gets no client."""
    port = free_loopback_port()
    with zenoh.open(zenoh_config(loopback(port, mode="router", tls_dir=str(foreign.identity_dir("router.main"))))):
        with pytest.raises(zenoh.ZError):
            client(pki, port, "arbiter.main")


def test_a_service_certificate_cannot_serve_as_the_router(pki, tmp_path):
    """Only a router's certificate names addresses: a client refuses a router that shows an
    arbiter's (stolen) certificate, though the cell CA signed it."""
    stolen = tmp_path / "stolen"
    stolen.mkdir()
    for f in ("ca.pem", "cert.pem", "key.pem"):
        (stolen / f).write_bytes((pki.identity_dir("arbiter.main") / f).read_bytes())
    (stolen / "access_control.json5").write_text(json.dumps({"enabled": False}))
    port = free_loopback_port()
    with zenoh.open(zenoh_config(loopback(port, mode="router", tls_dir=str(stolen)))):
        with pytest.raises(zenoh.ZError):
            client(pki, port, "operator.alice")


# --------------------------------------------------------------------------- access control


def test_only_the_arbiter_gets_a_permit_to_the_robot(pki, tls_router):
    port, _ = tls_router
    permit = KEYS.permit("gp4-a1")
    with client(pki, port, "observer.viewer") as robot_side, client(pki, port, "operator.alice") as op, \
            client(pki, port, "arbiter.main") as arb:
        inbox = Inbox(robot_side, KEYS.everything)
        settle(robot_side)
        op.put(permit, b"forged by operator")
        op.put(KEYS.arbiter_reset, b"operator flush")  # allowed, same link: arrives after the permit would
        arb.put(permit, b"from the arbiter")
        assert wait_until(lambda: {b"operator flush", b"from the arbiter"} <= set(inbox.payloads()), 5.0), inbox.got
        assert b"forged by operator" not in inbox.payloads()


def test_a_planner_puts_its_own_sensors_curtain_only(pki, tls_router):
    port, _ = tls_router
    with client(pki, port, "arbiter.main") as arb, client(pki, port, "planner.plc-blue") as blue:
        inbox = Inbox(arb, KEYS.everything)
        settle(arb)
        blue.put(KEYS.curtain("plc-red"), b"blue forging red")
        blue.put(KEYS.detections("plc-blue"), b"blue forging its driver")
        blue.put(KEYS.curtain("plc-blue"), b"blue curtain")
        assert wait_until(lambda: b"blue curtain" in inbox.payloads(), 5.0), inbox.got
        assert inbox.got == [(KEYS.curtain("plc-blue"), b"blue curtain")]


@pytest.mark.parametrize("cn", ["arbiter.main", "bridge.gp4-a1", "sim.main", "planner.plc-red", "driver.plc-blue",
                                "reconstructor.main", "operator.alice"])
def test_each_role_puts_every_key_of_its_table_through_the_router(pki, tls_router, cn):
    """The table of deploy/acl.py as Zenoh enforces it: every key the role's services publish
    reaches a subscriber; gp4-a2's joints (only the simulator and gp4-a2's bridge) do not,
    except from the simulator."""
    from deploy.acl import ROLE_PUTS, split_cn

    port, _ = tls_router
    role, name = split_cn(cn)
    keys = ROLE_PUTS[role](KEYS, CellIds(KEYS.prefix, ("gp4-a1", "gp4-a2", "gp4-b1", "gp4-b2"), ("plc-blue", "plc-red")), name)
    with client(pki, port, "observer.viewer") as obs, client(pki, port, cn) as pub:
        inbox = Inbox(obs, KEYS.everything)
        settle(obs)
        if role != "sim":
            pub.put(KEYS.joints("gp4-a2"), b"not yours")
        for key in keys:
            pub.put(key, b"mine")
        assert wait_until(lambda: sorted(k for k, _ in inbox.got) == sorted(keys), 5.0), (inbox.got, keys)


def test_every_certified_client_may_subscribe(pki, tls_router):
    port, _ = tls_router
    names = ["observer.viewer", "operator.alice", "planner.plc-red", "driver.plc-blue"]
    with client(pki, port, "arbiter.main") as arb:
        sessions = [client(pki, port, cn) for cn in names]
        try:
            inboxes = [Inbox(s, KEYS.everything) for s in sessions]
            settle(arb)
            arb.put(KEYS.arbiter_state, b"state")
            assert wait_until(lambda: all(b"state" in i.payloads() for i in inboxes), 5.0), [i.got for i in inboxes]
        finally:
            for s in sessions:
                s.close()


def test_a_revoked_identity_can_neither_put_nor_receive(pki, tls_router):
    port, _ = tls_router
    with client(pki, port, "operator.alice") as alice, client(pki, port, "arbiter.main") as arb:
        with zenoh.open(zenoh_config(loopback(port, tls_dir=str(pki.root / "kept-by-mallory")))) as mallory:
            seen = Inbox(mallory, KEYS.everything)
            watch = Inbox(alice, KEYS.everything)
            settle(mallory)
            mallory.put(KEYS.arbiter_reset, b"mallory reset")
            arb.put(KEYS.arbiter_state, b"state")
            assert wait_until(lambda: b"state" in watch.payloads(), 5.0)
            time.sleep(0.3)  # mallory's reset had longer than the arbiter's state to arrive
            # her own put reaches her own subscriber inside her session; nothing from the router does
            assert b"mallory reset" not in watch.payloads() and b"state" not in seen.payloads()


def test_only_a_driver_declares_its_liveliness_token(pki, tls_router):
    """The arbiter watches drivers' tokens: an operator cannot stand in for a lost driver."""
    port, _ = tls_router
    token = KEYS.alive("plc_driver", "plc-blue")
    with client(pki, port, "arbiter.main") as arb:
        events: list[tuple[str, bool]] = []
        arb.liveliness().declare_subscriber(KEYS.alive_of("plc_driver"), lambda s: events.append((str(s.key_expr), s.kind == zenoh.SampleKind.PUT)))
        with client(pki, port, "operator.alice") as op:
            op.liveliness().declare_token(token)
            with client(pki, port, "driver.plc-blue") as drv:
                t = drv.liveliness().declare_token(token)
                assert wait_until(lambda: (token, True) in events, 5.0)
                assert events == [(token, True)]
                t.undeclare()
                assert wait_until(lambda: (token, False) in events, 5.0)


# --------------------------------------------------------------------------- the files


def _cert(pki: Pki, cn: str) -> x509.Certificate:
    return x509.load_pem_x509_certificate((pki.identity_dir(cn) / "cert.pem").read_bytes())


def test_certificates_name_role_and_name_and_only_a_router_serves(pki):
    arb, router = _cert(pki, "arbiter.main"), _cert(pki, "router.main")
    assert arb.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "arbiter.main"
    assert arb.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)[0].value == "arbiter"
    assert list(arb.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == [ExtendedKeyUsageOID.CLIENT_AUTH]
    with pytest.raises(x509.ExtensionNotFound):
        arb.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert ExtendedKeyUsageOID.SERVER_AUTH in router.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    for cn in ("arbiter.main", "router.main"):
        assert stat.S_IMODE((pki.identity_dir(cn) / "key.pem").stat().st_mode) == 0o600
    assert stat.S_IMODE((pki.root / "ca" / "ca.key").stat().st_mode) == 0o600


def test_the_acl_is_per_sensor_and_per_robot():
    cell = CellIds("plcsafe/testbed", ("gp4-a1", "gp4-a2"), ("plc-blue", "plc-red"))
    acl = render_acl(cell, ["planner.plc-blue", "bridge.gp4-a1", "arbiter.main", "observer.viewer"])
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["put planner.plc-blue"]["key_exprs"] == ["plcsafe/testbed/sensor/plc-blue/curtain"]
    assert rules["put bridge.gp4-a1"]["key_exprs"] == ["plcsafe/testbed/robot/gp4-a1/joints", "plcsafe/testbed/robot/gp4-a1/status"]
    assert rules["put arbiter.main"]["key_exprs"][:2] == ["plcsafe/testbed/robot/gp4-a1/permit", "plcsafe/testbed/robot/gp4-a2/permit"]
    assert "put observer.viewer" not in rules
    assert acl["default_permission"] == "deny"
    assert next(s for s in acl["subjects"] if s["id"] == "certified")["cert_common_names"] == sorted(
        ["planner.plc-blue", "bridge.gp4-a1", "arbiter.main", "observer.viewer"])


def test_issue_checks_names_against_the_cell(pki):
    with pytest.raises(CertsError, match="one of plc-blue, plc-red"):
        pki.issue("driver", "plc-green")
    with pytest.raises(CertsError, match="--host"):
        pki.issue("router", "edge")
    with pytest.raises(CertsError, match="only a router"):
        pki.issue("arbiter", "two", hosts=["10.0.0.1"])
    with pytest.raises(CertsError, match="exists"):
        pki.init("testbed")
    with pytest.raises(CertsError, match="revoked"):
        pki.issue("operator", "mallory")  # her kept certificate would be accepted again


def test_the_testbed_stack_names_an_identity_for_every_service():
    stack = load_stack("testbed")
    ids = stack_identities(stack)
    assert set(ids) == {"observer.supervisor", "router.main", "sim.main", "arbiter.main", "reconstructor.main",
                        "planner.plc-blue", "planner.plc-red", "driver.plc-blue", "driver.plc-red"}
    assert ids["router.main"][:2] == ["127.0.0.1", "192.168.10.1"]
    assert "sim.main" not in stack_identities(stack, simulation=False)  # a real cell gets no simulator identity
    assert stack.tls and stack.argv(stack.service("arbiter"))[-2:] == ["--tls", "pki/arbiter.main"]
    insecure = stack.insecure()
    assert not insecure.tls and "--tls" not in insecure.argv(insecure.service("arbiter"))
    assert insecure.router == "tcp/127.0.0.1:7447"


def test_certs_command_line(tmp_path):
    run = lambda cmd, *a: subprocess.run([sys.executable, "-m", "plcsafe", "certs", cmd, "--dir", str(tmp_path / "p"), *a],
                                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert run("init", "--cell", "testbed").returncode == 0
    assert run("issue", "operator", "bob").returncode == 0
    bad = run("issue", "planner", "nowhere")
    assert bad.returncode == 2 and "plc-blue" in bad.stderr
    listing = run("list")
    assert "operator.bob" in listing.stdout and "ok" in listing.stdout
    conf = run("config", "operator.bob", "--connect", "tls/127.0.0.1:7447")
    assert json.loads(conf.stdout)["transport"]["link"]["tls"]["enable_mtls"] is True
    assert run("revoke", "operator.bob").returncode == 0
    assert "revoked" in run("list").stdout


# --------------------------------------------------------------------------- the rogue permit


@pytest.mark.subprocess
def test_rogue_permits_do_not_move_the_robot(pki, tls_router):
    """Issue 16's experiment with TLS on: the simulated testbed (no arbiter, so every robot
    holds still for want of a permit) and a client putting hand-built msgpack Permits for
    gp4-a1 at 50 Hz. Without a certificate it is refused; with an operator's, gp4-a1 never
    moves; the same permits from the arbiter's identity do move it (the experiment can fail)."""
    from common.bus import wait_for_liveliness
    from common.messages import decode, encode
    from common.signing import ensure_dev_keys, sign_permit

    port, _ = tls_router
    sim = subprocess.Popen([sys.executable, "-m", "services.testbed_sim", "--cell", "testbed", "--id", "main",
                            "--connect", f"tls/127.0.0.1:{port}", "--no-multicast-scouting", "--tls", str(pki.identity_dir("sim.main"))],
                           cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        with client(pki, port, "observer.viewer") as obs:
            assert wait_for_liveliness(obs, KEYS.alive("testbed_sim", "main"), 60.0), "the simulator never came up"
            status = Inbox(obs, KEYS.status("gp4-a1"))
            modes = lambda: {decode(p).mode for p in status.payloads()}  # noqa: E731
            assert wait_until(lambda: len(status.payloads()) >= 3, 10.0) and modes() == {"stopped"}

            # genuinely signed permits (the simulator's development key, run/keys): the access
            # control alone must keep the operator's from the robot
            key = ensure_dev_keys(REPO / "run" / "keys", announce=lambda _: None).current()

            def flood(session, seconds: float) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    now = time.time_ns()
                    session.put(KEYS.permit("gp4-a1"), encode(sign_permit(key, "testbed", stamp_ns=now, seq=now, robot="gp4-a1", allowed=True,
                                                                          reason="rogue", valid_until_ns=now + 60_000_000)))
                    time.sleep(0.02)

            with pytest.raises(zenoh.ZError):
                zenoh.open(zenoh_config(loopback(port)))  # the rogue without a certificate
            with client(pki, port, "operator.alice") as rogue:
                settle(rogue)
                flood(rogue, 1.5)
            assert modes() == {"stopped"}
            with client(pki, port, "arbiter.main") as arbiter:
                settle(arbiter)
                flood(arbiter, 1.5)
            assert "moving" in modes()
    finally:
        sim.terminate()
        out, _ = sim.communicate(timeout=20)
    assert sim.returncode == 0, out.decode(errors="replace")[-2000:]


def test_a_host_router_relays_its_clients_and_filters_them_itself(pki):
    """A host's own router (router.edge) connected to the central one: the central router lets
    it relay, and it enforces the same access control on its own clients."""
    pki.issue("router", "edge", hosts=["127.0.0.1"])  # re-renders every router's access control
    central, edge = free_loopback_port(), free_loopback_port()
    with zenoh.open(zenoh_config(loopback(central, mode="router", tls_dir=str(pki.identity_dir("router.main"))))):
        edge_opts = replace(loopback(edge, mode="router", tls_dir=str(pki.identity_dir("router.edge"))),
                            connect=(f"tls/127.0.0.1:{central}",))
        with zenoh.open(zenoh_config(edge_opts)), client(pki, central, "observer.viewer") as obs, \
                client(pki, edge, "operator.alice") as op, client(pki, edge, "arbiter.main") as arb:
            inbox = Inbox(obs, KEYS.everything)
            settle(obs)
            op.put(KEYS.permit("gp4-a1"), b"forged at the edge")
            op.put(KEYS.arbiter_reset, b"operator flush")
            arb.put(KEYS.permit("gp4-a1"), b"from the arbiter at the edge")
            assert wait_until(lambda: {b"operator flush", b"from the arbiter at the edge"} <= set(inbox.payloads()), 10.0), inbox.got
            assert b"forged at the edge" not in inbox.payloads()
