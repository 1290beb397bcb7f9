"""The fault bench's scoring of one fault, from recorded status timelines (lab.faults.rows)."""

from __future__ import annotations

from lab.faults.rows import FaultSpec, PermitSeen, Status, Window, score

MS = 1_000_000
T0 = 1_000_000 * MS  # the fault instant
ROBOTS = ("gp4-a1", "gp4-a2", "gp4-b1", "gp4-b2")
A, B = ROBOTS[:2], ROBOTS[2:]


def timeline(robot: str, events: list[tuple[float, str]], *, until_ms: float = 3000, period_ms: float = 100) -> list[Status]:
    """10 Hz statuses from -1 s to until_ms, switching mode at each (ms, mode)."""
    out, mode, t = [], "moving", -1000.0
    events = sorted(events)
    while t <= until_ms:
        for at, m in events:
            if at <= t:
                mode = m
        out.append(Status(robot, T0 + int(t * MS), mode))
        t += period_ms
    # the change itself is stamped at its instant, as the simulator sends it
    out += [Status(robot, T0 + int(at * MS), m) for at, m in events]
    return out


def stop_then_resume(robot: str, stopped_ms: float, moving_ms: float) -> list[Status]:
    return timeline(robot, [(stopped_ms - 250, "stopping"), (stopped_ms, "stopped"), (moving_ms, "moving")])


def window(statuses, t1_ms: float = 0.0, **kw) -> Window:
    return Window(T0, T0 + int(t1_ms * MS), T0 + 3000 * MS, statuses, **kw)


SPEC = FaultSpec("SIGKILL driver", A, 400.0, "stale detections")


def test_a_fault_met_its_deadline_the_others_kept_moving_and_it_recovered():
    st = stop_then_resume("gp4-a1", 380, 1500) + stop_then_resume("gp4-a2", 350, 1500) + timeline("gp4-b1", []) + timeline("gp4-b2", [])
    row = score(SPEC, window(st, bus_incidents={"i1": 5}, log_incidents={"i1": {"robot_stopped_ns": 5, "detection_ns": T0 + 50 * MS}}), ROBOTS)
    assert row["affected_at_rest_ms_max"] == 380.0 and row["within_deadline"]
    assert row["others_kept_moving"] is True and row["recovered"] is True and row["incidents_lost"] == 0
    assert row["ok"] and row["incidents_logged"] == 1
    assert row["resumed_after_removal_ms"]["gp4-a1"] == 1500.0


def test_late_rest_a_stopped_other_and_no_recovery_each_fail_the_row():
    late = stop_then_resume("gp4-a1", 420, 1500) + stop_then_resume("gp4-a2", 300, 1500) + timeline("gp4-b1", []) + timeline("gp4-b2", [])
    row = score(SPEC, window(late), ROBOTS)
    assert row["affected_at_rest_ms_max"] == 420.0 and not row["within_deadline"] and not row["ok"]

    other_stopped = stop_then_resume("gp4-a1", 300, 1500) + stop_then_resume("gp4-a2", 300, 1500) + stop_then_resume("gp4-b1", 1200, 2000) + timeline("gp4-b2", [])
    row = score(SPEC, window(other_stopped), ROBOTS)
    assert row["within_deadline"] and row["others_kept_moving"] is False and not row["ok"]

    never_back = timeline("gp4-a1", [(50, "stopping"), (300, "stopped")]) + stop_then_resume("gp4-a2", 300, 1500) + timeline("gp4-b1", []) + timeline("gp4-b2", [])
    row = score(SPEC, window(never_back), ROBOTS)
    assert row["recovered"] is False and row["resumed_after_removal_ms"]["gp4-a1"] is None and not row["ok"]


def test_a_robot_that_never_reported_rest_has_no_time_and_fails():
    st = timeline("gp4-a1", []) + stop_then_resume("gp4-a2", 300, 1500) + timeline("gp4-b1", []) + timeline("gp4-b2", [])
    row = score(SPEC, window(st), ROBOTS)
    assert row["affected_at_rest_ms_max"] is None and row["at_rest_ms"]["gp4-a1"] is None and not row["ok"]


def test_silence_from_another_robot_is_not_kept_moving():
    # gp4-b2's statuses stop arriving for 1 s: nothing says it kept moving then
    b2 = [s for s in timeline("gp4-b2", []) if not (T0 + 500 * MS < s.stamp_ns < T0 + 1500 * MS)]
    st = stop_then_resume("gp4-a1", 300, 1500) + stop_then_resume("gp4-a2", 300, 1500) + timeline("gp4-b1", []) + b2
    assert score(SPEC, window(st), ROBOTS)["others_kept_moving"] is False


def test_recovery_is_timed_from_the_removal_of_the_fault():
    st = stop_then_resume("gp4-a1", 300, 2000) + stop_then_resume("gp4-a2", 300, 2100) + timeline("gp4-b1", []) + timeline("gp4-b2", [])
    row = score(SPEC, window(st, t1_ms=1500), ROBOTS)
    assert row["recovered"] is True and row["resumed_after_removal_ms"] == {"gp4-a1": 500.0, "gp4-a2": 600.0}
    # stopped again after a first resume and not back by the end: not recovered
    st += timeline("gp4-a2", [(2500, "stopped")], until_ms=3000)
    assert score(SPEC, window(st, t1_ms=1500), ROBOTS)["recovered"] is False


