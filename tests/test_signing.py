"""Signed permits and resets: the verifier a robot bridge calls, the reset check, key files and
rotation, and the ``plcsafe keys`` command. No network."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import ConfigError
from common.messages import Permit, decode, encode
from common.signing import (
    KeyDir,
    Keyring,
    PermitVerifier,
    ResetVerifier,
    SigningKey,
    ensure_dev_keys,
    next_seq,
    permit_bytes,
    reset_bytes,
    sign_permit,
    sign_reset,
)

ROOT = Path(__file__).resolve().parents[1]
CELL = "testbed"
T = 1_800_000_000_000_000_000
MS = 1_000_000
KEY = SigningKey.generate()


def permit(key: SigningKey = KEY, *, robot="gp4-a1", seq=T, allowed=True, valid_ns=60 * MS, cell=CELL, stamp=T) -> Permit:
    return sign_permit(key, cell, stamp_ns=stamp, seq=seq, robot=robot, allowed=allowed, reason="running", valid_until_ns=stamp + valid_ns)


def verifier(trusted=None, robot="gp4-a1") -> PermitVerifier:
    return PermitVerifier(CELL, robot, trusted if trusted is not None else KEY.keyring())


# --------------------------------------------------------------------------- permits


def test_a_fresh_signed_permit_is_accepted_and_obeyed():
    v = verifier()
    verdict = v.accept(permit(), T)
    assert verdict.allowed and verdict.valid_until_ns == T + 60 * MS and not verdict.refused
    stop = v.accept(permit(seq=T + 1, allowed=False), T)
    assert not stop.allowed and not stop.refused  # an accepted stop permit: stop, not a refusal
    assert v.accepted == 2 and not v.refused


def test_the_raw_payload_is_checked_too():
    v = verifier()
    assert v.accept(encode(permit()), T).allowed
    assert v.accept(b"\x00garbage", T).refused == "undecodable"
    assert v.refused["undecodable"] == 1


def test_replayed_and_older_permits_are_refused():
    v = verifier()
    first, second = permit(seq=T + 10), permit(seq=T + 20)
    assert v.accept(first, T).allowed and v.accept(second, T).allowed
    assert v.accept(second, T).refused == "not_newer"  # the same permit again
    assert v.accept(first, T).refused == "not_newer"  # an older one, still unexpired
    assert v.refused["not_newer"] == 2 and v.last_seq == T + 20


def test_a_permit_for_another_robot_is_refused():
    v = verifier()
    assert v.accept(permit(robot="gp4-a2"), T).refused == "other_robot"
    # even re-labelled: the signature covers the robot
    relabelled = permit(robot="gp4-a2").model_copy(update={"robot": "gp4-a1"})
    assert v.accept(relabelled, T).refused == "bad_signature"


def test_forged_permits_are_refused():
    v = verifier()
    rogue = SigningKey.generate()
    assert v.accept(permit(rogue), T).refused == "unknown_key"
    # a rogue signature under the trusted key id
    spoofed = permit(rogue).model_copy(update={"key_id": KEY.key_id})
    assert v.accept(spoofed, T).refused == "bad_signature"
    # a genuine stop permit turned into a go permit
    flipped = permit(allowed=False).model_copy(update={"allowed": True})
    assert v.accept(flipped, T).refused == "bad_signature"
    # a longer validity
    stretched = permit().model_copy(update={"valid_until_ns": T + 10**12})
    assert v.accept(stretched, T).refused == "bad_signature"
    # a permit of another cell under the same key
    assert v.accept(permit(cell="other"), T).refused == "bad_signature"
    assert v.accepted == 0 and v.last_seq == -1  # nothing refused moved the sequence on


def test_an_expired_permit_is_refused():
    v = verifier()
    assert v.accept(permit(valid_ns=60 * MS), T + 60 * MS).refused == "expired"
    assert v.accept(permit(seq=T + 1, valid_ns=60 * MS), T + 60 * MS - 1).allowed


def test_a_forged_permit_with_a_huge_seq_does_not_lock_out_the_genuine_ones():
    v = verifier()
    forged = permit(seq=2**63).model_copy(update={"signature": bytes(64)})
    assert v.accept(forged, T).refused == "bad_signature"
    assert v.accept(permit(seq=T + 1), T).allowed


def test_not_a_permit_is_refused():
    from common.messages import RobotStatus

    v = verifier()
    status = RobotStatus(stamp_ns=T, seq=0, robot="gp4-a1", mode="moving", speed_mps=0.0)
    assert v.accept(status, T).refused == "not_a_permit"
    assert v.accept(encode(status), T).refused == "not_a_permit"


@settings(max_examples=60, deadline=None)
@given(field=st.sampled_from(["robot", "allowed", "valid_until_ns", "seq", "key_id", "signature"]), data=st.data())
def test_any_change_of_a_signed_field_is_refused(field, data):
    genuine = permit(allowed=data.draw(st.booleans()))
    value = getattr(genuine, field)
    if field == "robot":
        new = data.draw(st.sampled_from(["gp4-a2", "gp4-b1", "gp4-a1x"]))
    elif field == "allowed":
        new = not value
    elif field in ("valid_until_ns", "seq"):
        new = data.draw(st.integers(0, 2**63).filter(lambda x: x != value))
    elif field == "key_id":
        new = data.draw(st.text("0123456789abcdef", min_size=16, max_size=16).filter(lambda x: x != value))
    else:
        new = data.draw(st.binary(min_size=64, max_size=64).filter(lambda x: x != value))
    tampered = decode(encode(genuine.model_copy(update={field: new})))
    verdict = verifier().accept(tampered, T)
    assert verdict.refused and not verdict.allowed


@given(a=st.text(max_size=8), b=st.text(max_size=8), c=st.text(max_size=8), d=st.text(max_size=8))
def test_the_signed_bytes_are_unambiguous(a, b, c, d):
    """Two different (cell, robot) pairs never give the same bytes (length-prefixed fields)."""
    if (a, b) != (c, d):
        assert permit_bytes(a, b, True, 1, 2, "k") != permit_bytes(c, d, True, 1, 2, "k")
    assert permit_bytes(a, b, True, 1, 2, "k") != reset_bytes(a, b, "", 1, 2, "k")


def test_seq_grows_across_a_restart_and_when_the_clock_stands_still():
    assert next_seq(0, T) == T
    assert next_seq(T, T) == T + 1
    assert next_seq(T + 5, T) == T + 6  # clock stepped back: still grows
    v = verifier()
    assert v.accept(permit(seq=next_seq(0, T)), T).allowed
    # a restarted arbiter starts from the wall clock again, later than any seq it used
    assert v.accept(permit(seq=next_seq(0, T + 20 * MS), stamp=T + 20 * MS), T + 20 * MS).allowed


# --------------------------------------------------------------------------- resets


def test_a_reset_is_accepted_only_from_the_named_operators_key_once():
    alice, bob = SigningKey.generate(), SigningKey.generate()
    trusted = Keyring({alice.key_id: ("alice", alice.public_key), bob.key_id: ("bob", bob.public_key)})
    rv = ResetVerifier(CELL, trusted)
    req = sign_reset(alice, CELL, robot="gp4-a1", operator="alice", stamp_ns=T)
    assert rv.check(req, T) == ""
    assert rv.check(req, T).startswith("not_newer")  # replayed
    assert rv.check(sign_reset(bob, CELL, robot="gp4-a1", operator="alice", stamp_ns=T + 1), T).startswith("wrong_operator")
    assert rv.check(sign_reset(SigningKey.generate(), CELL, robot="gp4-a1", operator="alice", stamp_ns=T + 2), T).startswith("unknown_key")
    other = sign_reset(alice, CELL, robot="gp4-a2", operator="alice", stamp_ns=T + 3).model_copy(update={"robot": "gp4-a1"})
    assert rv.check(other, T).startswith("bad_signature")
    assert rv.check(sign_reset(alice, CELL, robot="gp4-a1", operator="alice", stamp_ns=T - 11 * 10**9), T).startswith("stale")
    assert rv.check(sign_reset(alice, CELL, robot="gp4-a1", operator="alice", stamp_ns=T + 4), T) == ""
    assert sum(rv.refused.values()) == 5


# --------------------------------------------------------------------------- key files and rotation


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_keydir_files_and_modes(tmp_path):
    kd = KeyDir(tmp_path / "keys")
    key = kd.issue_permit_key()
    assert (kd.permit_dir / f"{key.key_id}.key").stat().st_mode & 0o777 == 0o600
    assert kd.current().key_id == key.key_id  # the only private key, no 'active' needed
    second = kd.issue_permit_key()
    with pytest.raises(ConfigError, match="active"):
        KeyDir(kd.path).current()  # two keys and no 'active': the arbiter will not guess
    kd.activate(second.key_id)
    assert KeyDir(kd.path).current().key_id == second.key_id
    with pytest.raises(ConfigError):
        kd.activate("0" * 16)
    # a key file claiming another key's id is refused
    os.rename(kd.permit_dir / f"{key.key_id}.key", kd.permit_dir / "00000000000000ff.key")
    (kd.permit_dir / "active").write_text("00000000000000ff\n")
    with pytest.raises(ConfigError, match="named after its key id"):
        KeyDir(kd.path).current()


def test_rotation_while_running_switches_signer_and_verifier_without_a_gap(tmp_path):
    """The documented procedure: issue, install the public key, activate, revoke the old one.
    A robot side following the directory accepts every permit throughout; the old key's
    permits are refused once it is revoked."""
    clock = FakeClock()
    arbiter_side = KeyDir(tmp_path / "keys", clock=clock)
    old = arbiter_side.issue_permit_key()
    arbiter_side.activate(old.key_id)
    robot_side = KeyDir(tmp_path / "keys", clock=clock)  # (on a real cell: a copy of the .pub files)
    v = PermitVerifier(CELL, "gp4-a1", robot_side.permit_keys())
    seq = T

    def beat() -> tuple[str, str]:
        nonlocal seq
        seq += 1
        signer = arbiter_side.current()
        return signer.key_id, v.accept(permit(signer, seq=seq), T).refused

    assert beat() == (old.key_id, "")
    new = arbiter_side.issue_permit_key()  # step 1: a new key, installed beside the old one
    assert beat() == (old.key_id, "")
    arbiter_side.activate(new.key_id)  # step 2: the arbiter switches (no restart)
    clock.t += 1.0
    assert beat() == (new.key_id, "")  # the robot side picks up the new key at once
    old_permit = permit(old, seq=seq + 100)
    arbiter_side.revoke_permit_key(old.key_id)  # step 3: the old key goes
    clock.t += 1.0
    assert beat() == (new.key_id, "")
    assert v.accept(old_permit, T).refused == "unknown_key"
    with pytest.raises(ConfigError, match="activate the new key"):
        arbiter_side.revoke_permit_key(new.key_id)  # never the key in use


def test_a_half_written_key_file_keeps_the_previous_trust_set(tmp_path):
    clock = FakeClock()
    kd = KeyDir(tmp_path / "keys", clock=clock)
    key = kd.issue_permit_key()
    (kd.permit_dir / "broken.pub").write_text("-----BEGIN PUBLIC KEY-----\nAAAA")
    clock.t += 1.0
    assert kd.get(key.key_id) is not None


def test_dev_keys_are_made_once(tmp_path):
    said: list[str] = []
    first = ensure_dev_keys(tmp_path / "dev", said.append)
    second = ensure_dev_keys(tmp_path / "dev", said.append)
    assert first.current().key_id == second.current().key_id
    assert len(said) == 1 and "development" in said[0]


def test_a_real_cell_without_keys_is_a_config_error(tmp_path):
    from common.config import load_cell
    from common.signing import cell_keys_dir

    text = load_cell("testbed").path.read_text().replace("simulated = true", "simulated = false")
    path = tmp_path / "real.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="signing.keys_dir"):
        cell_keys_dir(load_cell(path))
    path.write_text(text + '\n[signing]\nkeys_dir = "keys"\n')
    assert cell_keys_dir(load_cell(path)) == (tmp_path / "keys", False)


# --------------------------------------------------------------------------- plcsafe keys


def _keys(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plcsafe", "keys", *args], cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_keys_command_init_issue_activate_revoke(tmp_path):
    d = str(tmp_path / "k")
    out = _keys("--dir", d, "init")
    assert out.returncode == 0, out.stderr
    first = KeyDir(d).current().key_id
    assert _keys("--dir", d, "init").returncode == 2  # never overwrites
    out = _keys("--dir", d, "issue", "permit")
    second = next(k for k in KeyDir(d).permit_key_ids if k != first)
    assert out.returncode == 0 and f"plcsafe keys activate {second}" in out.stdout
    assert _keys("--dir", d, "revoke", "permit", first).returncode == 2  # still active
    assert _keys("--dir", d, "activate", second).returncode == 0
    assert _keys("--dir", d, "revoke", "permit", first).returncode == 0
    assert _keys("--dir", d, "issue", "operator", "Ann Lee").returncode == 0
    listing = _keys("--dir", d, "list")
    assert listing.returncode == 0 and f"{second}  active" in listing.stdout and "Ann Lee" in listing.stdout
    assert first not in listing.stdout
