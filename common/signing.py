"""Signed permits and resets: what is signed, how it is signed, and how a receiver checks it.

Every Permit is signed by the stop arbiter and every ResetRequest by the operator who sends it
(Ed25519: signed and verified by libsodium through PyNaCl, which verifies in about half the
time OpenSSL takes; key files are read and written with ``cryptography``). The signature covers fixed, length-prefixed bytes (:func:`permit_bytes`,
:func:`reset_bytes`), never the msgpack encoding, so a robot bridge in any language can rebuild
them. A receiver accepts a permit only when it names its own robot, carries a trusted key id,
verifies, has a sequence newer than the last one it accepted and has not expired:
:class:`PermitVerifier` does exactly that and counts what it refuses, by reason. Any refusal
must be treated as "no permit": stop.

Key files (PEM, see docs/security.md) live in a keys directory::

    <keys>/permit/<key_id>.key     the arbiter's private key (PKCS#8, mode 0600, arbiter host only)
    <keys>/permit/<key_id>.pub     its public key (SubjectPublicKeyInfo): every robot side trusts
                                   every .pub file here
    <keys>/permit/active           the key id the arbiter signs with (one line)
    <keys>/operators/<name>.pub    an operator's public key; the arbiter trusts these for resets
    <keys>/operators/<name>.key    that operator's private key (on the operator's machine only)

A key id is the first 16 hex digits of the SHA-256 of the raw 32-byte public key: it names
the key, so a file cannot claim another key's id. :class:`KeyDir` rereads the directory when it
changes (checked at most once a second), so keys are added, switched and revoked while the
cell runs. This module never imports zenoh.
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import re
import struct
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Optional, Protocol
from urllib.parse import quote, unquote

import nacl.signing
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from nacl.exceptions import BadSignatureError

from common.errors import ConfigError, DecodeError
from common.messages import Permit, ResetRequest, decode

log = logging.getLogger("plcsafe.signing")

__all__ = [
    "PERMIT_CONTEXT",
    "RESET_CONTEXT",
    "REFUSALS",
    "RESET_MAX_AGE_S",
    "SigningKey",
    "Trusted",
    "Keyring",
    "KeyDir",
    "PermitVerifier",
    "Verdict",
    "ResetVerifier",
    "load_public_key",
    "verify_key",
    "key_id_of",
    "permit_bytes",
    "reset_bytes",
    "sign_permit",
    "sign_reset",
    "next_seq",
    "cell_keys_dir",
    "ensure_dev_keys",
    "open_cell_keys",
]

# Domain separation: a signature over one kind of message never verifies as another.
PERMIT_CONTEXT = b"plcsafe/Permit@2\x00"
RESET_CONTEXT = b"plcsafe/ResetRequest@2\x00"

# Why a permit was refused (PermitVerifier.refused counts these).
REFUSALS = ("undecodable", "not_a_permit", "other_robot", "unknown_key", "bad_signature", "not_newer", "expired")

# A reset request older (or further in the future) than this at the arbiter is refused.
RESET_MAX_AGE_S = 10.0

# How often a KeyDir looks at its files for added, switched or removed keys.
REFRESH_S = 1.0

_KEY_ID = re.compile(r"^[0-9a-f]{16}$")
_DEV_DIR = Path("run") / "keys"


# --------------------------------------------------------------------------- canonical bytes


def _text(value: str) -> bytes:
    raw = value.encode("utf-8")
    if len(raw) > 0xFFFF:
        raise ValueError(f"text field of {len(raw)} bytes cannot be signed (max 65535)")
    return struct.pack(">H", len(raw)) + raw


def permit_bytes(cell: str, robot: str, allowed: bool, valid_until_ns: int, seq: int, key_id: str) -> bytes:
    """The bytes a permit's signature covers::

        "plcsafe/Permit@2\\0" | str cell | str robot | u8 allowed | u64 valid_until_ns | u64 seq | str key_id

    with ``str`` = u16 big-endian byte length + UTF-8, integers big-endian. ``reason`` and
    ``stamp_ns`` are not signed: they are for people, and a bridge must never act on them."""
    return b"".join((PERMIT_CONTEXT, _text(cell), _text(robot), struct.pack(">BQQ", bool(allowed), valid_until_ns, seq), _text(key_id)))


def reset_bytes(cell: str, robot: str, operator: str, stamp_ns: int, seq: int, key_id: str) -> bytes:
    """The bytes a reset request's signature covers::

        "plcsafe/ResetRequest@2\\0" | str cell | str robot | str operator | u64 stamp_ns | u64 seq | str key_id
    """
    return b"".join((RESET_CONTEXT, _text(cell), _text(robot), _text(operator), struct.pack(">QQ", stamp_ns, seq), _text(key_id)))


def next_seq(last_seq: int, now_ns: int) -> int:
    """A permit sequence that grows across restarts: the wall clock in ns, or last + 1 when
    the clock has not moved on (or stepped back). A restarted arbiter thus never reuses a
    sequence its robots already accepted, as long as the clock did not step back across the
    restart (if it did, its permits are refused as not newer until the clock catches up: stop)."""
    return max(last_seq + 1, now_ns)


# --------------------------------------------------------------------------- keys


def key_id_of(public_key: Ed25519PublicKey) -> str:
    """16 hex digits naming a public key: the start of SHA-256 over its raw 32 bytes."""
    return hashlib.sha256(_raw_public(public_key)).hexdigest()[:16]


def _raw_public(public_key: Ed25519PublicKey) -> bytes:
    return public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def verify_key(public_key: Ed25519PublicKey | nacl.signing.VerifyKey) -> nacl.signing.VerifyKey:
    """The libsodium verifier of a public key (trust sets hold these, made once per key)."""
    if isinstance(public_key, nacl.signing.VerifyKey):
        return public_key
    return nacl.signing.VerifyKey(_raw_public(public_key))


@dataclass(frozen=True)
class SigningKey:
    """An Ed25519 private key and its key id."""

    private_key: Ed25519PrivateKey
    key_id: str
    _signer: nacl.signing.SigningKey = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        seed = self.private_key.private_bytes(serialization.Encoding.Raw, serialization.PrivateFormat.Raw, serialization.NoEncryption())
        object.__setattr__(self, "_signer", nacl.signing.SigningKey(seed))

    @classmethod
    def generate(cls) -> "SigningKey":
        """A fresh key (in memory: nobody trusts it until its public key is installed)."""
        key = Ed25519PrivateKey.generate()
        return cls(key, key_id_of(key.public_key()))

    @classmethod
    def load(cls, path: Path) -> "SigningKey":
        """Read a PKCS#8 PEM private key file. Raises ConfigError when it is not an Ed25519 key."""
        try:
            key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
        except (OSError, ValueError, TypeError) as exc:
            raise ConfigError(path, "<file>", "<key>", f"a readable, unencrypted PKCS#8 PEM Ed25519 private key ({exc})") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise ConfigError(path, "<file>", type(key).__name__, "an Ed25519 private key")
        return cls(key, key_id_of(key.public_key()))

    @property
    def public_key(self) -> Ed25519PublicKey:
        return self.private_key.public_key()

    def sign(self, data: bytes) -> bytes:
        """The 64-byte Ed25519 signature of data."""
        return self._signer.sign(data).signature

    def current(self) -> "SigningKey":
        """The key to sign with now (a fixed key is always itself; see KeyDir.current)."""
        return self

    def keyring(self, owner: str = "") -> "Keyring":
        """A keyring trusting only this key (for lockstep runs and tests)."""
        return Keyring({self.key_id: (owner, verify_key(self.public_key))})

    def write(self, directory: Path, stem: str) -> tuple[Path, Path]:
        """Write ``<stem>.key`` (0600) and ``<stem>.pub`` into directory; never overwrites."""
        directory.mkdir(parents=True, exist_ok=True)
        priv = self.private_key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
        pub = self.public_key.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
        key_path, pub_path = directory / f"{stem}.key", directory / f"{stem}.pub"
        _write_new(key_path, priv, 0o600)
        _write_new(pub_path, pub, 0o644)
        return key_path, pub_path


