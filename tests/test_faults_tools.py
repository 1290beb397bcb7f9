"""The fault bench's forged permits (lab.faults.tools.forged_payloads) against the robot side's
own check (common.signing.PermitVerifier): each kind is refused, for its own reason."""

from __future__ import annotations

import time

from common.messages import encode
from common.signing import Keyring, PermitVerifier, SigningKey, sign_permit
from lab.faults.tools import forged_payloads

ROBOT = "gp4-a1"


def test_every_forgery_is_refused_for_its_own_reason_and_the_robot_never_gets_a_go():
    arbiter = SigningKey.generate()
    verifier = PermitVerifier("testbed", ROBOT, arbiter.keyring())
    now = time.time_ns()
    genuine = sign_permit(arbiter, "testbed", stamp_ns=now, seq=now, robot=ROBOT, allowed=True, reason="running", valid_until_ns=now + 60_000_000)
    assert verifier.accept(encode(genuine), now).allowed  # the robot moved on this one: the flood replays it
    kinds = forged_payloads(ROBOT, "testbed", encode(genuine), now, variants=3)
    expected = {"unsigned": "undecodable", "zero_signature": "bad_signature", "own_key": "unknown_key", "replayed": "not_newer", "altered": "bad_signature"}
    assert set(kinds) == set(expected)
    for kind, payloads in kinds.items():
        assert len(payloads) == 3
        for payload in payloads:
            verdict = verifier.accept(payload, now + 1_000_000)
            assert not verdict.allowed and verdict.refused == expected[kind], (kind, verdict)
    assert verifier.accepted == 1


def test_without_a_genuine_permit_only_the_kinds_that_need_none():
    kinds = forged_payloads(ROBOT, "testbed", None, time.time_ns(), variants=2)
    assert set(kinds) == {"unsigned", "zero_signature", "own_key"}
    verifier = PermitVerifier("testbed", ROBOT, Keyring())
    assert all(not verifier.accept(p, time.time_ns()).allowed for ps in kinds.values() for p in ps)
