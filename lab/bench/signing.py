"""``plcsafe bench signing [--json]``: what signing and verifying one permit costs.

Times, per permit, the arbiter's side (:func:`common.signing.sign_permit`: canonical bytes,
Ed25519 signature, the Permit model) and the robot's side (:meth:`PermitVerifier.accept` of the
decoded message: key lookup, canonical bytes, Ed25519 verification, sequence and expiry checks),
and the whole robot path from the wire (decode + accept). Median and p99 over ``--permits``
single calls, in microseconds, beside the machine-speed probe. Target (issue 16): sign and
verify <= 50 us each, so that 50 Hz per robot costs well under 1 % of a core per robot; the
target is judged on the medians (the p99 of a shared machine is other jobs' preemption) and
the p99 is reported beside them. ``--compare`` also times the raw primitives of the backends
considered: libsodium (the one used), OpenSSL's Ed25519 and ECDSA P-256, HMAC-SHA256.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from common.messages import encode
from common.signing import PermitVerifier, SigningKey, sign_permit
from lab.probe import probe_record

TARGET_US = 50.0


def measure(permits: int) -> dict:
    """Time sign, verify and decode+verify of ``permits`` distinct permits (one call each)."""
    key = SigningKey.generate()
    verifier = PermitVerifier("testbed", "gp4-a1", key.keyring())
    now = time.time_ns()
    signed, sign_us = [], []
    for i in range(permits):
        a = time.perf_counter_ns()
        p = sign_permit(key, "testbed", stamp_ns=now, seq=now + i, robot="gp4-a1", allowed=True, reason="running", valid_until_ns=now + 10**12)
        sign_us.append((time.perf_counter_ns() - a) / 1e3)
        signed.append(p)
    def accept_us(verifier: PermitVerifier, items: list) -> list[float]:
        """µs per accept of each item (a Permit or its wire bytes), every one accepted."""
        out = []
        for item in items:
            a = time.perf_counter_ns()
            verdict = verifier.accept(item, now)
            out.append((time.perf_counter_ns() - a) / 1e3)
            if verdict.refused:
                raise RuntimeError(f"bench permit refused: {verdict.refused}")
        return out

    verify_us = accept_us(verifier, signed)
    payloads = [encode(p) for p in signed]
    wire_us = accept_us(PermitVerifier("testbed", "gp4-a1", key.keyring()), payloads)

    def stats(xs: list[float]) -> dict:
        return {"median": round(float(np.median(xs)), 1), "p99": round(float(np.percentile(xs, 99)), 1)}

    s, v, w = stats(sign_us), stats(verify_us), stats(wire_us)
    return {
        "algorithm": "Ed25519 (libsodium via PyNaCl)",
        "permits": permits,
        "sign_us": s,
        "verify_us": v,
        "decode_verify_us": w,
        "payload_bytes": len(payloads[0]),
        "target_us": TARGET_US,
        "median_within_target": s["median"] <= TARGET_US and v["median"] <= TARGET_US,
        "probe": probe_record(),
    }


def primitives(n: int) -> dict[str, tuple[float, float]]:
    """(median, p99) µs of one call of each backend's raw sign / verify over a permit's bytes."""
    import hashlib
    import hmac

    import nacl.signing
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from common.signing import permit_bytes

    data = permit_bytes("testbed", "gp4-a1", True, 1 << 60, 1 << 60, "0123456789abcdef")
    sodium = nacl.signing.SigningKey.generate()
    sodium_sig = sodium.sign(data).signature
    ossl = Ed25519PrivateKey.generate()
    ossl_sig = ossl.sign(data)
    p256 = ec.generate_private_key(ec.SECP256R1())
    p256_sig = p256.sign(data, ec.ECDSA(hashes.SHA256()))
    secret = bytes(32)
    calls = {
        "libsodium ed25519 sign": lambda: sodium.sign(data),
        "libsodium ed25519 verify": lambda: sodium.verify_key.verify(data, sodium_sig),
        "openssl ed25519 sign": lambda: ossl.sign(data),
        "openssl ed25519 verify": lambda: ossl.public_key().verify(ossl_sig, data),
        "openssl p256 sign": lambda: p256.sign(data, ec.ECDSA(hashes.SHA256())),
        "openssl p256 verify": lambda: p256.public_key().verify(p256_sig, data, ec.ECDSA(hashes.SHA256())),
        "hmac-sha256": lambda: hmac.new(secret, data, hashlib.sha256).digest(),
    }
    out = {}
    for name, call in calls.items():
        xs = []
        for _ in range(n):
            a = time.perf_counter_ns()
            call()
            xs.append((time.perf_counter_ns() - a) / 1e3)
        out[name] = (round(float(np.median(xs)), 1), round(float(np.percentile(xs, 99)), 1))
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe bench signing", description=__doc__.splitlines()[0])
    ap.add_argument("--permits", type=int, default=5000, help="permits signed and verified (default 5000)")
    ap.add_argument("--compare", action="store_true", help="also time the raw primitives of the alternatives")
    ap.add_argument("--json", action="store_true", help="print JSON")
    args = ap.parse_args(argv)
    if args.permits < 100:
        print("error: --permits must be >= 100", file=sys.stderr)
        return 2
    r = measure(args.permits)
    if args.compare:
        r["primitives_us"] = primitives(args.permits)
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"{r['algorithm']}, {r['permits']} permits of {r['payload_bytes']} bytes (probe {r['probe']['loop_3m_s']} s):")
    for name in ("sign_us", "verify_us", "decode_verify_us"):
        print(f"  {name[:-3]:<14} median {r[name]['median']:6.1f} us   p99 {r[name]['p99']:6.1f} us")
    print(f"  target <= {TARGET_US:g} us each (medians): {'met' if r['median_within_target'] else 'MISSED'}")
    for name, (med, p99) in r.get("primitives_us", {}).items():
        print(f"  {name:<26} median {med:6.1f} us   p99 {p99:6.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