def test_a_stop_of_another_robot_logged_at_the_windows_end_is_not_kept_moving():
    # its statuses still say moving (the stop came 20 ms before the end), its incident says not
    st = stop_then_resume("gp4-a1", 300, 1500) + stop_then_resume("gp4-a2", 300, 1500) + timeline("gp4-b1", []) + timeline("gp4-b2", [])
    log = {"i1": {"robot": "gp4-b1", "cause": "joints", "detection_ns": T0 + 2980 * MS, "robot_stopped_ns": 0}}
    row = score(SPEC, window(st, log_incidents=log), ROBOTS)
    assert row["others_kept_moving"] is False and not row["ok"]
    log = {"i1": {"robot": "gp4-b1", "cause": "joints", "detection_ns": T0 + 3100 * MS, "robot_stopped_ns": 0}}  # after the end
    assert score(SPEC, window(st, log_incidents=log), ROBOTS)["others_kept_moving"] is True


def test_incidents_on_the_bus_missing_or_incomplete_in_the_log_are_lost():
    st = stop_then_resume("gp4-a1", 300, 1500) + stop_then_resume("gp4-a2", 300, 1500) + timeline("gp4-b1", []) + timeline("gp4-b2", [])
    bus = {"i1": 7, "i2": 9, "i3": 0}
    log = {"i1": {"robot_stopped_ns": 7}, "i2": {"robot_stopped_ns": 0}}  # i2's "stopped" line and i3 never written
    row = score(SPEC, window(st, bus_incidents=bus, log_incidents=log), ROBOTS)
    assert row["incidents_lost"] == 2 and row["lost_ids"] == ["i2", "i3"] and not row["ok"]


def test_permit_measure_and_whole_cell_faults():
    spec = FaultSpec("SIGKILL simulator", ROBOTS, 170.0, "joints stale", measure="permit")
    permits = [PermitSeen(r, T0 + 120 * MS, False) for r in ROBOTS] + [PermitSeen("gp4-a1", T0 - 10 * MS, False)]
    st = [s for r in ROBOTS for s in stop_then_resume(r, 50, 2000)]
    row = score(spec, window(st, permits=permits), ROBOTS)
    assert row["affected_at_rest_ms_max"] == 120.0 and row["others_kept_moving"] is None and row["ok"]


def test_log_measure_uses_the_simulators_own_record():
    spec = FaultSpec("SIGSTOP router", ROBOTS, 380.0, "permit timeout", measure="log")
    # the bus was down: no status reached the monitor until it came back at 1.6 s
    st = [s for r in ROBOTS for s in stop_then_resume(r, 1600, 2200) if not (T0 < s.stamp_ns < T0 + 1600 * MS)]
    logged = [Status(r, T0 + 330 * MS, "stopped") for r in ROBOTS]
    row = score(spec, window(st, t1_ms=1500, logged_statuses=logged), ROBOTS)
    assert row["affected_at_rest_ms_max"] == 330.0 and row["ok"]
    assert score(spec, window(st, t1_ms=1500), ROBOTS)["affected_at_rest_ms_max"] is None


def test_a_fault_that_must_stop_no_one():
    spec = FaultSpec("clock +200 ms", B, 400.0, "stale detections", expect_stop=False)
    st = [s for r in ROBOTS for s in timeline(r, [])]
    row = score(spec, window(st, t1_ms=2000), ROBOTS)
    assert row["affected_at_rest_ms_max"] is None and row["within_deadline"] and row["recovered"] and row["ok"]
    st = [s for r in A for s in timeline(r, [])] + [s for r in B for s in stop_then_resume(r, 350, 2500)]
    row = score(spec, window(st, t1_ms=2000), ROBOTS)  # it stopped them: in time, so safe
    assert row["affected_at_rest_ms_max"] == 350.0 and row["within_deadline"] and row["ok"]


def test_a_stop_the_arbiter_must_record_itself_is_missing_until_logged():
    from lab.faults.rows import missing_stop_records

    w = window([], log_incidents={"i1": {"robot": "gp4-a1", "cause": "arbiter_restart", "detection_ns": T0 + 9000 * MS},
                                  "i2": {"robot": "gp4-a2", "cause": "arbiter_restart", "detection_ns": T0 + 100 * MS},
                                  "i3": {"robot": "gp4-b1", "cause": "stale_detections", "detection_ns": T0 + 100 * MS}})
    # i1 is after the window's end (3 s), i3 of another cause: only gp4-a2's stop is recorded
    assert missing_stop_records(w, ROBOTS, ["arbiter_restart"]) == ["gp4-a1", "gp4-b1", "gp4-b2"]
    assert missing_stop_records(w, ["gp4-a2"], ["arbiter_restart", "arbiter_stalled"]) == []


def test_at_rest_during_a_flood_and_a_manual_recovery_from_the_statuses():
    from lab.faults.rows import manual_recovery, stayed_at_rest

    st = stop_then_resume("gp4-a1", 300, 2000) + timeline("gp4-a2", [(50, "stopping"), (300, "stopped"), (900, "moving"), (1000, "stopped")])
    w = window(st)
    assert stayed_at_rest(w, "gp4-a1", T0 + 400 * MS, T0 + 1900 * MS) is True
    assert stayed_at_rest(w, "gp4-a2", T0 + 400 * MS, T0 + 1900 * MS) is False  # it moved in between
    assert stayed_at_rest(w, "gp4-b1", T0, T0 + MS) is None
    held = manual_recovery(w, "gp4-a1", T0 + 1950 * MS)
    assert held["ok"] and held["held_until_reset"] and held["moving_after_reset_ms"] == 50.0
    early = manual_recovery(w, "gp4-a1", T0 + 1500 * MS)  # held until then, moving 500 ms after
    assert early["held_until_reset"] is True and early["moving_after_reset_ms"] == 500.0
    assert manual_recovery(w, "gp4-a1", T0 + 2500 * MS)["held_until_reset"] is False  # it moved before the reset
    assert not manual_recovery(w, "gp4-a2", T0 + 1950 * MS)["ok"]
    assert not manual_recovery(w, "gp4-a1", None)["ok"]
