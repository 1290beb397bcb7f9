"""``plcsafe bench congestion [--json]``: does a slow subscriber on a state key hold up safety?

The set-up of docs/protocol.md's measurement, with the publisher on the node runtime: a router
in this process on a free 127.0.0.1 port; a publisher process (a runtime service) that sends,
at ``--rate-hz``, a ~1 KB Detection on a SAFETY key and a ``--state-kb`` StaticMap on a state
key (``--state-qos``: ``snapshot``, the class the services give their big states, or ``state``,
BLOCK on the wire); a fast subscriber in this process that times the safety messages (receipt
minus the stamp taken when the publisher built the message, one machine, one clock).

``--rounds`` alternations of two phases of ``--seconds`` each: without, then with a slow
subscriber process whose callback takes ``--slow-ms`` per state message. Prints the safety
path's p50/p99/max in each (pooled over the rounds), and ``ratio`` = p99 with / p99 without
(target <= 2), beside the machine-speed probe and a :class:`lab.stallprobe.StallProbe`'s
count of the machine's own stalls (with the p99 of the samples that overlapped none). The
publisher reports what its state sender dropped (a full queue) at exit. ``--inline``
publishes as the services did before the runtime (both puts from the loop's thread, one
session), for comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from common.bus import Shutdown, free_loopback_port, loopback, zenoh_config
from common.keys import Keys
from common.messages import Detection, StaticMap, decode
from common.runtime import QoS, Service, Timer

ROOT = Path(__file__).resolve().parents[2]
KEYS = Keys("plcsafe/bench-congestion")
SAFETY_KEY = KEYS.detections("s1")
STATE_KEY = KEYS.static_map
SAFETY_POINTS = 60  # ~1 KB on the wire


class CongestionPublisher(Service):
    """Each period: the safety message first (stamped now), then the big state."""

    name = "bench_publisher"

    def __init__(self, rate_hz: float, state_kb: int, state_qos: QoS):
        self.keys, self.node_id = KEYS, "p"
        self.rate_hz, self.state_qos = rate_hz, state_qos
        self.seq = 0
        self._points = np.zeros((SAFETY_POINTS, 3), np.float32)
        self._state = np.random.default_rng(0).random((max(1, state_kb * 1024 // 12), 3), dtype=np.float32)

    def timers(self) -> list[Timer]:
        return [Timer(self._tick, period_s=1.0 / self.rate_hz)]

    def _tick(self, now_ns: int):
        return self.messages(self.ctx.now_ns(), now_ns)

    def messages(self, stamp_ns: int, now_ns: int):
        """The next pair, the safety message stamped stamp_ns (when it is built)."""
        self.seq += 1
        det = Detection(
            stamp_ns=stamp_ns, seq=self.seq, sensor="s1", device="sim", frame_seq=self.seq, curtain_seq=self.seq, capture_ns=now_ns,
            kind="safety", points_world=self._points, intensities=np.zeros(SAFETY_POINTS, np.float32),
            owners=np.zeros(SAFETY_POINTS, np.int16), robots=["r1"], curtain_age_ns=0, healthy=True,
        )
        state = StaticMap(stamp_ns=now_ns, seq=self.seq, voxel_m=0.05, occupied_world=self._state)
        return [(SAFETY_KEY, det, QoS.SAFETY), (STATE_KEY, state, self.state_qos)]

    def summary(self) -> str:
        return f"published {self.seq} pairs"


def _publisher_main(port: int, rate_hz: float, state_kb: int, state_qos: str, inline: bool) -> int:
    from common.runtime.loop import Runtime, WallClock
    from common.runtime.zenoh import ZenohTransport

    shutdown = Shutdown()
    if inline:
        return _inline_publisher(port, rate_hz, state_kb, state_qos, shutdown)
    transport = ZenohTransport(loopback(port), KEYS, shutdown=shutdown)
    with Runtime(CongestionPublisher(rate_hz, state_kb, QoS(state_qos)), transport, WallClock()) as rt:
        print("ready", flush=True)
        rt.run(shutdown)
    print(json.dumps({"state_dropped_at_publisher": sum(transport.dropped.values()), "sent": transport.sent}), flush=True)
    return 0


def _inline_publisher(port: int, rate_hz: float, state_kb: int, state_qos: str, shutdown: Shutdown) -> int:
    """What the services did before the runtime (for comparison): both puts from the loop's
    thread, on one session."""
    from common.bus import Bus
    from common.runtime.zenoh import PRESETS

    service = CongestionPublisher(rate_hz, state_kb, QoS(state_qos))
    with Bus(loopback(port), KEYS, service.name, service.node_id, shutdown=shutdown) as bus:
        pubs = {q: bus.publisher(k, PRESETS[q]) for k, q in ((SAFETY_KEY, QoS.SAFETY), (STATE_KEY, QoS(state_qos)))}
        print("ready", flush=True)
        period_s, next_t = 1.0 / rate_hz, time.monotonic()
        while not shutdown.wait(max(0.0, next_t - time.monotonic())):
            for _key, msg, qos in service.messages(time.time_ns(), time.time_ns()):
                pubs[qos].put(msg)
            next_t = max(next_t + period_s, time.monotonic() - period_s)
    print(json.dumps({"state_dropped_at_publisher": 0}), flush=True)
    return 0


def _slow_main(port: int, slow_ms: float) -> int:
    import zenoh

    shutdown = Shutdown()
    got = [0]

    def on_sample(_sample) -> None:
        got[0] += 1
        time.sleep(slow_ms / 1e3)  # a starved monitoring tool (deliberately blocking its callback)

    with zenoh.open(zenoh_config(loopback(port))) as session:
        sub = session.declare_subscriber(STATE_KEY, on_sample)
        print("ready", flush=True)
        while not shutdown.wait(0.2):
            pass
        sub.undeclare()
    print(json.dumps({"slow_received": got[0]}), flush=True)
    return 0


class _Timer:
    """The fast subscriber: records each safety message's latency (receipt minus stamp) and its
    flight as an interval of the monotonic clock (to set beside the machine's own stalls)."""

    def __init__(self, session):
        self.samples: list[tuple[float, int, int]] = []  # (latency ms, from, to perf_counter_ns)
        self.recording = False
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(SAFETY_KEY, self._on)

    def _on(self, sample) -> None:
        t, mono = time.time_ns(), time.perf_counter_ns()
        msg = decode(sample.payload.to_bytes())
        lat_ns = t - msg.stamp_ns
        with self._lock:
            if self.recording:
                self.samples.append((lat_ns / 1e6, mono - lat_ns, mono))

    def phase(self, seconds: float) -> list[tuple[float, int, int]]:
        with self._lock:
            self.samples, self.recording = [], True
        time.sleep(seconds)
        with self._lock:
            self.recording = False
            return list(self.samples)


def _spawn(args: list[str], log_file) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "lab.bench.congestion", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=log_file, text=True)
    line = proc.stdout.readline()  # type: ignore[union-attr]
    if line.strip() != "ready":
        proc.kill()
        raise RuntimeError(f"{args[1]} did not start")
    return proc


