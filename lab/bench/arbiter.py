"""``plcsafe bench arbiter [--json]``: detection -> permit withdrawal latency through a router.

Starts a Zenoh router in this process on a free 127.0.0.1 port and the stop arbiter as a
subprocess (``python -m services.stop_arbiter``) attached to it. This process then plays the
cell: liveliness tokens of every driver and planner, joints of every robot, detections of
every sensor, and robot statuses. Each trial:

1. waits until the robot under test (the first robot of the first sensor) holds a run permit;
2. publishes the safety frames with hits near it that the robot's debounce tolerates (K of
   them; none in strict mode), then the one that trips the stop, and times from just before
   that publication to the arrival, at a subscriber in this process, of the first permit
   with ``allowed = false`` (both stamps from this process's monotonic clock);
3. reports the robot stopped and publishes clear frames until the permit is restored.

Frames go out every ``--frame-period-ms`` (default 4 ms: faster than a real PLC so that 1000
trials fit in about a minute; the arbiter's per-frame work is the same). Prints
``{"p50_ms", "p99_ms", "trials", ...}`` with ``--json``.

Beside the trials a :class:`lab.stallprobe.StallProbe` measures the machine's own stalls
(the hypervisor taking the CPUs away): the report adds their rate, how many trials overlapped
one the probe saw, and the p99 of the other trials. ``p99_ms`` is always over every trial.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from common.bus import SAFETY, STATE, free_loopback_port, loopback, now_ns, wait_for_liveliness, zenoh_config
from common.config import load_cell
from common.errors import ConfigError
from common.messages import Detection, JointState, RobotStatus, decode, encode
from common.realtime import settle_heap
from lab.stallprobe import StallProbe
from services.stop_arbiter.core import WATCHED_SERVICES
from lab.probe import probe_record

ROOT = Path(__file__).resolve().parents[2]


class _Player:
    """Publishes the fake cell and records permit arrivals."""

    def __init__(self, session, cell, hits_per_frame: int, rng: np.random.Generator):
        self.session, self.cell, self.keys = session, cell, cell.keys
        self.sensor = cell.sensors[0]
        self.robot = self.sensor.guards[0]
        model = cell.robot_models[self.robot]
        home = np.zeros(len(model.joint_names))
        self.home = home
        tool = model.frame_in_world(home, "tool0", cell.robot(self.robot).world_from_base)[:3, 3]
        # Hits 0.15 m above the robot's flange, a few cm apart: a hand reaching in.
        self.hit_points = (tool + np.array([0.0, 0.0, 0.15]) + rng.normal(0.0, 0.02, (hits_per_frame, 3))).astype(np.float32)
        self.seq = 0
        self.det_pubs = {s.id: session.declare_publisher(self.keys.detections(s.id), **SAFETY) for s in cell.sensors}
        self.lock = threading.Lock()
        self.cond = threading.Condition(self.lock)
        self.allowed: bool | None = None
        self.withdrawn_at: list[int] = []  # perf_counter_ns of allowed=false arrivals
        self._sub = session.declare_subscriber(self.keys.permit(self.robot), self._on_permit)
        self._last_joints = 0.0

    def _on_permit(self, sample) -> None:
        t = time.perf_counter_ns()
        msg = decode(sample.payload.to_bytes())
        with self.cond:
            if not msg.allowed:
                self.withdrawn_at.append(t)
            self.allowed = msg.allowed
            self.cond.notify_all()

    def wait_allowed(self, value: bool, timeout_s: float, step=None) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.cond:
                if self.allowed is value:
                    return True
            if step is not None:
                step()
            else:
                with self.cond:
                    self.cond.wait(0.01)
        return False

    def frame(self, hits: bool = False) -> int:
        """One frame of every sensor (hits on the first sensor if asked); returns the publish time."""
        self.seq += 1
        t_wall = now_ns()
        if time.monotonic() - self._last_joints > 0.02:
            self._last_joints = time.monotonic()
            for r in self.cell.robots:
                names = list(self.cell.robot_models[r.id].joint_names)
                js = JointState(stamp_ns=t_wall, seq=self.seq, robot=r.id, names=names, position=self.home, velocity=np.zeros(len(names)))
                self.session.put(self.keys.joints(r.id), encode(js), **SAFETY)
        t_pub = 0
        for s in self.cell.sensors:
            pts = self.hit_points if hits and s.id == self.sensor.id else np.zeros((0, 3), dtype=np.float32)
            det = Detection(
                stamp_ns=t_wall, seq=self.seq, sensor=s.id, device="sim", frame_seq=self.seq, curtain_seq=self.seq, capture_ns=t_wall,
                kind="safety", points_world=pts, intensities=np.full(len(pts), 0.8, dtype=np.float32),
                owners=np.zeros(len(pts), dtype=np.int16), robots=list(s.guards), curtain_age_ns=0, healthy=True,
            )
            payload = encode(det)
            if s.id == self.sensor.id:
                t_pub = time.perf_counter_ns()
            self.det_pubs[s.id].put(payload)
        return t_pub

    def report_stopped(self) -> None:
        for r in self.cell.robots:
            st = RobotStatus(stamp_ns=now_ns(), seq=self.seq, robot=r.id, mode="stopped", speed_mps=0.0)
            self.session.put(self.keys.status(r.id), encode(st), **STATE)


def run_bench(cell_path: str, trials: int, frame_period_s: float, hits_per_frame: int, seed: int = 0, realtime_priority: int = 0) -> dict:
    import zenoh

    sys.setswitchinterval(5e-4)  # as in the arbiter: callback threads must not wait 5 ms for the GIL
    if realtime_priority:  # this process too (the router and the measuring subscriber live here)
        from common.realtime import apply_realtime

        apply_realtime(realtime_priority, "arbiter bench")

    cell = load_cell(cell_path)
    port = free_loopback_port()
    router = zenoh.open(zenoh_config(loopback(port, mode="router")))
    client = loopback(port)
    proc = None
    internal: dict = {}
    tmp = tempfile.TemporaryDirectory(prefix="plcsafe-bench-arbiter-")
    try:
        session = zenoh.open(zenoh_config(client))
        tokens = [session.liveliness().declare_token(cell.keys.alive(svc, s.id)) for s in cell.sensors for svc in WATCHED_SERVICES]
        player = _Player(session, cell, hits_per_frame, np.random.default_rng(seed))
        cmd = [sys.executable, "-m", "services.stop_arbiter", "--cell", str(cell.path), "--id", "bench",
               "--incident-log", os.path.join(tmp.name, "incidents.jsonl"), "--log-level", "INFO",
               "--realtime-priority", str(realtime_priority), *client.to_argv()]
        log_path = os.path.join(tmp.name, "arbiter.log")
        with open(log_path, "wb") as log_file:
            proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log_file)
        if not wait_for_liveliness(session, cell.keys.alive("stop_arbiter", "bench"), 20.0):
            raise RuntimeError("stop arbiter did not come up: " + Path(log_path).read_text()[-2000:])
        robot = player.robot
        strict = cell.strict(robot)
        k = cell.debounce_frames(robot)
        tolerated = 0 if strict or k == 0 else k

        def pace() -> None:
            player.frame()
            time.sleep(frame_period_s)

        player.report_stopped()
        if not player.wait_allowed(True, 20.0, step=lambda: (pace(), player.report_stopped())):
            raise RuntimeError("robot never got a run permit")
        settle_heap()  # the measuring process's own garbage collections stay out of the figures
        latencies = []
        windows = []  # (t0, t1) perf_counter_ns per trial, for the stall probe
        probe = StallProbe()
        probe.__enter__()
        for _ in range(trials):
            for _ in range(tolerated):
                player.frame(hits=True)
                time.sleep(frame_period_s)
            with player.cond:
                seen = len(player.withdrawn_at)
            time.sleep(frame_period_s)
            t0 = player.frame(hits=True)
            with player.cond:
                ok = player.cond.wait_for(lambda: len(player.withdrawn_at) > seen, timeout=2.0)
                t1 = player.withdrawn_at[seen] if ok else None
            if t1 is None:
                raise RuntimeError("the stop permit did not arrive within 2 s")
            latencies.append((t1 - t0) / 1e6)
            windows.append((t0, t1))
            player.report_stopped()
            if not player.wait_allowed(True, 10.0, step=pace):
                raise RuntimeError("robot did not resume after clear frames")
        probe.__exit__(None, None, None)
        for token in tokens:
            token.undeclare()
        session.close()
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            internal = _internal_latency(Path(tmp.name, "arbiter.log"))
        router.close()
        tmp.cleanup()
    lat = np.array(latencies)
    machine = {}
    if probe.report is not None:
        stalled = np.array([probe.report.overlaps(a, b) for a, b in windows])
        machine = {**probe.report.summary(), "trials_overlapping_machine_stalls": int(stalled.sum())}
        if (~stalled).any():
            machine["p99_ms_outside_machine_stalls"] = round(float(np.percentile(lat[~stalled], 99)), 3)
    return {
        "p50_ms": round(float(np.percentile(lat, 50)), 3),
        "p99_ms": round(float(np.percentile(lat, 99)), 3),
        "trials": int(len(lat)),
        "mean_ms": round(float(lat.mean()), 3),
        "max_ms": round(float(lat.max()), 3),
        "hits_per_frame": hits_per_frame,
        "debounce_frames_sent": tolerated + 1,
        "cell": cell.name,
        "realtime_priority": realtime_priority,
        **internal,
        **machine,
    }


def _internal_latency(log_path: Path) -> dict:
    """The arbiter's own figure (input received -> stop permit sent), from its shutdown log line."""
    import re

    try:
        text = log_path.read_text()
    except OSError:
        return {}
    m = re.search(r"stop permit sent: p50 ([0-9.]+) ms, p99 ([0-9.]+) ms", text)
    return {"arbiter_internal_p50_ms": float(m.group(1)), "arbiter_internal_p99_ms": float(m.group(2))} if m else {}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe bench arbiter", description="Time from a Detection with hits being published to the permit withdrawal arriving, through a loopback router.")
    ap.add_argument("--cell", default="testbed")
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--frame-period-ms", type=float, default=4.0)
    ap.add_argument("--hits", type=int, default=64, help="hit points per frame (default 64)")
    ap.add_argument("--realtime-priority", type=int, default=0, metavar="N", help="run the arbiter and this process under SCHED_FIFO priority N (default 0: normal scheduling)")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON object")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.hits < 1 or args.frame_period_ms <= 0:
        print("error: --trials and --hits must be >= 1 and --frame-period-ms > 0", file=sys.stderr)
        return 2
    try:
        result = run_bench(args.cell, args.trials, args.frame_period_ms / 1e3, args.hits, realtime_priority=args.realtime_priority)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"bench failed: {exc}", file=sys.stderr)
        return 1
    result["probe"] = probe_record()
    if args.json:
        print(json.dumps(result))
    else:
        print(f"  machine-speed probe: {result['probe']['loop_3m_s']} s for the 3 M-iteration loop")
        print(f"detection -> permit withdrawn: p50 {result['p50_ms']:.2f} ms, p99 {result['p99_ms']:.2f} ms, max {result['max_ms']:.2f} ms over {result['trials']} trials ({result['hits_per_frame']} hits per frame)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
