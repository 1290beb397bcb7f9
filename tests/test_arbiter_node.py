"""In-process Zenoh tests of the stop arbiter node against a router on a loopback port.

The arbiter runs in a thread; a Feeder session plays the sensors (real Detection messages),
the robots (joints, and stand-ins reporting 'stopped' without a valid permit) and the
liveliness tokens of every driver and planner.
"""

from __future__ import annotations

import time

import numpy as np

from conftest import wait_until
from common.signing import SigningKey
from services.stop_arbiter.incidents import read_incidents, read_lines, read_resets
from services.stop_arbiter.reset import main as reset_main
from services.stop_arbiter.reset import request_reset
from test_arbiter_support import NEAR_A1_ONLY, Feeder, arbiter_thread, cell_file, cell_variant, detection, make_keys

A = ("gp4-a1", "gp4-a2")
B = ("gp4-b1", "gp4-b2")
ALL = A + B

# The feeder shares this process (and its GIL) with the arbiter on a noisy 2-core machine; the
# wiring tests widen the detection and joint deadlines so that scheduling jitter of the fake
# sensors is not mistaken for the failure under test (the core tests pin the deadlines exactly).
def wide_cell():
    return cell_variant(detection_deadline_frames=15, joint_timeout_s=0.5)


# The arbiter's decisions, from the last permit of each robot (a late heartbeat under load
# lets a permit expire at the robot for a moment, which is not a decision of the arbiter).
def all_running(feeder: Feeder) -> bool:
    return all(feeder.allowed(r) for r in ALL)


def stopped_set(feeder: Feeder) -> set[str]:
    return {r for r in ALL if not feeder.allowed(r)}


def test_fails_closed_then_permits_with_a_heartbeat(router, tmp_path):
    cell = wide_cell()
    with Feeder(cell, router.client(), tokens=False) as feeder, arbiter_thread(cell, router.client(), tmp_path / "inc.jsonl"):
        assert wait_until(lambda: len(feeder.permits) == 4, 5)
        assert wait_until(lambda: feeder.states, 5)
        assert not any(p.allowed for p in feeder.permits.values())  # no liveliness yet: stop
        for s in cell.sensors:
            for service in ("plc_driver", "curtain_planner"):
                feeder.declare_token(service, s.id)
        assert wait_until(lambda: all_running(feeder), 10)
        with feeder.lock:
            start = len(feeder.permit_log)
        assert wait_until(lambda: len(feeder.permit_log) - start >= 4 * 25, 3)  # >= 50 Hz per robot, with slack
        with feeder.lock:
            recent = [p for _, p in feeder.permit_log[start:]]
        validity_ns = int(cell.safety.permit_validity_s * 1e9)
        assert all(p.valid_until_ns - p.stamp_ns == validity_ns for p in recent)
        stamps = [p.stamp_ns for p in recent if p.robot == "gp4-a1"]
        period_ns = 1e9 / cell.safety.permit_rate_hz
        # The heartbeat schedule, from the arbiter's own stamps (a loaded machine delays some beats).
        assert np.mean(np.diff(stamps)) <= 1.25 * period_ns
        assert wait_until(lambda: feeder.states[-1].states == ["RUNNING"] * 4, 3)


def test_intrusion_stops_only_the_threatened_robot_and_logs_the_incident(router, tmp_path):
    cell = wide_cell()
    log_path = tmp_path / "inc.jsonl"
    with Feeder(cell, router.client()) as feeder, arbiter_thread(cell, router.client(), log_path):
        assert wait_until(lambda: all_running(feeder), 10)
        feeder.hits["plc-blue"] = np.array([NEAR_A1_ONLY])
        assert wait_until(lambda: not feeder.allowed("gp4-a1"), 3)
        assert wait_until(lambda: any(i.robot_stopped_ns for i in feeder.incidents), 3)
        assert stopped_set(feeder) == {"gp4-a1"}
        first, done = feeder.incidents[0], feeder.incidents[-1]
        assert first.incident_id == done.incident_id and first.cause == "intrusion" and first.sensor == "plc-blue"
        assert 0 < first.first_hit_capture_ns < first.detection_ns <= first.permit_withdrawn_ns
        assert done.robot_stopped_ns >= first.permit_withdrawn_ns
        assert wait_until(lambda: any(s.states[0] == "STOPPED" for s in feeder.states), 3)
        feeder.hits.clear()
        assert wait_until(lambda: all_running(feeder), 5)  # auto resume after N clear frames
    records = read_incidents(log_path)
    assert list(records) == [first.incident_id]
    record = records[first.incident_id]
    assert record["event"] == "stopped" and record["robot_stopped_ns"] == done.robot_stopped_ns
    assert record["permit_withdrawn_ns"] == first.permit_withdrawn_ns
    assert np.allclose(record["hit_points_world"], [NEAR_A1_ONLY])
    assert [r["event"] for r in read_lines(log_path)] == ["stop", "stopped"]