def _write_new(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)


def load_public_key(path: Path) -> Ed25519PublicKey:
    """Read a SubjectPublicKeyInfo PEM public key file (ConfigError if it is not Ed25519)."""
    try:
        key = serialization.load_pem_public_key(Path(path).read_bytes())
    except (OSError, ValueError, TypeError) as exc:
        raise ConfigError(path, "<file>", "<key>", f"a readable PEM Ed25519 public key ({exc})") from None
    if not isinstance(key, Ed25519PublicKey):
        raise ConfigError(path, "<file>", type(key).__name__, "an Ed25519 public key")
    return key


PublicKey = Ed25519PublicKey | nacl.signing.VerifyKey


class Trusted(Protocol):
    """What a verifier asks of its trust set: the owner and public key of a key id, or None."""

    def get(self, key_id: str) -> Optional[tuple[str, PublicKey]]: ...


@dataclass(frozen=True)
class Keyring:
    """An immutable trust set: key id -> (owner name, public key, best as a libsodium
    VerifyKey: see :func:`verify_key`). Owner is the operator's name for operator keys and ''
    for permit keys."""

    keys: Mapping[str, tuple[str, PublicKey]] = field(default_factory=dict)

    def get(self, key_id: str) -> Optional[tuple[str, PublicKey]]:
        return self.keys.get(key_id)

    def __len__(self) -> int:
        return len(self.keys)

    @classmethod
    def from_files(cls, paths: list[Path], *, named: bool) -> "Keyring":
        """Public key files; with ``named``, each file's stem (percent-decoded) is its owner."""
        keys = {}
        for p in sorted(paths):
            pub = load_public_key(p)
            keys[key_id_of(pub)] = (unquote(p.stem) if named else "", verify_key(pub))
        return cls(keys)


