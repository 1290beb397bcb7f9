"""Pure-core tests of the stop arbiter: debounce, mapping, watchdogs, resume, incidents.

No network: every event carries its simulated receive time (see test_arbiter_support.Clock).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.messages import StopCause, decode, encode
from services.stop_arbiter.core import RUNNING, STOPPED, STOPPING, Arbiter, default_margin_m, safety_gap_frames
from test_arbiter_support import (
    HOME,
    tool_point,
    FAR_ALONG_Y,
    NEAR_A1_ONLY,
    NEAR_BOTH_A,
    T0,
    Clock,
    base_cell,
    cell_variant,
    curtain,
    detection,
    distance,
    health,
    joints,
    projected_hull_distance,
    reset,
    status,
)

A = ("gp4-a1", "gp4-a2")
B = ("gp4-b1", "gp4-b2")
ALL = A + B
HIT_A1 = {"plc-blue": np.array([NEAR_A1_ONLY])}


def only_stopped(clock: Clock, robots) -> bool:
    return {r for r, ok in clock.permitted().items() if not ok} == set(robots)


def running(clock: Clock) -> Clock:
    clock.warm_up()
    return clock


# ------------------------------------------------------------------ geometry preconditions


def test_reference_points_are_where_the_tests_need_them():
    cell = base_cell()
    reach = default_margin_m(cell, "gp4-a1", 1 / 60) + cell.safety.position_uncertainty_m
    assert distance("gp4-a1", NEAR_A1_ONLY)[0] < reach
    assert distance("gp4-a2", NEAR_A1_ONLY)[0] > reach + 0.2
    assert projected_hull_distance("plc-blue", "gp4-a2", NEAR_A1_ONLY)[0] > reach + 0.2
    assert max(distance(r, NEAR_BOTH_A)[0] for r in A) < reach
    assert min(distance(r, FAR_ALONG_Y)[0] for r in ALL) > 2 * reach


def test_safety_gap_of_a_schedule():
    assert safety_gap_frames(["safety"]) == 2
    assert safety_gap_frames(["safety", "safety", "safety", "sweep"]) == 3
    assert safety_gap_frames(["safety", "sweep", "sweep", "safety", "random"]) == 4


# ------------------------------------------------------------------ start-up


def test_every_robot_starts_stopped_and_needs_every_input():
    clock = Clock()
    assert not any(clock.permitted().values())
    assert all(clock.arbiter.state_of(r) == STOPPING for r in ALL)
    clock.warm_up()
    assert all(clock.permitted().values())


@pytest.mark.parametrize("missing", ["plc_driver", "curtain_planner", "joints", "detections"])
def test_start_up_waits_for_each_input(missing):
    clock = Clock(live=False)
    for s in ("plc-blue", "plc-red"):
        for service in ("plc_driver", "curtain_planner"):
            if not (service == missing and s == "plc-blue"):
                clock.arbiter.on_liveliness(service, s, True, clock.now)
    if missing == "joints":
        clock.silent_joints.add("gp4-a1")
    if missing == "detections":
        clock.silent_sensors.add("plc-blue")
    clock.frame()
    clock.report_stopped()
    clock.frames(40)
    expected = {"gp4-a1"} if missing == "joints" else set(A)
    assert only_stopped(clock, expected)
    assert not clock.incidents()  # never running: nothing to report as a stop


def test_start_up_needs_clear_frames_from_every_guard():
    clock = Clock()
    clock.frame()
    clock.report_stopped()
    n = clock.cell.safety.resume_clear_frames
    clock.frames(n - 2)
    assert not any(clock.permitted().values())
    clock.frames(2)
    assert all(clock.permitted().values())


# ------------------------------------------------------------------ debounce


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 4), st.integers(1, 3)), min_size=1, max_size=6))
def test_interference_bursts_of_one_to_four_frames_never_stop(bursts):
    clock = running(Clock())
    for hit_frames, gap_frames in bursts:
        clock.frames(hit_frames, hits=HIT_A1)
        clock.frames(gap_frames)
        assert all(clock.permitted().values())
    assert not clock.incidents()


def test_five_consecutive_hit_frames_stop():
    clock = running(Clock())
    clock.frames(4, hits=HIT_A1)
    assert all(clock.permitted().values())
    acts = clock.frame(hits=HIT_A1)
    assert only_stopped(clock, ["gp4-a1"])
    assert [p.robot for p in acts.permits] == ["gp4-a1"] and not acts.permits[0].allowed


@pytest.mark.parametrize("cell", [cell_variant(strict=True), cell_variant(debounce_frames=0), cell_variant(robots={"gp4-a1": {"strict": True}})])
def test_strict_mode_stops_on_the_first_frame(cell):
    clock = running(Clock(cell))
    clock.frame(hits=HIT_A1)
    assert only_stopped(clock, ["gp4-a1"])


def test_debounce_is_per_robot():
    cell = cell_variant(robots={"gp4-a1": {"debounce_frames": 2}})
    clock = running(Clock(cell))
    clock.frames(2, hits=HIT_A1)
    assert all(clock.permitted().values())
    clock.frame(hits=HIT_A1)
    assert only_stopped(clock, ["gp4-a1"])


def test_non_safety_frames_neither_count_nor_break_a_run():
    clock = running(Clock())
    clock.frames(4, hits=HIT_A1)
    clock.frames(3, hits=HIT_A1, kind="sweep")  # a sweep images the scene: not an intrusion
    assert all(clock.permitted().values())
    clock.frame(hits=HIT_A1)
    assert only_stopped(clock, ["gp4-a1"])


# ------------------------------------------------------------------ hit -> robot mapping


def test_a_hit_near_robot_a_does_not_stop_robot_b_of_the_same_sensor():
    clock = running(Clock())
    clock.frames(10, hits=HIT_A1)
    assert only_stopped(clock, ["gp4-a1"])


def test_a_hit_near_two_robots_threatens_both():
    clock = running(Clock())
    clock.frames(5, hits={"plc-blue": np.array([NEAR_BOTH_A])})
    assert only_stopped(clock, A)
    assert sorted(i.robot for i in clock.incidents()) == sorted(A)


def test_a_hit_far_along_the_curtain_from_every_robot_does_not_stop():
    clock = running(Clock())
    clock.frames(10, hits={"plc-blue": np.array([FAR_ALONG_Y])}, owners={"plc-blue": [0]})
    assert all(clock.permitted().values())
    assert clock.arbiter.unmapped_hits == 10


def test_the_column_owner_decides_when_joints_are_missing():
    clock = running(Clock())
    arb = clock.arbiter
    det = detection("plc-blue", 99, clock.now, [FAR_ALONG_Y, FAR_ALONG_Y, FAR_ALONG_Y], owners=[0, 1, -1])
    assert arb.threatened("plc-blue", det, clock.now) == {}
    clock.silent_joints.add("gp4-a1")
    clock.advance(int(clock.cell.safety.joint_timeout_s * 1e9) + 1)
    arb.on_joints(joints("gp4-a2", clock.now), clock.now)
    threatened = arb.threatened("plc-blue", det, clock.now)
    assert list(threatened) == ["gp4-a1"]
    assert threatened["gp4-a1"].tolist() == [True, False, True]  # its column, and no owner: fail closed


def test_a_larger_curtain_margin_widens_the_protective_distance():
    clock = running(Clock())
    arb = clock.arbiter
    point = NEAR_A1_ONLY + np.array([-0.6, 0.0, 0.0])  # 0.9 m behind gp4-a1
    det = detection("plc-blue", 99, clock.now, [point], owners=[-1])  # by distance alone
    assert "gp4-a1" not in arb.threatened("plc-blue", det, clock.now)
    arb.on_curtain(curtain("plc-blue", clock.now, margin_m=1.0), clock.now)
    assert "gp4-a1" in arb.threatened("plc-blue", det, clock.now)


def test_hits_follow_the_robot_through_its_joints():
    clock = running(Clock())
    arb = clock.arbiter
    q = np.array([np.pi / 2, 0, 0, 0, 0, 0])  # gp4-a1 turned to face +y
    point = np.array([2.2, 3.95, 1.6])  # 0.76 m from the turned arm, 1.03 m from it at home
    det = detection("plc-blue", 99, clock.now, [point], owners=[-1])
    assert "gp4-a1" not in arb.threatened("plc-blue", det, clock.now)
    arb.on_joints(joints("gp4-a1", clock.now + 1, q), clock.now + 1)
    assert "gp4-a1" in arb.threatened("plc-blue", det, clock.now)


# ------------------------------------------------------------------ watchdogs


def _heartbeat_ns(clock: Clock) -> int:
    return int(1e9 / clock.cell.safety.permit_rate_hz)


def test_stale_detections_stop_only_the_guarded_robots_within_deadline_plus_a_beat():
    clock = running(Clock())
    deadline_ns = int(clock.cell.safety.detection_deadline_frames * clock.period_ns)
    last = clock.now
    clock.silent_sensors.add("plc-blue")
    beat = _heartbeat_ns(clock)
    while clock.now + beat <= last + deadline_ns:
        clock.advance(beat)
        assert all(clock.permitted().values())
        for r in ALL:
            clock.arbiter.on_joints(joints(r, clock.now), clock.now)
        for s in ("plc-red",):
            clock.arbiter.on_detection(detection(s, 1, clock.now), clock.now)
    clock.advance(beat)
    assert clock.now <= last + deadline_ns + beat
    assert only_stopped(clock, A)
    assert {i.cause for i in clock.incidents()} == {"stale_detections"}


def test_sweep_only_frames_stop_by_the_safety_frame_deadline():
    clock = running(Clock())
    clock.frames(12, kind="sweep")
    assert not any(clock.permitted().values())
    assert {i.cause for i in clock.incidents()} == {"no_safety_frames"}


@pytest.mark.parametrize(
    "event, cause",
    [
        (lambda c: c.arbiter.on_detection(detection("plc-blue", 500, c.now, healthy=False), c.now), "health_fault"),
        (lambda c: c.arbiter.on_health(health("plc-blue", c.now, fault="reference sheet 40% dark"), c.now), "health_fault"),
        (lambda c: c.arbiter.on_health(health("plc-blue", c.now, galvo_ok=False), c.now), "health_fault"),
        (lambda c: c.arbiter.on_liveliness("plc_driver", "plc-blue", False, c.now), "liveliness"),
        (lambda c: c.arbiter.on_liveliness("curtain_planner", "plc-blue", False, c.now), "liveliness"),
        (lambda c: c.arbiter.on_detection(detection("plc-blue", 500, c.now, curtain_age_ns=int(0.2e9)), c.now), "curtain_stale"),
        (lambda c: c.arbiter.on_detection(detection("plc-blue", 500, c.now, curtain_seq=-1), c.now), "curtain_stale"),
        (lambda c: c.arbiter.on_detection(detection("plc-blue", 500, c.now, uncovered=["gp4-a1", "gp4-a2"]), c.now), "uncovered"),
        (lambda c: c.arbiter.on_curtain(curtain("plc-blue", c.now, flagged=["gp4-a1", "gp4-a2"]), c.now), "curtain_flagged"),
        (lambda c: c.arbiter.on_decode_error(c.cell.keys.detections("plc-blue"), c.now), "decode_error"),
        (lambda c: c.arbiter.on_decode_error(c.cell.keys.health("plc-blue"), c.now), "decode_error"),
        (lambda c: c.arbiter.on_decode_error(c.cell.keys.curtain("plc-blue"), c.now), "decode_error"),
    ],
)
def test_each_sensor_watchdog_stops_exactly_that_sensors_robots_at_once(event, cause):
    clock = running(Clock())
    clock.now += 1_000_000  # the event comes after the last frame (a replay would be ignored)
    acts = event(clock)
    assert only_stopped(clock, A)
    assert sorted(p.robot for p in acts.permits) == sorted(A) and not any(p.allowed for p in acts.permits)
    assert [i.cause for i in acts.incidents] == [cause, cause]


@pytest.mark.parametrize(
    "event, cause",
    [
        (lambda c: c.arbiter.on_decode_error(c.cell.keys.joints("gp4-a1"), c.now), "decode_error"),
        (lambda c: c.arbiter.on_joints(joints("gp4-a1", c.now, np.array([0, 0, 0, 0, 4.0, 0])), c.now), "joints"),  # out of limits
        (lambda c: c.arbiter.on_joints(joints("gp4-a1", c.now, np.zeros(6), names=["a", "b", "c", "d", "e", "f"]), c.now), "joints"),
        (lambda c: c.arbiter.on_joints(joints("gp4-a1", c.now + 1), c.now + int(0.5e9)), "joints"),  # stale at receipt
    ],
)
def test_bad_joints_stop_only_that_robot(event, cause):
    clock = running(Clock())
    clock.now += 1_000_000
    clock.record(event(clock))
    assert only_stopped(clock, ["gp4-a1"])
    assert [i.cause for i in clock.incidents()] == [cause]


def test_stale_joints_stop_only_that_robot_within_timeout_plus_a_beat():
    clock = running(Clock())
    clock.silent_joints.add("gp4-a1")
    last = clock.now
    timeout_ns = int(clock.cell.safety.joint_timeout_s * 1e9)
    while clock.now + clock.period_ns <= last + timeout_ns:
        clock.frame()
        assert all(clock.permitted().values())
    clock.frame()
    assert clock.now <= last + timeout_ns + _heartbeat_ns(clock)
    assert only_stopped(clock, ["gp4-a1"])
    assert [i.cause for i in clock.incidents()] == ["joints"]


def test_other_keys_failing_to_decode_stop_nothing():
    clock = running(Clock())
    clock.arbiter.on_decode_error(clock.cell.keys.status("gp4-a1"), clock.now)
    clock.arbiter.on_decode_error(clock.cell.keys.arbiter_reset, clock.now)
    assert all(clock.permitted().values())


# ------------------------------------------------------------------ state machine and resume


def test_state_machine_running_stopping_stopped_running():
    clock = running(Clock())
    arb = clock.arbiter
    clock.frames(5, hits=HIT_A1)
    assert arb.state_of("gp4-a1") == STOPPING
    clock.report_stopped(["gp4-a1"])
    assert arb.state_of("gp4-a1") == STOPPED
    n = clock.cell.safety.resume_clear_frames
    clock.frames(n - 1)
    assert arb.state_of("gp4-a1") == STOPPED
    acts = clock.frame()
    assert arb.state_of("gp4-a1") == RUNNING
    assert [p.robot for p in acts.permits] == ["gp4-a1"] and acts.permits[0].allowed and acts.state_changed
    msg = arb.state_message(clock.now)
    assert msg.states == [RUNNING] * 4 and msg.causes == [""] * 4


def test_hits_during_the_clear_run_restart_it():
    clock = running(Clock())
    clock.frames(5, hits=HIT_A1)
    clock.report_stopped(["gp4-a1"])
    n = clock.cell.safety.resume_clear_frames
    clock.frames(n - 1)
    clock.frame(hits=HIT_A1)
    clock.frames(n - 1)
    assert not clock.arbiter.permitted("gp4-a1")
    clock.frame()
    assert clock.arbiter.permitted("gp4-a1")
    assert len({i.incident_id for i in clock.incidents()}) == 1  # a hit while stopped is no new stop


MISSED = "no curtain submitted before the exposure"


def test_missed_slots_vouch_for_nothing_and_stop_once_they_outlast_the_deadline():
    clock = running(Clock())
    # a missed slot names every guarded robot uncovered (for a reader that knows no better)
    clock.frames(2, missed=MISSED, uncovered=list(ALL))
    assert all(clock.permitted().values())  # within the detection deadline, as a gap would be
    clock.frames(3, missed=MISSED, uncovered=list(ALL))
    assert not any(clock.permitted().values())
    incidents = clock.incidents()
    assert {i.cause for i in incidents} == {"stale_detections"}
    assert all("slots missed" in i.detail for i in incidents)


def test_a_zone_checked_robot_resumes_only_once_every_shell_came_back_clear():
    """safety.zone_check_shells = 3: plc-blue's curtains carry shells; after an intrusion stop
    gp4-a1 waits, past its clear frames, until shells 0, 1 and 2 of its zone were each imaged
    clear since the last hit; a hit on a shell starts the check again."""
    clock = running(Clock(cell_variant(zone_check_shells=3)))
    clock.frames(3, shells=[-1, -1])  # a planner that sweeps: every robot protective while it runs
    limit = clock.arbiter.robots["gp4-a1"].runs["plc-blue"].limit
    clock.frames(limit, hits=HIT_A1, shells=[-1, -1])
    assert only_stopped(clock, ["gp4-a1"])
    clock.report_stopped(["gp4-a1"])
    clock.frames(2 * clock.cell.safety.resume_clear_frames, shells=[-1, -1])
    assert not clock.arbiter.permitted("gp4-a1")
    assert "waiting for the zone check: plc-blue 0/3 shells clear" in clock.arbiter.blocking("gp4-a1", clock.now)
    clock.frame(shells=[0, -1])
    clock.frame(shells=[1, -1])
    clock.frame(hits=HIT_A1, shells=[1, -1])  # a hand behind the curtain, seen on shell 1
    clock.frames(clock.cell.safety.resume_clear_frames, shells=[2, -1])
    assert not clock.arbiter.permitted("gp4-a1")
    assert "plc-blue 1/3 shells clear" in clock.arbiter.blocking("gp4-a1", clock.now)
    clock.frame(shells=[0, -1])
    assert not clock.arbiter.permitted("gp4-a1")
    clock.frame(shells=[1, -1])
    assert clock.arbiter.permitted("gp4-a1")


def test_a_missed_slot_is_no_clear_frame_and_a_hit_run_goes_on_through_it():
    clock = running(Clock())
    clock.frames(3, hits=HIT_A1)
    clock.frame(missed=MISSED)  # the intruder is presumed still there
    assert clock.arbiter.permitted("gp4-a1")
    clock.frame(hits=HIT_A1)  # the fifth frame of the run
    assert not clock.arbiter.permitted("gp4-a1")
    clock.report_stopped(["gp4-a1"])
    n = clock.cell.safety.resume_clear_frames
    clock.frames(n - 1)
    clock.frame(missed=MISSED)  # breaks the clear run
    clock.frames(n - 1)
    assert not clock.arbiter.permitted("gp4-a1")
    clock.frame()
    assert clock.arbiter.permitted("gp4-a1")


def test_a_robot_without_status_resumes_only_after_its_stopping_time():
    clock = running(Clock())
    arb = clock.arbiter
    clock.frames(5, hits=HIT_A1)
    withdrawn = clock.now
    grace_ns = int((clock.cell.stopping_time_s("gp4-a1") + clock.cell.safety.permit_timeout_s) * 1e9)
    while clock.now + clock.period_ns < withdrawn + grace_ns:
        clock.frame()
        assert arb.state_of("gp4-a1") == STOPPING
    clock.frames(2)
    assert arb.state_of("gp4-a1") == RUNNING


def test_watchdog_stop_resumes_after_n_clear_frames_once_the_cause_cleared():
    clock = running(Clock())
    arb = clock.arbiter
    arb.on_health(health("plc-blue", clock.now, fault="laser power low"), clock.now)
    clock.report_stopped(A)
    clock.frames(30)
    assert only_stopped(clock, A)
    assert "laser power low" in arb.blocking("gp4-a1", clock.now)
    arb.on_health(health("plc-blue", clock.now), clock.now)
    clock.frames(clock.cell.safety.resume_clear_frames - 1)
    assert only_stopped(clock, A)
    clock.frame()
    assert all(clock.permitted().values())


def test_a_fault_status_holds_the_robot_stopped_until_a_status_without_it():
    # what a ROS 2 bridge reports when the robot's stop service call failed
    clock = running(Clock())
    arb = clock.arbiter
    arb.on_status(status("gp4-b2", clock.now, mode="fault"), clock.now)
    clock.frames(30)
    assert only_stopped(clock, ["gp4-b2"])
    assert "stop path failed" in arb.blocking("gp4-b2", clock.now)
    assert arb.state_of("gp4-b2") == STOPPING  # a fault is not a report of standing still
    arb.on_status(status("gp4-b2", clock.now, mode="stopped"), clock.now)
    assert arb.state_of("gp4-b2") == STOPPED
    clock.frames(clock.cell.safety.resume_clear_frames)
    assert all(clock.permitted().values())


def test_manual_reset_is_refused_while_the_cause_persists_and_accepted_after():
    cell = cell_variant(resume="manual")
    clock = running(Clock(cell))
    arb = clock.arbiter
    clock.frames(5, hits=HIT_A1)
    clock.report_stopped(["gp4-a1"])
    acts = arb.on_reset(reset("gp4-a1", clock.now), clock.now)
    assert not acts.replies[0].accepted and "intrusion" in acts.replies[0].reason
    clock.frames(40, hits=HIT_A1)
    acts = arb.on_reset(reset("gp4-a1", clock.now), clock.now)
    assert not acts.replies[0].accepted and "intrusion" in acts.replies[0].reason
    clock.frames(40)  # clear for long: a manual robot still waits
    assert not arb.permitted("gp4-a1") and arb.blocking("gp4-a1", clock.now) == "awaiting manual reset"
    acts = arb.on_reset(reset("gp4-a1", clock.now), clock.now)
    assert acts.replies[0].accepted and arb.permitted("gp4-a1")
    assert [p.robot for p in acts.permits] == ["gp4-a1"] and acts.permits[0].allowed


def test_manual_reset_names_a_watchdog_cause():
    cell = cell_variant(robots={"gp4-b1": {"resume": "manual"}})
    clock = running(Clock(cell))
    arb = clock.arbiter
    arb.on_liveliness("plc_driver", "plc-red", False, clock.now)
    clock.report_stopped(B)
    clock.frames(20)
    reply = arb.on_reset(reset("gp4-b1", clock.now), clock.now).replies[0]
    assert not reply.accepted and "plc_driver" in reply.reason
    reply = arb.on_reset(reset("gp4-b2", clock.now), clock.now).replies[0]
    assert not reply.accepted and "auto" in reply.reason
    arb.on_liveliness("plc_driver", "plc-red", True, clock.now)
    clock.frames(clock.cell.safety.resume_clear_frames)
    assert arb.permitted("gp4-b2") and not arb.permitted("gp4-b1")
    assert arb.on_reset(reset("gp4-b1", clock.now), clock.now).replies[0].accepted


def test_a_restarted_arbiter_under_manual_reset_waits_for_a_reset():
    cell = cell_variant(resume="manual")
    clock = Clock(cell)
    clock.frame()
    clock.report_stopped()
    clock.frames(60)
    assert not any(clock.permitted().values())
    assert all(clock.arbiter.blocking(r, clock.now) == "awaiting manual reset" for r in ALL)
    reply = clock.arbiter.on_reset(reset("gp4-a2", clock.now), clock.now).replies[0]
    assert reply.accepted and only_stopped(clock, ["gp4-a1", *B])


def test_reset_of_an_unknown_robot_is_refused():
    clock = running(Clock(cell_variant(resume="manual")))
    reply = clock.arbiter.on_reset(reset("gp4-zz", clock.now), clock.now).replies[0]
    assert not reply.accepted and "unknown robot" in reply.reason


# ------------------------------------------------------------------ permits and incidents


def test_permits_carry_a_short_validity_and_a_reason():
    clock = running(Clock())
    permit = clock.arbiter.permit("gp4-a1", clock.now)
    assert permit.allowed and permit.valid_until_ns == clock.now + int(clock.cell.safety.permit_validity_s * 1e9)
    clock.frames(5, hits=HIT_A1)
    permit = clock.arbiter.permit("gp4-a1", clock.now)
    assert not permit.allowed and "intrusion" in permit.reason
    assert decode(encode(permit)) == permit
    seqs = [clock.arbiter.permit("gp4-a2", clock.now).seq for _ in range(3)]
    assert seqs == sorted(set(seqs))


def test_one_incident_per_stop_with_its_timeline():
    clock = running(Clock())
    clock.frame()
    first = clock.now
    clock.frames(5, hits=HIT_A1)
    tripped = clock.now
    (incident,) = clock.incidents()
    assert incident.robot == "gp4-a1" and incident.cause == "intrusion" and incident.sensor == "plc-blue"
    assert incident.first_hit_capture_ns == first + clock.period_ns - 1_000_000  # capture of the run's first frame
    assert incident.detection_ns == tripped and incident.permit_withdrawn_ns == tripped and incident.robot_stopped_ns == 0
    assert np.allclose(incident.hit_points_world, [NEAR_A1_ONLY])
    clock.frames(3, hits=HIT_A1)
    clock.now += 1000
    acts = clock.report_stopped(["gp4-a1"])
    (update,) = acts.incidents
    assert update.incident_id == incident.incident_id and update.robot_stopped_ns == clock.now
    assert update.detection_ns == incident.detection_ns
    assert not clock.report_stopped(["gp4-a1"]).incidents  # only once
    clock.frames(12)
    clock.frames(5, hits=HIT_A1)
    ids = {i.incident_id for i in clock.incidents()}
    assert len(ids) == 2  # a second stop is a second incident


def test_set_withdrawn_updates_the_open_incident():
    clock = running(Clock())
    (incident,) = clock.frames(5, hits=HIT_A1).incidents
    updated = clock.arbiter.set_withdrawn(incident.incident_id, clock.now + 5)
    assert updated.permit_withdrawn_ns == clock.now + 5
    (done,) = clock.report_stopped(["gp4-a1"]).incidents
    assert done.permit_withdrawn_ns == clock.now + 5


def test_unknown_sources_are_ignored():
    clock = running(Clock())
    arb = clock.arbiter
    assert not arb.on_liveliness("plc_driver", "plc-green", False, clock.now)
    assert not arb.on_liveliness("reconstructor", "plc-blue", False, clock.now)
    assert not arb.on_status(status("gp4-zz", clock.now), clock.now)
    assert all(clock.permitted().values())


def test_arbiter_start_time_is_the_withdrawal_of_every_robot():
    arb = Arbiter(base_cell(), T0)
    assert all(arb.state_of(r) == STOPPING for r in ALL)
    assert "no joint data yet" in arb.blocking("gp4-a1", T0)


@settings(max_examples=40, deadline=None)
@given(gap_ns=st.integers(0, 200_000_000))
def test_a_silent_sensor_stops_its_robots_exactly_when_its_deadline_passes(gap_ns):
    clock = running(Clock())
    arb = clock.arbiter
    last = clock.now
    deadline_ns = arb.sensors["plc-blue"].deadline_ns
    t = last + gap_ns
    for r in ALL:
        arb.on_joints(joints(r, t), t)
    arb.on_detection(detection("plc-red", 10_000, t), t)
    arb.tick(t)
    assert arb.permitted("gp4-a1") == (gap_ns <= deadline_ns)
    assert arb.permitted("gp4-b1")


def test_a_corrupted_health_message_is_cleared_by_the_next_healthy_frame():
    clock = running(Clock())
    clock.arbiter.on_decode_error(clock.cell.keys.health("plc-blue"), clock.now)
    assert only_stopped(clock, A)
    clock.report_stopped(A)
    clock.frames(clock.cell.safety.resume_clear_frames + 1)
    assert all(clock.permitted().values())
    clock.arbiter.on_decode_error(clock.cell.keys.health("plc-blue"), clock.now)
    clock.report_stopped(A)
    clock.frames(20, healthy=False)  # (every sensor: plc-red's robots stop for that too)
    assert "decode_error" in {c.kind for c in clock.arbiter.causes_of("gp4-a1")}  # an unhealthy frame vouches for nothing


def test_a_health_fault_is_cleared_only_by_the_kind_of_message_that_raised_it():
    clock = running(Clock())
    clock.now += 1_000_000
    clock.arbiter.on_health(health("plc-blue", clock.now, fault="reference sheet 40% dark"), clock.now)
    clock.report_stopped(A)
    clock.frames(clock.cell.safety.resume_clear_frames + 1)  # healthy Detections do not clear a Health fault
    assert only_stopped(clock, A)
    assert [(c.kind, c.sensor) for c in clock.arbiter.causes_of("gp4-a1")] == [(StopCause.HEALTH_FAULT, "plc-blue")]
    clock.arbiter.on_health(health("plc-blue", clock.now), clock.now)
    clock.frames(clock.cell.safety.resume_clear_frames + 1)
    assert all(clock.permitted().values())
    clock.frames(1, healthy=False)  # the Detection's own verdict (every sensor's): the same cause name, its own entry
    assert {c.kind for c in clock.arbiter.causes_of("gp4-a1")} == {"health_fault"}
    clock.report_stopped()
    clock.frames(clock.cell.safety.resume_clear_frames + 1)
    assert all(clock.permitted().values())


def test_every_cause_the_arbiter_holds_is_a_stop_cause_keyed_by_its_kind():
    arb = Arbiter(base_cell(), T0)  # at start-up every input is missing: the most causes at once
    causes = arb.robots["gp4-a1"].causes
    assert causes and all(isinstance(c.kind, StopCause) and key.kind is c.kind and key.sensor == c.sensor for key, c in causes.items())
    assert {c.kind for c in causes.values()} == {StopCause.JOINTS, StopCause.STALE_DETECTIONS, StopCause.NO_SAFETY_FRAMES, StopCause.LIVELINESS}


def test_replayed_or_reordered_input_vouches_for_nothing():
    clock = running(Clock())
    arb = clock.arbiter
    old_det = detection("plc-blue", 1, clock.now - clock.period_ns)  # captured before the last frame
    old_joints = joints("gp4-b1", clock.now - clock.period_ns)
    last = clock.now
    deadline_ns = arb.sensors["plc-blue"].deadline_ns
    t = last
    while t < last + deadline_ns + clock.period_ns:
        t += clock.period_ns // 2
        arb.on_detection(old_det, t)  # a replay every half frame keeps nothing alive
        arb.on_joints(old_joints, t)
        for r in ("gp4-a1", "gp4-a2", "gp4-b2"):
            arb.on_joints(joints(r, t), t)
        arb.on_detection(detection("plc-red", 10_000 + t % 1000, t), t)
        arb.tick(t)
    assert not arb.permitted("gp4-a1") and not arb.permitted("gp4-a2")
    assert {c.kind for c in arb.causes_of("gp4-a1")} == {"stale_detections"}
    assert arb.out_of_order > 0


def test_a_hit_on_the_curtain_beside_the_robot_threatens_it_though_far_from_it_in_3d():
    """The planner grows the hull of the robot's x-z projection: a hit on that curtain within
    the robot's y extent threatens it, even where the hull fills a concavity of the arm and
    the hit is further from the geometry in 3D than the protective distance."""
    from test_arbiter_support import SensorModelOf

    clock = running(Clock())
    arb = clock.arbiter
    cell = clock.cell
    margin = 0.05  # a tight curtain (fixed mode), no mapping slack: the arm's concavity matters
    arb.mapping_tolerance_m = 0.0
    arb.on_curtain(curtain("plc-blue", clock.now, margin_m=margin), clock.now)
    model = SensorModelOf("plc-blue")
    half_thickness_bound = 0.5 * float(model.thickness_m(4.5))
    reach_3d = margin + half_thickness_bound + cell.safety.position_uncertainty_m
    body_y = model.to_sensor(cell.robot_models["gp4-a1"].collision_points_in_world(np.zeros(6), cell.robot("gp4-a1").world_from_base))[:, 1]
    grid = np.stack(np.meshgrid(np.arange(2.0, 3.6, 0.04), np.arange(2.5, 3.4, 0.04), np.arange(0.7, 1.8, 0.04), indexing="ij"), -1).reshape(-1, 3)
    y = model.to_sensor(grid)[:, 1]
    beside = (projected_hull_distance("plc-blue", "gp4-a1", grid) == 0) & (distance("gp4-a1", grid) > reach_3d) & (y > body_y.min()) & (y < body_y.max())
    assert beside.any()
    points = grid[beside][:: max(1, beside.sum() // 20)]
    det = detection("plc-blue", 99, clock.now, points, owners=[-1] * len(points))
    assert arb.threatened("plc-blue", det, clock.now)["gp4-a1"].all()


def _threatened_numpy(arb, sensor_id, det, now_ns):
    """The mapping as numpy array code (the formulation the compiled kernel replaced)."""
    sensor = arb.sensors[sensor_id]
    in_sensor = sensor.model.to_sensor(det.points_world.astype(np.float64))
    xz, y = in_sensor[:, [0, 2]], in_sensor[:, 1]
    half_thickness = 0.5 * sensor.model.thickness_m(np.abs(in_sensor[:, 2]))
    owner_names = np.array([*det.robots, ""], dtype=object)[det.owners]
    out = {}
    for robot_id in sensor.guards:
        robot = arb.robots[robot_id]
        own = owner_names == robot_id
        if arb._fresh_q(robot, now_ns) is None:
            mask = own | (owner_names == "")
        else:
            margin = sensor.margin_m.get(robot_id, robot.default_margin_m[sensor.id])
            reach = margin + half_thickness + arb.safety.position_uncertainty_m + arb.mapping_tolerance_m + robot.model.sampling_error_m
            y_min, y_max, planes = arb._footprint(robot, sensor)
            in_band = (y >= y_min - reach) & (y <= y_max + reach)
            across = np.maximum((xz @ planes[:, :2].T + planes[:, 2]).max(axis=1), 0.0)
            along = np.maximum(np.maximum(y_min - y, y - y_max), 0.0)
            mask = (np.hypot(across, along) <= reach) | (own & in_band)
        if mask.any():
            out[robot_id] = mask
    return out


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), stale_a1=st.booleans(), margin=st.sampled_from([None, 0.05, 1.0]))
def test_the_compiled_mapping_equals_the_numpy_formulation(seed, stale_a1, margin):
    rng = np.random.default_rng(seed)
    clock = running(Clock())
    arb = clock.arbiter
    arb.robot_body_filter = False  # the kernel alone (the filter: test_a_hit_on_the_mate_arms_own_surface_...)
    if margin is not None:
        arb.on_curtain(curtain("plc-blue", clock.now, margin_m=margin), clock.now)
    arb.on_joints(joints("gp4-a2", clock.now + 1, rng.uniform(-1.0, 1.0, 6)), clock.now + 1)
    if stale_a1:
        arb.robots["gp4-a1"].joints_ns = clock.now - int(2 * clock.cell.safety.joint_timeout_s * 1e9)
    k = int(rng.integers(1, 200))
    points = rng.uniform([1.5, 1.5, 0.0], [4.5, 4.5, 2.5], (k, 3))
    det = detection("plc-blue", 99, clock.now, points, owners=rng.integers(-1, 2, k).tolist())
    got = arb.threatened("plc-blue", det, clock.now)
    want = _threatened_numpy(arb, "plc-blue", det, clock.now)
    assert sorted(got) == sorted(want)
    for robot_id in want:
        assert (got[robot_id] == want[robot_id]).all()


# ------------------------------------------------------------------ signed permits, authenticated resets


def test_every_permit_is_signed_with_a_growing_seq_and_verifies_on_the_robot_side():
    from common.signing import PermitVerifier

    clock = running(Clock())
    arb = clock.arbiter
    robot_side = PermitVerifier(clock.cell.name, "gp4-a1", arb.signer.keyring())
    permits = [arb.permit("gp4-a1", clock.now) for _ in range(3)]
    assert [robot_side.accept(p, clock.now).allowed for p in permits] == [True, True, True]
    assert permits[0].seq >= clock.now and permits[0].seq < permits[1].seq < permits[2].seq
    withdrawn = arb.permit("gp4-a1", clock.now, withdraw="arbiter shutting down")
    verdict = robot_side.accept(withdrawn, clock.now)
    assert not verdict.refused and not verdict.allowed and withdrawn.reason == "arbiter shutting down"
    assert arb.permitted("gp4-a1")  # withdrawing one permit message changes no state


def test_a_reset_that_is_not_authenticated_is_refused_and_recorded():
    from common.signing import SigningKey, sign_reset

    cell = cell_variant(resume="manual")
    clock = Clock(cell)
    clock.frame()
    clock.report_stopped()
    clock.frames(60)
    arb = clock.arbiter
    forged = sign_reset(SigningKey.generate(), cell.name, robot="gp4-a1", operator="alice", stamp_ns=clock.now)
    acts = arb.on_reset(forged, clock.now)
    assert not acts.replies[0].accepted and "not authenticated" in acts.replies[0].reason and "unknown_key" in acts.replies[0].reason
    assert acts.records == [{"event": "reset", "stamp_ns": clock.now, "robot": "gp4-a1", "operator": "alice",
                             "key_id": forged.key_id, "accepted": False, "reason": acts.replies[0].reason}]
    genuine = reset("gp4-a1", clock.now, operator="alice")
    impostor = genuine.model_copy(update={"operator": "bob"})  # alice's signature, bob's name
    assert "not authenticated" in arb.on_reset(impostor, clock.now).replies[0].reason
    assert not arb.permitted("gp4-a1")
    acts = arb.on_reset(genuine, clock.now)
    assert acts.replies[0].accepted and arb.permitted("gp4-a1")
    assert acts.records[0]["operator"] == "alice" and acts.records[0]["accepted"]
    replayed = arb.on_reset(genuine, clock.now).replies[0]
    assert not replayed.accepted and "not_newer" in replayed.reason


# ------------------------------------------------------------------ simulated devices on a real cell


def test_a_real_cell_runs_on_hardware_devices_only():
    clock = Clock(cell_variant(simulated=False))
    clock.frame()
    clock.report_stopped()
    clock.frames(clock.cell.safety.resume_clear_frames + 2)  # device "sim": never vouches here
    assert not any(clock.permitted().values())
    assert all("simulated_device" in clock.arbiter.blocking(r, clock.now) for r in ALL)
    clock.frames(clock.cell.safety.resume_clear_frames + 2, device="hardware")
    assert all(clock.permitted().values())


def test_a_simulated_device_never_vouches_for_a_real_cell():
    clock = Clock(cell_variant(simulated=False))
    clock.frames(clock.cell.safety.resume_clear_frames + 2, device="hardware")
    clock.report_stopped()
    clock.frames(clock.cell.safety.resume_clear_frames + 2, device="hardware")
    assert all(clock.permitted().values())
    clock.frame(device="sim")  # e.g. a driver restarted on a simulated device
    assert not any(clock.permitted().values())
    incidents = [i for i in clock.incidents() if i.robot_stopped_ns == 0]
    assert {i.cause for i in incidents[-4:]} == {"simulated_device"}
    assert "not simulated" in incidents[-1].detail and "'sim'" in incidents[-1].detail
    assert "simulated_device" in clock.arbiter.blocking("gp4-a1", clock.now)
    # Health alone says so as well
    clock.arbiter.on_health(health("plc-red", clock.now, device="replay"), clock.now)
    assert "'replay' device" in clock.arbiter.blocking("gp4-b1", clock.now)


def test_a_simulated_cell_accepts_simulated_devices():
    clock = running(Clock())
    assert clock.cell.simulated and all(clock.permitted().values())


# ------------------------------------------------------------------ the arbiter's own stalls and deaths


def test_a_stall_the_robots_came_to_rest_in_stops_them_with_an_incident_and_resumes_as_after_any_stop():
    clock = running(Clock())
    arb = clock.arbiter
    s = clock.cell.safety
    rest_ns = int((s.permit_timeout_s + s.robot_stopping_time_s) * 1e9)
    arb._last_call_ns = clock.now  # the node calls check_stall before every event; the Clock does not
    assert not arb.check_stall(clock.now + rest_ns - 1_000_000)  # a shorter gap only slowed them: nothing
    assert all(clock.permitted().values())
    t = clock.now + rest_ns - 1_000_000
    acts = arb.check_stall(t + rest_ns + 1_000_000)
    assert sorted(p.robot for p in acts.permits) == sorted(ALL) and not any(p.allowed for p in acts.permits)
    assert sorted(i.robot for i in acts.incidents) == sorted(ALL)
    assert {i.cause for i in acts.incidents} == {StopCause.ARBITER_STALLED} and "did not run for" in acts.incidents[0].detail
    clock.now = t + rest_ns + 1_000_000
    assert not arb.causes_of("gp4-a1")  # the stall is over once noticed; the stop stands
    clock.report_stopped()
    clock.frames(clock.cell.safety.resume_clear_frames)
    assert all(clock.permitted().values())


def test_a_stall_under_manual_reset_waits_for_a_reset():
    clock = running(Clock(cell_variant(robots={"gp4-a1": {"resume": "manual"}})))
    arb = clock.arbiter
    s = clock.cell.safety
    arb._last_call_ns = clock.now
    clock.now += int((s.permit_timeout_s + s.robot_stopping_time_s) * 1e9) + 1_000_000
    assert len(arb.check_stall(clock.now).incidents) == 4
    clock.report_stopped()
    clock.frames(60)
    assert only_stopped(clock, ["gp4-a1"]) and arb.blocking("gp4-a1", clock.now) == "awaiting manual reset"
    assert arb.on_reset(reset("gp4-a1", clock.now), clock.now).replies[0].accepted and all(clock.permitted().values())


def test_an_unclean_restart_records_a_stop_of_every_robot_permitted_when_the_previous_run_died():
    clock = Clock()
    alive_ns = clock.now - 3_000_000_000
    previous = {"arbiter_id": "main", "pid": 123, "started_ns": alive_ns - 10**10, "alive_ns": alive_ns, "running": ["gp4-a1", "gp4-b2", "gp4-zz"], "clean": False}
    acts = clock.arbiter.on_unclean_restart(previous, clock.now)
    assert [i.robot for i in acts.incidents] == ["gp4-a1", "gp4-b2"] and not acts.permits
    first = acts.incidents[0]
    assert first.cause == StopCause.ARBITER_RESTART and first.detection_ns == clock.now and first.permit_withdrawn_ns == alive_ns
    assert "pid 123" in first.detail and "3.0 s before" in first.detail
    done = clock.arbiter.on_status(status("gp4-a1", clock.now + 5), clock.now + 5).incidents
    assert [(i.incident_id, i.robot_stopped_ns) for i in done] == [(first.incident_id, clock.now + 5)]


def test_a_hit_on_the_mate_arms_own_surface_threatens_only_the_mate():
    """Robot body filtering: a return from gp4-a2's own surface (its upper arm, 0.3 m from
    gp4-a1) is gp4-a2, not an intruder: it no longer threatens gp4-a1 (without the filter every
    point of a2's body at rest is within a1's reach); it still counts for gp4-a2 on a curtain
    planned around a2, not on one planned for a1 alone (an interleaved sensor's); a point
    0.15 m off a2's surface is a threat to both."""
    clock = running(Clock())
    arb = clock.arbiter
    a1, a2 = arb.robots["gp4-a1"], arb.robots["gp4-a2"]
    on_a2 = np.array([3.303, 2.979, 1.345])
    off = on_a2 + np.array([0.0, -0.15, 0.15])
    dist = lambda robot, p: float(robot.model.distance_to_surface(p[None], HOME, robot.world_from_base)[0])  # noqa: E731
    assert abs(dist(a2, on_a2)) <= 0.01 and dist(a1, on_a2) > 0.25 and dist(a2, off) > 0.12
    arb.robot_body_filter = False
    assert "gp4-a1" in arb.threatened("plc-blue", detection("plc-blue", 99, clock.now, [on_a2]), clock.now)
    arb.robot_body_filter = True
    got = arb.threatened("plc-blue", detection("plc-blue", 100, clock.now, [on_a2]), clock.now)
    assert "gp4-a1" not in got and "gp4-a2" in got and arb.robot_body_hits == 1
    a1_only = detection("plc-blue", 102, clock.now, [on_a2]).model_copy(update=dict(robots=["gp4-a1"]))
    assert arb.threatened("plc-blue", a1_only, clock.now) == {}
    assert {"gp4-a1", "gp4-a2"} <= set(arb.threatened("plc-blue", detection("plc-blue", 101, clock.now, [off]), clock.now))