def test_lost_liveliness_stops_that_sensors_robots(router, tmp_path):
    cell = wide_cell()
    with Feeder(cell, router.client()) as feeder, arbiter_thread(cell, router.client(), tmp_path / "inc.jsonl"):
        assert wait_until(lambda: all_running(feeder), 10)
        feeder.drop_token("curtain_planner", "plc-red")
        assert wait_until(lambda: stopped_set(feeder) == set(B), 3)
        assert wait_until(lambda: len(feeder.incidents) >= 2, 3)
        assert {i.cause for i in feeder.incidents} == {"liveliness"} and {i.robot for i in feeder.incidents} == set(B)
        feeder.declare_token("curtain_planner", "plc-red")
        assert wait_until(lambda: all_running(feeder), 5)


def test_silent_sensor_and_undecodable_detections_stop_its_robots(router, tmp_path):
    cell = wide_cell()
    with Feeder(cell, router.client()) as feeder, arbiter_thread(cell, router.client(), tmp_path / "inc.jsonl"):
        assert wait_until(lambda: all_running(feeder), 10)
        feeder.silent.add("plc-blue")
        assert wait_until(lambda: stopped_set(feeder) == set(A), 3)
        feeder.silent.discard("plc-blue")
        assert wait_until(lambda: all_running(feeder), 5)
        n = len(feeder.incidents)
        feeder.put(cell.keys.detections("plc-blue"), b"\x93garbage")
        assert wait_until(lambda: {i.robot for i in feeder.incidents[n:] if i.cause == "decode_error"} == set(A), 3)
        assert not any(i.robot in B for i in feeder.incidents[n:])
        assert wait_until(lambda: all_running(feeder), 5)  # the next valid detection clears it


def test_a_detection_of_another_sensor_on_a_key_counts_as_undecodable(router, tmp_path):
    cell = wide_cell()
    with Feeder(cell, router.client()) as feeder, arbiter_thread(cell, router.client(), tmp_path / "inc.jsonl"):
        assert wait_until(lambda: all_running(feeder), 10)
        feeder.put(cell.keys.detections("plc-red"), detection("plc-blue", 1, time.time_ns()))
        assert wait_until(lambda: any(i.cause == "decode_error" and i.robot in B for i in feeder.incidents), 3)


def test_manual_reset_over_the_bus(router, tmp_path):
    keydir = make_keys(tmp_path)
    path = cell_file(tmp_path, resume="manual", keys_dir=keydir.path)  # for the CLI, which needs only the keys
    cell = cell_variant(resume="manual", detection_deadline_frames=15, joint_timeout_s=0.5)
    opts = router.client()
    zflags = ["--connect", router.endpoint, "--no-multicast-scouting"]
    alice, _ = keydir.issue_operator_key("alice")
    keydir.issue_operator_key("bob")
    mallory = SigningKey.generate()  # nobody installed her key
    with Feeder(cell, opts) as feeder, arbiter_thread(cell, opts, tmp_path / "inc.jsonl", signing_keys=keydir):
        assert wait_until(lambda: len(feeder.permits) == 4, 5)
        # restart interlock: inputs are all good, yet nothing runs before a reset
        assert wait_until(lambda: "awaiting manual reset" in feeder.permits["gp4-a1"].reason, 5)
        assert not any(feeder.allowed(r) for r in ALL)
        reply = request_reset(cell, opts, "gp4-a1", "alice", 3.0, mallory)  # forged: refused, nothing moves
        assert reply is not None and not reply.accepted and "not authenticated" in reply.reason
        assert reset_main(["gp4-a1", "--operator", "carol", "--cell", path, *zflags]) == 2  # no key of hers: refused locally
        assert not any(feeder.allowed(r) for r in ALL)
        reply = request_reset(cell, opts, "gp4-a1", "alice", 3.0, alice)
        assert reply is not None and reply.accepted
        assert wait_until(lambda: feeder.allowed("gp4-a1"), 3)
        assert stopped_set(feeder) == {"gp4-a2", *B}
        feeder.hits["plc-blue"] = np.array([NEAR_A1_ONLY])
        assert wait_until(lambda: not feeder.allowed("gp4-a1"), 3)
        assert reset_main(["gp4-a1", "--operator", "bob", "--cell", path, *zflags]) == 1  # hits persist
        assert feeder.replies[-1].operator == "bob" and "intrusion" in feeder.replies[-1].reason
        feeder.hits.clear()
        assert wait_until(lambda: "awaiting manual reset" in feeder.permits["gp4-a1"].reason, 5)
        assert not feeder.allowed("gp4-a1")
        keydir.issue_operator_key("Bob O'Neil")  # installed while the arbiter runs
        assert reset_main(["gp4-a1", "--operator", "Bob O'Neil", "--cell", path, *zflags]) == 0
        assert wait_until(lambda: feeder.allowed("gp4-a1"), 3)
    resets = read_resets(tmp_path / "inc.jsonl")  # who reset what, with which key
    assert [(r["operator"], r["accepted"]) for r in resets] == [("alice", False), ("alice", True), ("bob", False), ("Bob O'Neil", True)]
    assert resets[1]["key_id"] == alice.key_id and resets[0]["key_id"] == mallory.key_id


def test_reset_without_an_arbiter_times_out(router, tmp_path):
    zflags = ["--connect", router.endpoint, "--no-multicast-scouting"]
    assert reset_main(["gp4-a1", "--operator", "carol", "--timeout-s", "0.5", *zflags]) == 2
