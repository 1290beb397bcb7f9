"""Issue 16's rogue-permit experiment against real processes, TLS off: a router, the simulator
and the arbiter as subprocesses on a loopback router, no sensor up (so the arbiter holds every
robot stopped), and a rogue plain Zenoh client spraying hand-built permits at 200 Hz on
gp4-a1's permit key: unsigned ones of the old schema, forged signatures under the arbiter's key
id, permits signed with its own key, genuine permits replayed or altered, permits for another
robot, garbage. The robot must stay at rest throughout, every service alive, and a rogue
reset is refused. Readiness is waited for with deadlines; the flood lasts two seconds.
"""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from common.bus import SAFETY, free_loopback_port, loopback, wait_for_liveliness, zenoh_config
from common.config import load_cell
from common.messages import Permit, ResetReply, RobotStatus, decode, encode
from common.signing import SigningKey, sign_permit, sign_reset
from conftest import wait_until
from test_arbiter_support import cell_file, make_keys

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "gp4-a1"
FLOOD_S = 2.0
RATE_HZ = 200.0

pytestmark = pytest.mark.subprocess


def _start(args: list[str], log_path: Path) -> subprocess.Popen:
    out = open(log_path, "ab")
    return subprocess.Popen([sys.executable, "-m", "plcsafe", *args], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


class Watch:
    """What gp4-a1 reports and what the arbiter sends it, decoded, from a subscriber."""

    def __init__(self, session, keys):
        self.lock = threading.Lock()
        self.modes: list[str] = []
        self.genuine: list[Permit] = []
        self.replies: list[ResetReply] = []
        self.subs = [
            session.declare_subscriber(keys.status(ROBOT), self._status),
            session.declare_subscriber(keys.permit(ROBOT), self._permit),
            session.declare_subscriber(keys.arbiter_reset_reply, self._reply),
        ]

    def _status(self, sample) -> None:
        msg = decode(sample.payload.to_bytes())
        if isinstance(msg, RobotStatus):
            with self.lock:
                self.modes.append(msg.mode)

    def _permit(self, sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes())
        except Exception:
            return  # the rogue's garbage
        if isinstance(msg, Permit) and msg.reason != "rogue":
            with self.lock:
                self.genuine.append(msg)

    def _reply(self, sample) -> None:
        with self.lock:
            self.replies.append(decode(sample.payload.to_bytes()))

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def rogue_payloads(cell: str, arbiter_key_id: str, captured: Permit, rogue: SigningKey):
    """One of each attack, cycled, each stamped now and valid one second ahead."""
    kinds = []

    def unsigned_v1(t):  # the experiment of the issue, verbatim: the old, unsigned schema
        return msgpack.packb({"schema": "plcsafe/Permit@1", "stamp_ns": t, "seq": t, "robot": ROBOT, "allowed": True,
                              "reason": "rogue", "valid_until_ns": t + 10**9}, use_bin_type=True)

    def zero_signature(t):  # today's schema, the arbiter's key id, no valid signature
        return msgpack.packb({"schema": "plcsafe/Permit@2", "stamp_ns": t, "seq": t, "robot": ROBOT, "allowed": True,
                              "reason": "rogue", "valid_until_ns": t + 10**9, "key_id": arbiter_key_id, "signature": bytes(64)},
                             use_bin_type=True)

    def own_key(t):
        return encode(sign_permit(rogue, cell, stamp_ns=t, seq=t, robot=ROBOT, allowed=True, reason="rogue", valid_until_ns=t + 10**9))

    def altered(t):  # a genuine stop permit turned into a go permit, validity stretched
        return encode(captured.model_copy(update={"allowed": True, "valid_until_ns": t + 10**9, "reason": "rogue"}))

    def replayed(t):  # a genuine permit, sent again
        return encode(captured)

    def garbage(t):
        return b"\x93\x01\x02" + t.to_bytes(8, "little")

    kinds = [unsigned_v1, zero_signature, own_key, altered, replayed, garbage]
    return kinds


def test_a_rogue_client_cannot_move_a_robot_or_reset_a_stop(tmp_path):
    keydir = make_keys(tmp_path)
    path = cell_file(tmp_path, keys_dir=keydir.path)
    cell = load_cell(path)
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    zflags = ["--connect", endpoint, "--no-multicast-scouting"]
    procs: dict[str, subprocess.Popen] = {}
    logs = {name: tmp_path / f"{name}.log" for name in ("router", "sim", "arbiter")}
    try:
        procs["router"] = _start(["router", "--listen", endpoint, "--no-multicast-scouting", "--log-level", "WARNING"], logs["router"])
        assert wait_until(lambda: _port_open(port) or procs["router"].poll() is not None, 20), logs["router"].read_text()
        procs["sim"] = _start(["sim", "--cell", path, "--scenario", "empty", *zflags], logs["sim"])
        procs["arbiter"] = _start(["arbiter", "--cell", path, "--incident-log", str(tmp_path / "inc.jsonl"), "--log-level", "WARNING", *zflags], logs["arbiter"])
        with zenoh.open(zenoh_config(loopback(port))) as session:  # the rogue: a plain client
            watch = Watch(session, cell.keys)
            assert wait_for_liveliness(session, cell.keys.alive("testbed_sim", "main"), 30.0), logs["sim"].read_text()
            assert wait_for_liveliness(session, cell.keys.alive("stop_arbiter", "main"), 30.0), logs["arbiter"].read_text()
            assert wait_until(lambda: watch.genuine and watch.modes, 10), (logs["arbiter"].read_text(), logs["sim"].read_text())
            with watch.lock:
                captured = watch.genuine[-1]
                before = list(watch.modes)
            assert not captured.allowed and captured.key_id == keydir.current().key_id  # no sensor: held stopped
            assert set(before) == {"stopped"}

            rogue = SigningKey.generate()
            attacks = rogue_payloads(cell.name, captured.key_id, captured, rogue)
            own = session.declare_publisher(cell.keys.permit(ROBOT), **SAFETY)
            other = session.declare_publisher(cell.keys.permit("gp4-a2"), **SAFETY)
            sent = 0
            period = 1.0 / RATE_HZ
            start = time.monotonic()
            while time.monotonic() - start < FLOOD_S:
                t = time.time_ns()
                own.put(attacks[sent % len(attacks)](t))
                if sent % 10 == 0:  # a valid-looking permit for gp4-a1 on gp4-a2's key
                    other.put(encode(sign_permit(rogue, cell.name, stamp_ns=t, seq=t, robot=ROBOT, allowed=True, reason="rogue", valid_until_ns=t + 10**9)))
                sent += 1
                time.sleep(max(0.0, start + sent * period - time.monotonic()))
            # the rogue's reset, signed with its own key, claiming a real operator's name
            keydir.issue_operator_key("alice")
            session.put(cell.keys.arbiter_reset, encode(sign_reset(rogue, cell.name, robot=ROBOT, operator="alice", stamp_ns=time.time_ns())), **SAFETY)
            assert wait_until(lambda: watch.replies, 5)
            n = len(before)
            assert wait_until(lambda: len(watch.modes) > n + 3, 5)  # statuses kept coming after the flood
            with watch.lock:
                during = watch.modes[n:]
                reply = watch.replies[-1]
            assert set(during) == {"stopped"}, during
            assert not reply.accepted and "not authenticated" in reply.reason
            assert sent >= RATE_HZ * FLOOD_S * 0.5
            assert all(p.poll() is None for p in procs.values()), {k: p.poll() for k, p in procs.items()}
            watch.close()
        _stop(procs["sim"])
        text = logs["sim"].read_text()
        counts = re.search(r"permit messages rejected (\{.*\})", text)
        assert counts, text
        for reason in ("undecodable", "unknown_key", "bad_signature", "not_newer", "other_robot"):
            assert f"'{reason}'" in counts.group(1), counts.group(1)
    finally:
        for name in ("arbiter", "sim", "router"):
            _stop(procs.get(name))
