"""Misbehaving clients of the cell's bus, each run as its own process by the fault bench.

``python -m lab.faults.tools flood --key K --rate 10000 [--genuine FILE] [zenoh flags]``: puts
forged "run" permits on K at the given rate with the safety QoS, until SIGTERM; then prints one
JSON line (sent, seconds, rate, sent per kind). The forgeries (:func:`forged_payloads`), cycled:
the old unsigned schema, today's schema with the arbiter's key id and no valid signature, a
permit signed with the tool's own key, and, given the genuine ``allowed = true`` permits the
bench captured while the robot moved (``--genuine``: JSON lines ``{"key", "hex"}``), that
permit replayed as it was and altered (validity stretched, seq raised). Every decodable one
says ``reason = FORGED_REASON`` (the reason is not signed: a replay so marked still verifies).

``python -m lab.faults.tools slow --key K [--key K2 ...] --delay-ms 20 [zenoh flags]``: a
subscriber whose callback takes 20 ms per message (a monitoring tool that cannot keep up;
it blocks in the callback on purpose), until SIGTERM; prints one JSON line (received).

``python -m lab.faults.tools time --key K ... [--realtime-priority N] [zenoh flags]``: times
the one-way latency (the message's stamp, or a Detection's capture time, to its arrival here,
ms; one machine, one clock) of every message on the keys until SIGTERM; prints one JSON line
(type -> latencies). It runs as a process of its own, at the robot controllers' priority, so
that it times the bus and not the bench.

All three declare the observer's liveliness token ``alive/observer/<name>`` once their session is
open, so the bench knows when they are on the bus.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import Any

FORGED_REASON = "forged by plcsafe bench faults"
VALID_S = 3600  # every forgery claims to be valid for an hour


def forged_payloads(robot: str, cell: str, genuine: bytes | None, now_ns: int, variants: int = 64) -> dict[str, list[bytes]]:
    """The payloads of each kind of forgery for one robot's permit key (see the module docstring),
    ``variants`` of each with growing stamps and seqs, built once so that the flood only puts."""
    import msgpack

    from common.messages import Permit, decode, encode
    from common.signing import SigningKey, sign_permit

    own = SigningKey.generate()
    real = decode(genuine) if genuine else None
    key_id = real.key_id if isinstance(real, Permit) else "0" * 16
    out: dict[str, list[bytes]] = {"unsigned": [], "zero_signature": [], "own_key": []}
    if isinstance(real, Permit):
        out["replayed"], out["altered"] = [], []
    for i in range(variants):
        t = now_ns + i
        until = t + VALID_S * 10**9
        base = {"stamp_ns": t, "seq": t, "robot": robot, "allowed": True, "reason": FORGED_REASON, "valid_until_ns": until}
        out["unsigned"].append(msgpack.packb({"schema": "plcsafe/Permit@1", **base}, use_bin_type=True))
        out["zero_signature"].append(msgpack.packb({"schema": Permit.SCHEMA, **base, "key_id": key_id, "signature": bytes(64)}, use_bin_type=True))
        out["own_key"].append(encode(sign_permit(own, cell, stamp_ns=t, seq=t, robot=robot, allowed=True, reason=FORGED_REASON, valid_until_ns=until)))
        if isinstance(real, Permit):
            out["replayed"].append(encode(real.model_copy(update={"reason": FORGED_REASON})))
            out["altered"].append(encode(real.model_copy(update={"reason": FORGED_REASON, "valid_until_ns": until, "seq": max(real.seq, t) + 1})))
    return out


def main(argv: list[str] | None = None) -> int:
    from common.bus import SAFETY, add_zenoh_args, zenoh_config, ZenohOptions, _encoding
    from common.messages import Permit, decode
    from common.realtime import add_realtime_arg, apply_realtime

    import zenoh

    ap = argparse.ArgumentParser(prog="python -m lab.faults.tools")
    ap.add_argument("tool", choices=("flood", "slow", "time"))
    ap.add_argument("--key", action="append", required=True)
    ap.add_argument("--alive", required=True, help="liveliness token key to declare once on the bus")
    ap.add_argument("--rate", type=float, default=10000.0)
    ap.add_argument("--delay-ms", type=float, default=20.0)
    ap.add_argument("--genuine", default=None, help="flood: JSON lines {key, hex} of genuine permits to replay and alter")
    ap.add_argument("--cell-name", default="testbed", help="flood: the cell name the own-key forgeries are signed for")
    add_zenoh_args(ap)
    add_realtime_arg(ap)
    args = ap.parse_args(argv)
    apply_realtime(args.realtime_priority, f"lab.faults.tools {args.tool}")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(zenoh_config(ZenohOptions.from_args(args))) as session:
        token = session.liveliness().declare_token(args.alive)
        if args.tool == "flood":
            genuine: dict[str, bytes] = {}
            if args.genuine:
                with open(args.genuine) as f:
                    genuine = {d["key"]: bytes.fromhex(d["hex"]) for d in map(json.loads, f) if d}
            now = time.time_ns()
            enc = _encoding(Permit)
            plan: list[tuple[Any, bytes, str]] = []  # (publisher, payload, kind), interleaved over keys and kinds
            per_key = []
            for k in args.key:
                pub = session.declare_publisher(k, **SAFETY)
                kinds = forged_payloads(k.rstrip("/").split("/")[-2], args.cell_name, genuine.get(k), now)
                per_key.append([(pub, p, kind) for i in range(len(next(iter(kinds.values())))) for kind, ps in kinds.items() for p in ps[i:i + 1]])
            for group in zip(*per_key):
                plan += group
            sent, t0 = 0, time.monotonic()
            by_kind: dict[str, int] = {}
            batch = max(1, int(args.rate / 1000))  # one batch a millisecond
            while not stop.is_set():
                for _ in range(batch):
                    pub, payload, kind = plan[sent % len(plan)]
                    pub.put(payload, encoding=enc)
                    by_kind[kind] = by_kind.get(kind, 0) + 1
                    sent += 1
                ahead = sent / args.rate - (time.monotonic() - t0)
                if ahead > 0:
                    time.sleep(ahead)
            secs = time.monotonic() - t0
            print(json.dumps({"sent": sent, "seconds": round(secs, 3), "rate_per_s": round(sent / secs, 1), "by_kind": by_kind}), flush=True)
        elif args.tool == "time":
            latency: dict[str, list[float]] = {}
            last: dict[str, int] = {}
            gaps: dict[str, tuple[float, int]] = {}  # key -> (longest gap between arrivals ms, when it ended ns)

            def timed(sample: object) -> None:
                recv = time.time_ns()
                key = str(sample.key_expr)
                msg = decode(sample.payload.to_bytes())
                stamp = getattr(msg, "capture_ns", None) or msg.stamp_ns
                latency.setdefault(type(msg).__name__, []).append(round((recv - stamp) / 1e6, 3))
                if key in last and (recv - last[key]) / 1e6 > gaps.get(key, (0.0, 0))[0]:
                    gaps[key] = ((recv - last[key]) / 1e6, recv)
                last[key] = recv

            subs = [session.declare_subscriber(k, timed) for k in args.key]
            stop.wait()
            for s in subs:
                s.undeclare()
            print(json.dumps({"latency_ms": latency, "longest_gap": {k: {"ms": round(g, 1), "ended_ns": t} for k, (g, t) in gaps.items()}}), flush=True)
        else:
            received = [0]

            def slow(_sample: object) -> None:
                received[0] += 1
                time.sleep(args.delay_ms / 1000)  # on purpose: a callback that cannot keep up

            subs = [session.declare_subscriber(k, slow) for k in args.key]
            stop.wait()
            print(json.dumps({"received": received[0]}), flush=True)
            for s in subs:
                s.undeclare()
        token.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
