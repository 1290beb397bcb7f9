"""testbed_sim node on the bus: in-process against the router fixture, and one subprocess run."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from common.bus import SAFETY, Shutdown, now_ns, wait_for_liveliness, zenoh_config
from common.config import load_cell
from common.messages import IntrusionEvent, JointState, RobotStatus, WorldState, decode
from common.signing import SigningKey, sign_permit
from conftest import wait_until
from common.runtime import run
from services.testbed_sim.node import SimOptions, SimService
from services.testbed_sim.scenario import parse_scenario

REPO = Path(__file__).resolve().parent.parent


class Collector:
    """Everything the sim publishes, decoded, with arrival times."""

    def __init__(self, session, keys):
        self.lock = threading.Lock()
        self.items: list[tuple[int, object]] = []
        self.sub = session.declare_subscriber(keys.everything, self._on)

    def _on(self, sample) -> None:
        msg = decode(sample.payload.to_bytes())
        with self.lock:
            self.items.append((time.time_ns(), msg))

    def of(self, cls, robot=None):
        with self.lock:
            return [m for _, m in self.items if isinstance(m, cls) and (robot is None or getattr(m, "robot", None) == robot)]


class PermitPump:
    """Publishes an allowed permit for every robot at 50 Hz from its own thread until stopped."""

    def __init__(self, session, keys, robots, key: SigningKey, validity_s=0.06):
        self.key = key
        self.pubs = {r: session.declare_publisher(keys.permit(r), **SAFETY) for r in robots}
        self.validity_ns = int(validity_s * 1e9)
        self.running = threading.Event()
        self.last_sent_ns = 0
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.quit = threading.Event()
        self.thread.start()

    def _loop(self) -> None:
        from common.messages import encode

        seq = 0
        while not self.quit.is_set():
            if self.running.is_set():
                t = now_ns()
                for r, pub in self.pubs.items():
                    pub.put(encode(sign_permit(self.key, "testbed", stamp_ns=t, seq=seq, robot=r, allowed=True, reason="", valid_until_ns=t + self.validity_ns)))
                self.last_sent_ns = now_ns()
                seq += 1
            time.sleep(0.02)

    def close(self) -> None:
        self.quit.set()
        self.thread.join(2)


def test_node_publishes_obeys_permits_and_stops_when_they_end(router):
    cell = load_cell("testbed")
    scenario = parse_scenario({"seed": 1, "duration_s": 30.0, "actors": [
        {"id": "p", "kind": "person", "start_s": 0.0, "path_m": [[2.6, 1.2], [2.6, 2.2]], "speed_mps": 1.5},
    ]})
    shutdown = Shutdown(install=False)
    options = SimOptions(joint_rate_hz=40.0, world_rate_hz=100.0)
    errors: list[BaseException] = []
    key = SigningKey.generate()

    def target() -> None:
        try:
            run(SimService(cell, scenario, options, trusted=key.keyring()), router.client(), shutdown=shutdown)
        except BaseException as exc:  # surfaced by the assertions below
            errors.append(exc)

    session = zenoh.open(zenoh_config(router.client()))
    collector = Collector(session, cell.keys)
    pump = PermitPump(session, cell.keys, [r.id for r in cell.robots], key)
    node = threading.Thread(target=target, daemon=True)
    node.start()
    try:
        assert wait_for_liveliness(session, cell.keys.alive("testbed_sim", "main"), 20.0)
        # Before any permit: joints flow, the robots stand still, status says stopped.
        assert wait_until(lambda: len(collector.of(JointState, "gp4-a1")) >= 5, 10.0)
        assert wait_until(lambda: collector.of(RobotStatus, "gp4-a1"), 5.0)
        assert {s.mode for s in collector.of(RobotStatus, "gp4-a1")} == {"stopped"}
        first = collector.of(JointState, "gp4-a1")
        assert all((j.position == first[0].position).all() for j in first)

        pump.running.set()
        assert wait_until(lambda: any(s.mode == "moving" for s in collector.of(RobotStatus, "gp4-a1")), 5.0)
        n_moving = len(collector.of(JointState, "gp4-a1"))
        assert wait_until(lambda: len(collector.of(JointState, "gp4-a1")) > n_moving + 10, 5.0)
        moving = collector.of(JointState, "gp4-a1")[n_moving:]
        assert not (moving[0].position == moving[-1].position).all()
        worlds = collector.of(WorldState)
        assert worlds and worlds[-1].robots == [r.id for r in cell.robots]
        assert any(s.owner == "p" for s in worlds[-1].shapes)
        assert wait_until(lambda: collector.of(IntrusionEvent), 5.0)

        pump.running.clear()
        time.sleep(0.05)  # let an in-flight permit land before reading the last send time
        last = pump.last_sent_ns
        allowance_ns = 150_000_000  # transport and the node's loop period, on a shared machine
        deadline_ns = last + int((cell.safety.permit_timeout_s + cell.stopping_time_s("gp4-a1")) * 1e9) + allowance_ns
        assert wait_until(lambda: any(s.mode == "stopped" and s.stamp_ns > last for s in collector.of(RobotStatus, "gp4-a1")), 5.0)
        after = [s for s in collector.of(RobotStatus, "gp4-a1") if s.stamp_ns > last]
        modes = [s.mode for s in after]
        assert "stopping" in modes and modes.index("stopping") < modes.index("stopped")
        stopped = next(s for s in after if s.mode == "stopped")
        assert stopped.stamp_ns <= deadline_ns
        assert stopped.speed_mps == 0.0
        # And it stays put.
        n = len(collector.of(JointState, "gp4-a1"))
        assert wait_until(lambda: len(collector.of(JointState, "gp4-a1")) > n + 5, 5.0)
        rest = collector.of(JointState, "gp4-a1")[n:]
        assert all((j.position == rest[0].position).all() for j in rest)

        # A garbage payload on the permit key is counted, and the robot still holds no permit.
        session.put(cell.keys.permit("gp4-a1"), b"\x00not msgpack")
        time.sleep(0.2)
        assert collector.of(RobotStatus, "gp4-a1")[-1].mode == "stopped"
        # Permits again: it resumes.
        pump.running.set()
        t_resume = now_ns()
        assert wait_until(lambda: any(s.mode == "moving" and s.stamp_ns > t_resume for s in collector.of(RobotStatus, "gp4-a1")), 5.0)
    finally:
        pump.close()
        shutdown.set()
        node.join(5)
        collector.sub.undeclare()
        session.close()
    assert not node.is_alive()
    assert not errors, errors


def test_subprocess_runs_the_demo_and_exits_on_sigterm(router):
    cell = load_cell("testbed")
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.testbed_sim", "--scenario", "deploy/scenarios/demo.toml", "--log-level", "WARNING",
         *router.client().to_argv()],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    session = zenoh.open(zenoh_config(router.client()))
    try:
        collector = Collector(session, cell.keys)
        assert wait_for_liveliness(session, cell.keys.alive("testbed_sim", "main"), 30.0)
        assert wait_until(lambda: len(collector.of(WorldState)) >= 10, 10.0)
        worlds = collector.of(WorldState)
        assert all(a.sim_time_ns < b.sim_time_ns for a, b in zip(worlds, worlds[1:]))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
        collector.sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        session.close()


def test_cli_rejects_a_bad_scenario(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('duration_s = 5\n[[actors]]\nid = "h"\nkind = "reach"\nrobot = "gp9"\nfrom_m = [0, 0, 1]\n')
    out = subprocess.run([sys.executable, "-m", "services.testbed_sim", "--scenario", str(bad), "--no-multicast-scouting"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "actors[h].robot" in out.stderr and "gp9" in out.stderr