def _stop(proc: subprocess.Popen) -> dict:
    proc.terminate()
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    for line in reversed((out or "").splitlines()):
        try:
            return json.loads(line)
        except json.JSONDecodeError:
            continue
    return {}


def _stats(samples: list[tuple[float, int, int]], stalls) -> dict:
    if not samples:
        raise RuntimeError("no safety message arrived")
    a = np.array([lat for lat, _, _ in samples])
    out = {"p50_ms": round(float(np.percentile(a, 50)), 3), "p99_ms": round(float(np.percentile(a, 99)), 3),
           "max_ms": round(float(a.max()), 3), "samples": int(len(a))}
    if stalls is not None:
        hit = np.array([stalls.overlaps(t0, t1) for _, t0, t1 in samples])
        out["samples_overlapping_machine_stalls"] = int(hit.sum())
        if (~hit).any():
            out["p99_ms_outside_machine_stalls"] = round(float(np.percentile(a[~hit], 99)), 3)
    return out


def run_bench(seconds: float, rounds: int, rate_hz: float, state_kb: int, state_qos: str, slow_ms: float, inline: bool = False,
              router_cfg: tuple[str, ...] = ()) -> dict:
    """``rounds`` times: a phase without the slow subscriber, then one with it (alternating, so
    that the machine's drifting load falls on both alike); samples pooled per condition."""
    import zenoh

    from lab.stallprobe import StallProbe
    from lab.probe import probe_record

    port = free_loopback_port()
    without: list = []
    with_slow: list = []
    slow_received = 0
    with tempfile.TemporaryDirectory(prefix="plcsafe-bench-congestion-") as tmp, \
            zenoh.open(zenoh_config(dataclasses.replace(loopback(port, mode="router"), cfg=router_cfg))) as _router, \
            zenoh.open(zenoh_config(loopback(port))) as session, \
            open(os.path.join(tmp, "children.log"), "w") as log_file:
        timer = _Timer(session)
        pub = _spawn(["--role", "publisher", "--port", str(port), "--rate-hz", str(rate_hz), "--state-kb", str(state_kb), "--state-qos", state_qos,
                      *(["--inline"] if inline else [])], log_file)
        probe = StallProbe()
        try:
            time.sleep(1.0)  # declarations settle; the first samples flow
            with probe:
                for _ in range(rounds):
                    without += timer.phase(seconds)
                    slow = _spawn(["--role", "slow", "--port", str(port), "--slow-ms", str(slow_ms)], log_file)
                    try:
                        time.sleep(1.0)  # its subscription reaches the router; its queues fill
                        with_slow += timer.phase(seconds)
                    finally:
                        slow_received += _stop(slow).get("slow_received", 0)
                    time.sleep(1.0)  # the router lets go of the closed link
        finally:
            pub_report = _stop(pub)
    stalls = probe.report
    a, b = _stats(without, stalls), _stats(with_slow, stalls)
    result = {
        "without_slow_subscriber": a,
        "with_slow_subscriber": b,
        "ratio": round(b["p99_ms"] / a["p99_ms"], 3),
        "publisher": "inline" if inline else "runtime", "router_cfg": list(router_cfg), "state_qos": state_qos, "state_kb": state_kb,
        "rate_hz": rate_hz, "slow_ms_per_message": slow_ms, "seconds_per_phase": seconds, "rounds": rounds,
        "slow_received": slow_received,
        "state_dropped_at_publisher": pub_report.get("state_dropped_at_publisher"),
        "probe": probe_record(),
    }
    if "p99_ms_outside_machine_stalls" in a and "p99_ms_outside_machine_stalls" in b:
        result["ratio_outside_machine_stalls"] = round(b["p99_ms_outside_machine_stalls"] / a["p99_ms_outside_machine_stalls"], 3)
    if stalls is not None:
        result["machine"] = stalls.summary()
    return result


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe bench congestion", description="Safety latency with and without a slow subscriber on a big state key.")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each phase (default 10)")
    ap.add_argument("--rounds", type=int, default=3, help="alternations of the two phases (default 3)")
    ap.add_argument("--rate-hz", type=float, default=100.0, help="messages per second on each key (default 100)")
    ap.add_argument("--state-kb", type=int, default=300, help="size of the state message in KB (default 300)")
    ap.add_argument("--state-qos", choices=("snapshot", "state"), default="snapshot", help="QoS class of the state key (default snapshot)")
    ap.add_argument("--slow-ms", type=float, default=20.0, help="the slow subscriber's time per message (default 20)")
    ap.add_argument("--inline", action="store_true", help="for comparison: publish both from the loop's thread on one session, as the services did before the runtime")
    ap.add_argument("--router-cfg", action="append", default=[], metavar="KEY:VALUE", help="a Zenoh config key for the bench's router (repeatable), to try router settings")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON object")
    ap.add_argument("--role", choices=("bench", "publisher", "slow"), default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "publisher":
        return _publisher_main(args.port, args.rate_hz, args.state_kb, args.state_qos, args.inline)
    if args.role == "slow":
        return _slow_main(args.port, args.slow_ms)
    if args.seconds <= 0 or args.rounds < 1 or args.rate_hz <= 0 or args.state_kb < 1 or args.slow_ms < 0:
        print("error: --seconds and --rate-hz must be > 0, --rounds and --state-kb >= 1, --slow-ms >= 0", file=sys.stderr)
        return 2
    try:
        result = run_bench(args.seconds, args.rounds, args.rate_hz, args.state_kb, args.state_qos, args.slow_ms, args.inline, tuple(args.router_cfg))
    except ValueError as exc:  # a --router-cfg zenoh refuses
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"bench failed: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result))
    else:
        w, s = result["without_slow_subscriber"], result["with_slow_subscriber"]
        print(f"safety latency p99: {w['p99_ms']:.2f} ms without, {s['p99_ms']:.2f} ms with a {args.slow_ms:.0f} ms/message subscriber "
              f"on the {args.state_kb} KB {args.state_qos} key: ratio {result['ratio']:.2f} (probe {result['probe']['loop_3m_s']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