class KeyDir:
    """A cell's keys directory (layout in the module docstring), reread when it changes.

    ``permit_keys()`` and ``operator_keys()`` are live trust sets for the verifiers;
    ``current()`` is the arbiter's signing key: the one ``permit/active`` names, or the only
    private key when there is no ``active`` file. A change of files takes effect within
    ``refresh_s`` (one ``stat`` per file per refresh). A file that cannot be read keeps the
    previous trust set and is logged (a half-copied key never empties the set)."""

    def __init__(self, path: str | Path, *, refresh_s: float = REFRESH_S, clock: Callable[[], float] = time.monotonic):
        self.path = Path(path)
        self.permit_dir = self.path / "permit"
        self.operators_dir = self.path / "operators"
        self.refresh_s = refresh_s
        self._clock = clock
        self._checked = -float("inf")
        self._stamp: Optional[tuple] = None
        self._looked = -float("inf")
        self._permit = Keyring()
        self._operators = Keyring()
        self._signing: Optional[SigningKey] = None
        self._signing_error: Optional[ConfigError] = None
        self.refresh(force=True)

    # -- state of the files ------------------------------------------------------------------

    def _files_stamp(self) -> tuple:
        entries = []
        for d in (self.permit_dir, self.operators_dir):
            try:
                names = sorted(os.listdir(d))
            except FileNotFoundError:
                continue
            for name in names:
                try:
                    st = os.stat(d / name)
                except FileNotFoundError:
                    continue
                entries.append((d.name, name, st.st_mtime_ns, st.st_size))
        return tuple(entries)

    def refresh(self, *, force: bool = False) -> bool:
        """Reread the keys if a file changed (looked at most once per refresh_s unless forced).
        Returns whether the keys were reloaded."""
        now = self._clock()
        if not force and now - self._checked < self.refresh_s:
            return False
        self._checked = now
        stamp = self._files_stamp()
        if stamp == self._stamp:
            return False
        try:
            permit = Keyring.from_files(list(self.permit_dir.glob("*.pub")), named=False)
            operators = Keyring.from_files(list(self.operators_dir.glob("*.pub")), named=True)
        except ConfigError as exc:
            log.error("keys %s: %s; keeping the keys loaded before", self.path, exc)
            return False
        self._stamp = stamp
        if set(permit.keys) != set(self._permit.keys) or set(operators.keys) != set(self._operators.keys):
            log.info("keys %s: permit keys %s, operator keys %s", self.path, sorted(permit.keys),
                     sorted(f"{name}:{kid}" for kid, (name, _) in operators.keys.items()))
        self._permit, self._operators = permit, operators
        try:
            signing = self._load_signing()
            if self._signing is None or signing.key_id != self._signing.key_id:
                log.info("keys %s: signing permits with key %s", self.path, signing.key_id)
            self._signing, self._signing_error = signing, None
        except ConfigError as exc:
            if self._signing is not None:  # keep signing with the key that worked, and say why
                log.error("keys %s: %s; still signing with key %s", self.path, exc, self._signing.key_id)
            self._signing_error = exc  # a robot side has no private key: fine until current()
        return True

    def _load_signing(self) -> SigningKey:
        active = self.permit_dir / "active"
        if active.exists():
            kid = active.read_text().strip()
            if not _KEY_ID.match(kid):
                raise ConfigError(active, "<file>", kid, "a key id: 16 lowercase hex digits")
            path = self.permit_dir / f"{kid}.key"
            if not path.exists():
                raise ConfigError(active, "<file>", kid, f"the id of a private key in {self.permit_dir} (no {path.name})")
        else:
            keys = sorted(self.permit_dir.glob("*.key"))
            if len(keys) != 1:
                raise ConfigError(self.permit_dir, "active", "<missing>",
                                  f"exactly one private key, or an 'active' file naming one (found {len(keys)}); see 'plcsafe keys activate'")
            path = keys[0]
        key = SigningKey.load(path)
        if path.stem != key.key_id:
            raise ConfigError(path, "<file>", path.stem, f"the file named after its key id {key.key_id}")
        if self._permit.get(key.key_id) is None:
            raise ConfigError(path, "<file>", key.key_id, f"its public key {key.key_id}.pub beside it")
        return key

    # -- what the services use ---------------------------------------------------------------

    def current(self) -> SigningKey:
        """The arbiter's signing key now. Raises ConfigError when there is none usable."""
        self.refresh()
        if self._signing is None:
            raise self._signing_error or ConfigError(self.permit_dir, "<dir>", "<empty>", "a private permit key; run 'plcsafe keys init'")
        return self._signing

    def _lookup(self, ring: str, key_id: str) -> Optional[tuple[str, PublicKey]]:
        self.refresh()
        entry = getattr(self, ring).get(key_id)
        if entry is None:  # a key just installed is seen at once (looked for at most 10 times a second)
            now = self._clock()
            if now - self._looked >= 0.1:
                self._looked = now
                self.refresh(force=True)
                entry = getattr(self, ring).get(key_id)
        return entry

    def get(self, key_id: str) -> Optional[tuple[str, PublicKey]]:
        """Trusted permit key (the robot side's trust set)."""
        return self._lookup("_permit", key_id)

    def permit_keys(self) -> "KeyDir":
        """The live trust set of permit keys (this object: ``get`` looks up permit keys)."""
        return self

    def operator_keys(self) -> "_Operators":
        """The live trust set of operator keys."""
        return _Operators(self)

    @property
    def permit_key_ids(self) -> list[str]:
        self.refresh()
        return sorted(self._permit.keys)

    @property
    def operators(self) -> dict[str, str]:
        """key id -> operator name."""
        self.refresh()
        return {kid: name for kid, (name, _) in self._operators.keys.items()}

    # -- management (plcsafe keys) -----------------------------------------------------------

    def issue_permit_key(self) -> SigningKey:
        """A new permit key pair in permit/ (not active until :meth:`activate`, unless it is the first)."""
        key = SigningKey.generate()
        key.write(self.permit_dir, key.key_id)
        self.refresh(force=True)
        return key

    def activate(self, key_id: str) -> None:
        """Make the arbiter sign with key_id (atomically replaces permit/active)."""
        if not _KEY_ID.match(key_id) or not (self.permit_dir / f"{key_id}.key").exists():
            raise ConfigError(self.permit_dir, "active", key_id, f"the id of a private key in {self.permit_dir}")
        fd, tmp = tempfile.mkstemp(dir=self.permit_dir, prefix=".active.")
        with os.fdopen(fd, "w") as f:
            f.write(key_id + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.permit_dir / "active")
        self.refresh(force=True)

    def revoke_permit_key(self, key_id: str) -> list[Path]:
        """Remove a permit key pair; refuses to remove the active key. Returns the files removed."""
        if self._signing is not None and self._signing.key_id == key_id:
            raise ConfigError(self.permit_dir, "active", key_id, "another key: activate the new key before revoking the one in use")
        removed = [p for p in (self.permit_dir / f"{key_id}.key", self.permit_dir / f"{key_id}.pub") if p.exists()]
        if not removed:
            raise ConfigError(self.permit_dir, "key_id", key_id, f"one of {self.permit_key_ids}")
        for p in removed:
            p.unlink()
        self.refresh(force=True)
        return removed

    def operator_stem(self, name: str) -> str:
        return quote(name, safe="")

    def issue_operator_key(self, name: str) -> tuple[SigningKey, Path]:
        """A new key pair for an operator; fails if the operator already has one."""
        if not name.strip():
            raise ValueError("operator name must not be empty")
        key = SigningKey.generate()
        key_path, _ = key.write(self.operators_dir, self.operator_stem(name))
        self.refresh(force=True)
        return key, key_path

    def operator_key_path(self, name: str) -> Path:
        return self.operators_dir / f"{self.operator_stem(name)}.key"

    def revoke_operator(self, name: str) -> list[Path]:
        removed = [p for p in (self.operator_key_path(name), self.operators_dir / f"{self.operator_stem(name)}.pub") if p.exists()]
        if not removed:
            raise ConfigError(self.operators_dir, "operator", name, f"one of {sorted(set(self.operators.values()))}")
        for p in removed:
            p.unlink()
        self.refresh(force=True)
        return removed


