"""``plcsafe bench tls``: what mTLS and the router's access control cost a permit on loopback.

A router on a free loopback port and two clients: the "arbiter" puts a Permit (SAFETY QoS) on
``robot/gp4-a1/permit``, the "robot side" answers each with a JointState on
``robot/gp4-a1/joints``; the round trip crosses the router twice. Run once over plain TCP and
once over TLS with client certificates and the cell's access control (identities from a CA made
for the run), interleaved in blocks so that a change in the machine's load hits both alike.
Half the round trip approximates the one-way latency. No callback does any work: both sides
receive through FIFO channels in their own threads.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from common.bus import SAFETY, free_loopback_port, loopback, zenoh_config
from common.config import load_cell
from common.messages import JointState, encode
from common.signing import SigningKey, sign_permit
from deploy.certs import Pki
from lab.probe import probe_record


def _pki(root: Path) -> Pki:
    pki = Pki(root)
    pki.init("testbed")
    pki.issue("router", "main", hosts=["127.0.0.1"])
    pki.issue("arbiter", "main")
    pki.issue("bridge", "gp4-a1")
    return pki


def _round_trips(port: int, pki: Pki | None, n: int, keys, warmup: int) -> list[float]:
    """n round trips (seconds) permit -> joints through a router on port."""
    tls = (lambda cn: str(pki.identity_dir(cn))) if pki else (lambda cn: None)
    key = SigningKey.generate()  # the permits are signed as the arbiter's are (signed before the clock starts)
    with zenoh.open(zenoh_config(loopback(port, tls_dir=tls("arbiter.main")))) as arb, \
            zenoh.open(zenoh_config(loopback(port, tls_dir=tls("bridge.gp4-a1")))) as robot:
        pongs = arb.declare_subscriber(keys.joints("gp4-a1"), zenoh.handlers.FifoChannel(1024))
        pings = robot.declare_subscriber(keys.permit("gp4-a1"), zenoh.handlers.FifoChannel(1024))
        permit_pub = arb.declare_publisher(keys.permit("gp4-a1"), **SAFETY)
        joints_pub = robot.declare_publisher(keys.joints("gp4-a1"), **SAFETY)
        reply = encode(JointState(stamp_ns=0, seq=0, robot="gp4-a1", names=["j1"], position=[0.0], velocity=[0.0]))
        stop = threading.Event()

        def answer() -> None:
            while not stop.is_set():
                try:
                    pings.recv()
                except zenoh.ZError:
                    return
                joints_pub.put(reply)

        responder = threading.Thread(target=answer, daemon=True)
        responder.start()
        deadline = time.monotonic() + 10.0
        while pongs.try_recv() is None:  # the two subscriptions are declared end to end
            if time.monotonic() > deadline:
                raise RuntimeError("no answer through the router within 10 s")
            permit_pub.put(encode(sign_permit(key, "testbed", stamp_ns=0, seq=0, robot="gp4-a1", allowed=False, reason="warm-up", valid_until_ns=0)))
            time.sleep(0.05)
        while pongs.try_recv() is not None:
            pass
        out = []
        for i in range(warmup + n):
            msg = encode(sign_permit(key, "testbed", stamp_ns=time.time_ns(), seq=i, robot="gp4-a1", allowed=True, reason="", valid_until_ns=0))
            t0 = time.perf_counter()
            permit_pub.put(msg)
            pongs.recv()
            if i >= warmup:
                out.append(time.perf_counter() - t0)
        stop.set()
        permit_pub.put(msg)  # wake the responder
        responder.join(timeout=2.0)
        return out


def _summary(rtts: list[float]) -> dict[str, float]:
    us = sorted(x * 1e6 / 2 for x in rtts)  # one way, µs
    return {"n": len(us), "one_way_p50_us": round(statistics.median(us), 1),
            "one_way_p99_us": round(us[int(0.99 * (len(us) - 1))], 1), "one_way_max_us": round(us[-1], 1)}


def main(argv: list[str]) -> int:
    """Run the bench and print (or --json) the one-way permit latency over TCP and over TLS."""
    ap = argparse.ArgumentParser(prog="plcsafe bench tls", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="round trips per protocol and block (default 2000)")
    ap.add_argument("--blocks", type=int, default=3, help="interleaved TCP/TLS blocks (default 3)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    keys = load_cell("testbed").keys
    results: dict[str, list[float]] = {"tcp": [], "tls": []}
    with tempfile.TemporaryDirectory(prefix="plcsafe-tls-bench-") as tmp:
        pki = _pki(Path(tmp))
        for _ in range(args.blocks):
            for proto in ("tcp", "tls"):
                port = free_loopback_port()
                p = pki if proto == "tls" else None
                router_opts = loopback(port, mode="router", tls_dir=str(pki.identity_dir("router.main")) if p else None)
                with zenoh.open(zenoh_config(router_opts)):
                    results[proto] += _round_trips(port, p, args.n, keys, warmup=200)
    report = {"bench": "tls", "path": "permit -> router -> robot side -> joints -> router, SAFETY QoS, loopback",
              "tcp": _summary(results["tcp"]), "tls_acl": _summary(results["tls"]), "probe": probe_record()}
    report["tls_minus_tcp_p50_us"] = round(report["tls_acl"]["one_way_p50_us"] - report["tcp"]["one_way_p50_us"], 1)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(f"one-way permit latency through a router on loopback ({args.blocks} x {args.n} round trips each, halved)")
        for name in ("tcp", "tls_acl"):
            r = report[name]
            print(f"  {name:8} p50 {r['one_way_p50_us']:8.1f} us   p99 {r['one_way_p99_us']:8.1f} us   max {r['one_way_max_us']:9.1f} us")
        print(f"  TLS + access control adds {report['tls_minus_tcp_p50_us']:.1f} us at the median")
        print(f"  machine-speed probe: {report['probe']['loop_3m_s']} s for 3 M iterations (compare figures only beside it)")
    return 0
