"""Misbehaving clients of the cell's bus, each run as its own process by the fault bench.

``python -m lab.faults.tools flood --key K --rate 10000 [zenoh flags]``: puts forged "run"
permits (``reason = FORGED_REASON``) on K at the given rate with the safety QoS, until
SIGTERM; then prints one JSON line (sent, seconds, rate).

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

FORGED_REASON = "forged by plcsafe bench faults"


def main(argv: list[str] | None = None) -> int:
    from common.bus import SAFETY, add_zenoh_args, zenoh_config, ZenohOptions, _encoding
    from common.messages import Permit, decode, encode
    from common.realtime import add_realtime_arg, apply_realtime

    import zenoh

    ap = argparse.ArgumentParser(prog="python -m lab.faults.tools")
    ap.add_argument("tool", choices=("flood", "slow", "time"))
    ap.add_argument("--key", action="append", required=True)
    ap.add_argument("--alive", required=True, help="liveliness token key to declare once on the bus")
    ap.add_argument("--rate", type=float, default=10000.0)
    ap.add_argument("--delay-ms", type=float, default=20.0)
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
            robot = args.key[0].rstrip("/").split("/")[-2]
            now = time.time_ns()
            msg = Permit(stamp_ns=now, seq=1, robot=robot, allowed=True, reason=FORGED_REASON, valid_until_ns=now + 3_600_000_000_000)
            payload, enc = encode(msg), _encoding(msg)
            pubs = [session.declare_publisher(k, **SAFETY) for k in args.key]
            sent, t0 = 0, time.monotonic()
            batch = max(1, int(args.rate / 1000))  # one batch a millisecond
            while not stop.is_set():
                for _ in range(batch):
                    pubs[sent % len(pubs)].put(payload, encoding=enc)
                    sent += 1
                ahead = sent / args.rate - (time.monotonic() - t0)
                if ahead > 0:
                    time.sleep(ahead)
            secs = time.monotonic() - t0
            print(json.dumps({"sent": sent, "seconds": round(secs, 3), "rate_per_s": round(sent / secs, 1)}), flush=True)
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