@dataclass(frozen=True)
class _Operators:
    keydir: KeyDir

    def get(self, key_id: str) -> Optional[tuple[str, PublicKey]]:
        return self.keydir._lookup("_operators", key_id)


def cell_keys_dir(cell) -> tuple[Path, bool]:
    """(keys directory, whether it is a development directory) of a cell.

    ``signing.keys_dir`` when the cell sets it (relative to the cell file); otherwise, for a
    simulated cell only, ``run/keys`` under the working directory, created with dev keys by
    :func:`ensure_dev_keys`. A real cell without ``signing.keys_dir`` is a ConfigError."""
    configured = cell.doc.signing.keys_dir
    if configured:
        p = Path(configured)
        return (p if p.is_absolute() else (cell.path.parent / p).resolve()), False
    if not cell.simulated:
        raise ConfigError(cell.path, "signing.keys_dir", "<missing>",
                          "the directory of the cell's signing keys (a cell that is not simulated never runs on development keys); see docs/security.md")
    return _DEV_DIR.resolve(), True


def ensure_dev_keys(path: Path, announce: Callable[[str], None] = print) -> KeyDir:
    """A development keys directory with a permit key, made once even when several services
    start together (an exclusive lock serialises them). Says so through ``announce``."""
    path.mkdir(parents=True, exist_ok=True)
    with open(path / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        permit_dir = path / "permit"
        if not any(permit_dir.glob("*.key")):
            key = SigningKey.generate()
            key.write(permit_dir, key.key_id)
            announce(f"plcsafe: no signing keys configured; generated development permit key {key.key_id} in {permit_dir} "
                     "(set signing.keys_dir and run 'plcsafe keys init' for a real cell)")
        return KeyDir(path)


def open_cell_keys(cell, announce: Callable[[str], None] = print) -> KeyDir:
    """The cell's KeyDir, with development keys made when the cell configures none."""
    path, dev = cell_keys_dir(cell)
    if dev:
        return ensure_dev_keys(path, announce)
    if not path.is_dir():
        raise ConfigError(cell.path, "signing.keys_dir", str(path), "an existing directory; run 'plcsafe keys init --cell ...'")
    return KeyDir(path)


# --------------------------------------------------------------------------- signing


def sign_permit(key: SigningKey, cell: str, *, stamp_ns: int, seq: int, robot: str, allowed: bool, reason: str, valid_until_ns: int) -> Permit:
    """A Permit signed with key (``seq`` must grow per robot: see :func:`next_seq`)."""
    sig = key.sign(permit_bytes(cell, robot, allowed, valid_until_ns, seq, key.key_id))
    return Permit(stamp_ns=stamp_ns, seq=seq, robot=robot, allowed=allowed, reason=reason,
                  valid_until_ns=valid_until_ns, key_id=key.key_id, signature=sig)


def sign_reset(key: SigningKey, cell: str, *, robot: str, operator: str, stamp_ns: int, seq: Optional[int] = None) -> ResetRequest:
    """A ResetRequest signed by an operator's key (``seq`` defaults to stamp_ns)."""
    seq = stamp_ns if seq is None else seq
    sig = key.sign(reset_bytes(cell, robot, operator, stamp_ns, seq, key.key_id))
    return ResetRequest(stamp_ns=stamp_ns, seq=seq, robot=robot, operator=operator, key_id=key.key_id, signature=sig)


def _verify(public_key: PublicKey, signature: bytes, data: bytes) -> bool:
    try:
        verify_key(public_key).verify(data, signature)
        return True
    except BadSignatureError:
        return False


@dataclass(frozen=True)
class Verdict:
    """What a robot bridge does with one permit message: move until ``valid_until_ns`` only when
    ``allowed``; otherwise stop (``refused`` says why when the permit itself was refused)."""

    allowed: bool
    valid_until_ns: int
    refused: str = ""  # one of REFUSALS, '' when the permit was accepted
    permit: Optional[Permit] = None


class PermitVerifier:
    """The robot side's check of its permits: one per robot. Not thread-safe.

    A robot bridge calls ``accept(payload_or_permit, now_ns)`` for every message on its permit
    key and obeys the returned :class:`Verdict`; a refused permit is "no permit": stop. A permit
    is accepted only when it names ``robot``, its key id is in ``trusted``, its signature over
    :func:`permit_bytes` of ``cell`` verifies, its ``seq`` is greater than the last accepted one
    (so a replayed or reordered permit is refused) and ``valid_until_ns > now_ns``.
    ``refused`` counts refusals by reason (:data:`REFUSALS`), ``accepted`` the rest.

    Args:
        cell: the cell name (part of what is signed).
        robot: this bridge's robot id.
        trusted: the arbiter's public keys (a :class:`Keyring`, or a :class:`KeyDir` that follows
            key rotation on disk).
    """

    def __init__(self, cell: str, robot: str, trusted: Trusted):
        self.cell, self.robot, self.trusted = cell, robot, trusted
        self.last_seq = -1
        self.accepted = 0
        self.refused: Counter[str] = Counter()
        self._last_log: dict[str, float] = {}

    def refuse(self, reason: str, detail: str = "") -> Verdict:
        """Count a refusal (also for a payload the caller could not decode) and return its verdict."""
        self.refused[reason] += 1
        t = time.monotonic()
        if t - self._last_log.get(reason, -1e9) >= 5.0:
            self._last_log[reason] = t
            log.warning("robot %s: permit refused (%s%s); %d refused so far: stop", self.robot, reason, f": {detail}" if detail else "", sum(self.refused.values()))
        return Verdict(False, 0, reason)

    def accept(self, message: Permit | bytes | object, now_ns: int) -> Verdict:
        """Check one message from the permit key (a decoded message, or the raw payload)."""
        if isinstance(message, (bytes, bytearray, memoryview)):
            try:
                message = decode(message, max_bytes=Permit.MAX_BYTES)
            except DecodeError as exc:
                return self.refuse("undecodable", str(exc))
        if not isinstance(message, Permit):
            return self.refuse("not_a_permit", type(message).__name__)
        p = message
        if p.robot != self.robot:
            return self.refuse("other_robot", f"permit for {p.robot!r}")
        entry = self.trusted.get(p.key_id)
        if entry is None:
            return self.refuse("unknown_key", f"key {p.key_id!r} is not trusted")
        if not _verify(entry[1], p.signature, permit_bytes(self.cell, p.robot, p.allowed, p.valid_until_ns, p.seq, p.key_id)):
            return self.refuse("bad_signature", f"seq {p.seq}, key {p.key_id}")
        if p.seq <= self.last_seq:
            return self.refuse("not_newer", f"seq {p.seq} <= last accepted {self.last_seq}")
        if p.valid_until_ns <= now_ns:
            return self.refuse("expired", f"valid until {p.valid_until_ns}, now {now_ns}")
        self.last_seq = p.seq
        self.accepted += 1
        return Verdict(p.allowed, p.valid_until_ns if p.allowed else 0, "", p)


class ResetVerifier:
    """The arbiter's check of reset requests: signed by a trusted operator key whose owner is
    the ``operator`` the request names, stamped within ``max_age_s`` of now, and newer than the
    last request accepted from that key (a replayed request is refused)."""

    def __init__(self, cell: str, trusted: Trusted, *, max_age_s: float = RESET_MAX_AGE_S):
        self.cell, self.trusted = cell, trusted
        self.max_age_ns = int(max_age_s * 1e9)
        self.last_seq: dict[str, int] = {}
        self.refused: Counter[str] = Counter()

    def check(self, req: ResetRequest, now_ns: int) -> str:
        """'' when the request is authentic and fresh, else why not (and counts it)."""
        why = self._why(req, now_ns)
        if why:
            self.refused[why.split(":")[0]] += 1
        else:
            self.last_seq[req.key_id] = req.seq
        return why

    def _why(self, req: ResetRequest, now_ns: int) -> str:
        entry = self.trusted.get(req.key_id)
        if entry is None:
            return f"unknown_key: key {req.key_id!r} is not an operator key of this cell"
        owner, public_key = entry
        if owner != req.operator:
            return f"wrong_operator: key {req.key_id} belongs to {owner!r}, not {req.operator!r}"
        if not _verify(public_key, req.signature, reset_bytes(self.cell, req.robot, req.operator, req.stamp_ns, req.seq, req.key_id)):
            return "bad_signature: the signature does not verify"
        if abs(now_ns - req.stamp_ns) > self.max_age_ns:
            return f"stale: stamped {(now_ns - req.stamp_ns) / 1e9:+.1f} s from now (limit {self.max_age_ns / 1e9:g} s)"
        if req.seq <= self.last_seq.get(req.key_id, -1):
            return f"not_newer: seq {req.seq} already used by this key"
        return ""
