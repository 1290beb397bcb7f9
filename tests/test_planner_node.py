"""Curtain planner on the bus: in-process against the router fixture, plus one subprocess run."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.bus import Bus, Shutdown, now_ns, wait_for_liveliness, zenoh_config
from common.config import load_cell
from common.messages import JointState, SafetyCurtain, decode, encode
from common.signing import SigningKey, sign_permit
from conftest import wait_until
from services.curtain_planner.core import CurtainPlanner, JointSample
from common.runtime import run
from services.curtain_planner.node import NodeOptions, PlannerService
from test_arbiter_support import cell_variant

ROOT = Path(__file__).resolve().parent.parent
CELL = load_cell("testbed")
SENSOR = "plc-blue"
ROBOTS = ("gp4-a1", "gp4-a2")
Q = np.array([0.2, 0.3, 0.1, 0.0, 0.5, 0.0])


def joint_msg(robot: str, stamp_ns: int, seq: int, q=Q) -> JointState:
    return JointState(stamp_ns=stamp_ns, seq=seq, robot=robot, names=list(CELL.robot_models[robot].joint_names), position=q, velocity=np.zeros(6))


class Curtains:
    """Collects decoded curtains of one sensor in a test session."""

    def __init__(self, bus: Bus):
        self.items: list[tuple[int, SafetyCurtain]] = []
        self._lock = threading.Lock()

        def on_sample(sample):
            msg = decode(sample.payload.to_bytes())
            with self._lock:
                self.items.append((time.time_ns(), msg))

        self._sub = bus.session.declare_subscriber(CELL.keys.curtain(SENSOR), on_sample)

    def after(self, t_ns: int) -> list[SafetyCurtain]:
        with self._lock:
            return [m for t, m in self.items if m.stamp_ns > t_ns]

    def close(self):
        self._sub.undeclare()


@pytest.fixture
def planner_thread(router):
    shutdown = Shutdown(install=False)
    planner = CurtainPlanner.from_cell(CELL, SENSOR)
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("rc", run(PlannerService(CELL, SENSOR, planner, NodeOptions(rate_hz=50)), router.client(), shutdown=shutdown)), daemon=True)
    thread.start()
    try:
        yield planner
    finally:
        shutdown.set()
        thread.join(timeout=5)
        assert not thread.is_alive() and result.get("rc") == 0


def test_joints_in_curtains_out_with_stamps_and_owners(router, planner_thread):
    with Bus(router.client(), CELL.keys, "test", "client") as bus:
        assert wait_for_liveliness(bus.session, CELL.keys.alive("curtain_planner", SENSOR), 10.0)
        curtains = Curtains(bus)
        pubs = {r: bus.publisher(CELL.keys.joints(r), {}) for r in ROBOTS}
        stamps: dict[str, int] = {}
        published: dict[str, set[int]] = {r: set() for r in ROBOTS}

        def publish_both(seq: int) -> None:
            for r in ROBOTS:
                stamps[r] = now_ns()
                published[r].add(stamps[r])
                pubs[r].put(joint_msg(r, stamps[r], seq))

        # Before any joints: curtains come, both robots flagged, nothing owned.
        assert wait_until(lambda: curtains.after(0), 10.0)
        first = curtains.after(0)[0]
        assert set(first.flagged_robots) == set(ROBOTS) and np.all(first.owners == -1)
        assert first.joint_stamps_ns == [0, 0]

        # Joints at 50 Hz (a busy machine may delay one planning tick past the joint timeout)
        t_pub = now_ns()
        good: list[SafetyCurtain] = []
        deadline = time.monotonic() + 10.0
        seq = 0
        while not good and time.monotonic() < deadline:
            publish_both(seq)
            seq += 1
            time.sleep(0.02)
            good = [c for c in curtains.after(t_pub) if not c.flagged_robots]
        assert good
        c = good[0]
        assert c.sensor == SENSOR and c.robots == list(ROBOTS)
        # the stamps are those of joint messages we sent, the newest each when it was planned
        assert all(c.joint_stamps_ns[k] in published[r] for k, r in enumerate(ROBOTS))
        assert c.target_capture_ns > c.joint_stamps_ns[0]
        assert c.feasible and c.margin_m > 0.5 and c.plan_ns > 0
        assert set(np.unique(c.owners)) >= {0, 1}
        assert c.ranges_m.dtype == np.float32 and c.ranges_m.shape == (512,)
        # the owners match the core's own plan for these joints
        same = {r: JointSample(tuple(CELL.robot_models[r].joint_names), Q, np.zeros(6), c.joint_stamps_ns[k]) for k, r in enumerate(ROBOTS)}
        expect = CurtainPlanner.from_cell(CELL, SENSOR).plan(same, max(c.joint_stamps_ns), target_capture_ns=c.target_capture_ns)
        assert not expect.flagged
        np.testing.assert_array_equal(c.owners, expect.owners, err_msg=f"margins {c.margin_m} {expect.margin_m}")

        # Stop a2's stream: once its joints age past the timeout, a2 is flagged, a1 goes on.
        deadline = time.monotonic() + 5.0
        stale_seen = None
        while time.monotonic() < deadline and stale_seen is None:
            stamps["gp4-a1"] = now_ns()
            pubs["gp4-a1"].put(joint_msg("gp4-a1", stamps["gp4-a1"], seq))
            seq += 1
            time.sleep(0.02)
            for cur in curtains.after(stamps["gp4-a1"]):
                if cur.flagged_robots == ["gp4-a2"]:
                    stale_seen = cur
        assert stale_seen is not None
        assert stale_seen.joint_stamps_ns[1] == 0 and stale_seen.joint_stamps_ns[0] > 0
        assert np.any(stale_seen.owners == 0) and not np.any(stale_seen.owners == 1)

        # A malformed joint message flags the robot at once (no waiting for the timeout).
        bus.session.put(CELL.keys.joints("gp4-a1"), b"\x93garbage")
        t_bad = now_ns()
        assert wait_until(lambda: any("gp4-a1" in cur.flagged_robots for cur in curtains.after(t_bad)), 5.0)
        # Joints for the wrong robot on a1's key: flagged too.
        pubs["gp4-a1"].put(joint_msg("gp4-a2", now_ns(), seq))
        t_wrong = now_ns()
        assert wait_until(lambda: any("gp4-a1" in cur.flagged_robots for cur in curtains.after(t_wrong)), 5.0)
        curtains.close()


def test_with_the_zone_check_a_permit_withdrawn_sweeps_the_robots_zone(router):
    """zone_check_shells = 3: the node reads a1's permits; withdrawn, with a1 at rest, its part
    of the curtain cycles through the shells; granted again, it is protective."""
    cell = cell_variant(zone_check_shells=3)
    shutdown = Shutdown(install=False)
    planner = CurtainPlanner.from_cell(cell, SENSOR)
    service = PlannerService(cell, SENSOR, planner, NodeOptions(rate_hz=50))
    assert cell.keys.permit("gp4-a1") in {inp.key for inp in service.inputs()}
    thread = threading.Thread(target=lambda: run(service, router.client(), shutdown=shutdown), daemon=True)
    thread.start()
    key = SigningKey.generate()
    try:
        with Bus(router.client(), cell.keys, "test", "client") as bus:
            assert wait_for_liveliness(bus.session, cell.keys.alive("curtain_planner", SENSOR), 10.0)
            curtains = Curtains(bus)
            joints = {r: bus.publisher(cell.keys.joints(r), {}) for r in ROBOTS}
            permit = bus.publisher(cell.keys.permit("gp4-a1"), {})

            def feed(allowed: bool, seq: int) -> None:
                for r in ROBOTS:
                    joints[r].put(joint_msg(r, now_ns(), seq))
                t = now_ns()
                permit.put(sign_permit(key, cell.name, stamp_ns=t, seq=seq + 1, robot="gp4-a1", allowed=allowed, reason="test", valid_until_ns=t + 60_000_000))

            t0, seq, deadline = now_ns(), 0, time.monotonic() + 10.0
            while time.monotonic() < deadline and len({c.shells[0] for c in curtains.after(t0) if c.shells}) < 4:
                feed(False, seq)
                seq += 1
                time.sleep(0.02)
            held = [c for c in curtains.after(t0) if c.shells]
            assert {c.shells[0] for c in held} == {-1, 0, 1, 2} and all(c.shells[1] == -1 for c in held)
            t1 = now_ns()
            for _ in range(20):
                feed(True, seq)
                seq += 1
                time.sleep(0.02)
            assert [c.shells for c in curtains.after(t1)][-5:] == [[-1, -1]] * 5
            curtains.close()
    finally:
        shutdown.set()
        thread.join(timeout=5)
        assert not thread.is_alive()


def test_planner_process_starts_serves_and_stops_on_sigterm(router):
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.curtain_planner", "--sensor", "plc-red", "--connect", router.endpoint, "--no-multicast-scouting", "--rate-hz", "20", "--log-level", "WARNING"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        session = zenoh.open(zenoh_config(router.client()))
        try:
            assert wait_for_liveliness(session, CELL.keys.alive("curtain_planner", "plc-red"), 20.0)
            got = []
            sub = session.declare_subscriber(CELL.keys.curtain("plc-red"), lambda s: got.append(decode(s.payload.to_bytes())))
            session.put(CELL.keys.joints("gp4-b1"), encode(joint_msg("gp4-b1", now_ns(), 0)))
            assert wait_until(lambda: len(got) >= 3, 10.0)
            assert all(c.robots == ["gp4-b1", "gp4-b2"] for c in got)
            assert "gp4-b2" in got[-1].flagged_robots
            sub.undeclare()
        finally:
            session.close()
        proc.terminate()
        assert proc.wait(timeout=5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
