"""The run report: latency matching, rates, per-object detections and false stops are computed
from the recording, on a synthetic recording with known answers."""

from __future__ import annotations

import dataclasses

import json

import numpy as np
import pytest

from common.messages import Incident, IntrusionEvent
from deploy.report import CurtainRecord, DetectionRecord, Recording, build_report, curtain_trials, latency_from_curtain, match_trials, missed_intrusions, render_markdown, stop_after_frame, write_report

MS = 1_000_000
T0 = 1_800_000_000_000_000_000


def _incident(iid, robot, cause, first_ms, withdrawn_ms, stopped_ms, sensor="plc-blue"):
    return Incident(stamp_ns=T0, seq=0, incident_id=iid, robot=robot, cause=cause, sensor=sensor,
                    first_hit_capture_ns=T0 + first_ms * MS, detection_ns=T0 + withdrawn_ms * MS,
                    permit_withdrawn_ns=T0 + withdrawn_ms * MS, robot_stopped_ns=T0 + stopped_ms * MS if stopped_ms else 0,
                    hit_points_world=np.zeros((1, 3)))


def _recording() -> Recording:
    rec = Recording(started_ns=T0, ended_ns=T0 + 10_000 * MS, sensor_modes={"plc-blue": "dynamic", "plc-red": "planar"},
                    guards={"plc-blue": ["a1", "a2"], "plc-red": ["b1"]},
                    actor_kinds={"hand": "hand", "cap": "cap", "lego": "lego_4x2"})
    rec.intrusions = [
        IntrusionEvent(stamp_ns=T0, seq=0, actor="hand", robot="a1", intrusion_ns=T0 + 1000 * MS, point_world=[0, 0, 0]),
        # b1's sensor images a fixed plane: its ground truth is the hand reaching the plane
        # (below), not the zone entry that follows (ignored)
        IntrusionEvent(stamp_ns=T0, seq=1, actor="hand", robot="b1", intrusion_ns=T0 + 5300 * MS, point_world=[0, 0, 0]),
        IntrusionEvent(stamp_ns=T0, seq=2, actor="cap", robot="a2", intrusion_ns=T0 + 8000 * MS, point_world=[0, 0, 0]),
    ]
    rec.plane_crossings = {"plc-red": {"hand": T0 + 5000 * MS}}
    rec.incidents = {
        "i1": _incident("i1", "a1", "intrusion", 1020, 1090, 1370),
        "i2": _incident("i2", "b1", "intrusion", 5010, 5040, 5320, sensor="plc-red"),
        "i3": _incident("i3", "a2", "stale_detections", 2000, 2000, 2280),
        "i4": _incident("i4", "a2", "intrusion", 9600, 9650, 0),  # no intrusion explains it... 1.65 s after the cap
        "i5": _incident("i5", "b1", "intrusion", 0, 20, 300, sensor="plc-red"),  # long before anything: false stop
    }
    det = []
    for k in range(600):  # 60 Hz for 10 s
        t = T0 + int(k * 1e9 / 60)
        actor_hits = {"hand": 3} if 60 <= k < 70 else ({"cap": 1} if k == 480 else {})
        det.append(DetectionRecord(t, t + 2 * MS, sum(actor_hits.values()), actor_hits, 10 * MS, True))
    rec.detections = {"plc-blue": det}
    rec.curtains = {"plc-blue": [CurtainRecord(T0 + int(k * 1e9 / 60), 400_000 + k, True, 0.6, []) for k in range(600)]}
    return rec


def test_trials_are_matched_to_the_stop_that_followed():
    trials, unmatched = match_trials(_recording())
    assert [(t.robot, t.mode) for t in trials] == [("a1", "dynamic"), ("b1", "planar"), ("a2", "dynamic")]
    a1 = trials[0]
    assert a1.detected_ms == pytest.approx(20) and a1.stop_issued_ms == pytest.approx(90) and a1.stopped_ms == pytest.approx(370)
    assert trials[2].stopped_ms is None  # never reported stopped
    assert trials[1].intrusion_ns == T0 + 5000 * MS and trials[1].stop_issued_ms == pytest.approx(40)  # from the plane
    assert unmatched == []


def test_a_stop_well_before_the_zone_entry_is_matched_when_its_hits_lay_on_that_actor():
    rec = _recording()
    # the hand's hits at frames 60-70 (1.0-1.17 s) tripped i1; say it reached the zone only at 2.5 s
    rec.intrusions[0] = rec.intrusions[0].model_copy(update={"intrusion_ns": T0 + 2500 * MS})
    trials, _ = match_trials(rec)
    hand = [t for t in trials if t.actor == "hand" and t.robot == "a1"]
    assert len(hand) == 1 and hand[0].incident_id == "i1" and hand[0].stop_issued_ms == pytest.approx(1090 - 2500)
    # the same lead without that actor's hits on the first frame: no match
    rec.detections["plc-blue"] = [dataclasses.replace(d, actor_hits={}) for d in rec.detections["plc-blue"]]
    trials, unmatched = match_trials(rec)
    assert not [t for t in trials if t.actor == "hand" and t.robot == "a1"] and any(e.actor == "hand" for e in unmatched)


def test_an_intrusion_into_a_robot_already_stopped_is_not_matched_to_its_next_stop():
    rec = _recording()
    rec.states = [(T0, {"a1": "RUNNING"}), (T0 + 900 * MS, {"a1": "STOPPED"})]  # stopped before the hand came
    trials, unmatched = match_trials(rec)
    assert not [t for t in trials if t.robot == "a1"] and any(e.robot == "a1" for e in unmatched)
    rec.states = [(T0, {"a1": "RUNNING"})]
    trials, _ = match_trials(rec)
    assert [t.incident_id for t in trials if t.robot == "a1"] == ["i1"]


def test_an_intrusion_no_stop_answered_is_missed_unless_its_robot_was_already_stopped():
    rec = _recording()
    del rec.incidents["i1"]  # nothing stopped a1 for the hand
    rec.states = [(T0, {"a1": "RUNNING", "a2": "RUNNING"})]
    trials, unmatched = match_trials(rec)
    assert [(e.actor, e.robot) for e in missed_intrusions(rec, unmatched)] == [("hand", "a1")]
    report = build_report(rec)
    assert [(m["actor"], m["robot"]) for m in report["intrusions_missed"]] == [("hand", "a1")]
    assert report["intrusions_without_new_stop"] == []
    assert "(missed): 1" in render_markdown(report)
    # a thrown object's crossing owes no stop (the debounce filters one-frame returns): not missed
    rec.actor_kinds["hand"] = "cap"
    assert missed_intrusions(rec, unmatched) == []
    rec.actor_kinds["hand"] = "hand"
    # the same hand into a robot another cause had stopped already: not missed
    rec.states = [(T0, {"a1": "RUNNING"}), (T0 + 900 * MS, {"a1": "STOPPED"})]
    trials, unmatched = match_trials(rec)
    assert missed_intrusions(rec, unmatched) == [] and [e.robot for e in unmatched] == ["a1"]
    assert [m["robot"] for m in build_report(rec)["intrusions_without_new_stop"]] == ["a1"]


def test_report_tables():
    report = build_report(_recording())
    assert report["latency"]["planar"]["trials"] == 1
    assert report["latency"]["planar"]["median_ms"] == {"detected": pytest.approx(10), "stop_issued": pytest.approx(40), "stopped": pytest.approx(320)}
    assert report["latency"]["dynamic"]["median_ms"]["stop_issued"] == pytest.approx((90 + 1650) / 2)
    assert report["latency"]["dynamic"]["curtain_hz"] == pytest.approx(60, rel=0.01)
    per = report["detections_per_actor"]
    assert per["hand"] == {"kind": "hand", "detected": True, "frames": 10, "hits": 30}
    assert per["cap"]["detected"] and not per["lego"]["detected"]
    stops = report["stops"]
    assert stops["stops"] == 5 and stops["by_cause"] == {"intrusion": 4, "stale_detections": 1}
    assert [f["incident_id"] for f in stops["false_stops"]] == ["i5"]
    # a stop whose tripping hits lay on an actor is no false stop, even with no zone entry near it
    rec = _recording()
    rec.incidents["i6"] = _incident("i6", "a2", "intrusion", 1050, 1100, 1400)  # the hand's frames, a2's zone never entered
    assert "i6" not in [f["incident_id"] for f in build_report(rec)["stops"]["false_stops"]]
    rates = report["curtain_rates"]["plc-blue"]
    assert rates["curtains_hz"] == pytest.approx(60, rel=0.01) and rates["safety_frames_hz"] == pytest.approx(60, rel=0.01)
    assert rates["plan_ms_p50"] == pytest.approx(0.4, abs=0.001)
    md = render_markdown(report)
    assert "| STOP issued | 40 | 91 |" in md and "False stops (intrusion stops no actor explains): 1" in md


def test_write_report_files(tmp_path):
    report = write_report(_recording(), tmp_path)
    assert json.loads((tmp_path / "report.json").read_text())["latency"]["planar"]["trials"] == 1
    assert (tmp_path / "report.md").read_text().startswith("# plcsafe run report")
    png = (tmp_path / "timeline.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert report["timeline_png"].endswith("timeline.png")


def test_stop_after_frame_is_timed_from_the_tripping_detections_publication():
    rec = _recording()
    # plc-blue's Detections (60 Hz from T0) each published 3 ms after its capture
    rec.detections["plc-blue"] = [dataclasses.replace(d, stamp_ns=d.capture_ns + 3 * MS) for d in rec.detections["plc-blue"]]
    rec.incidents["i1"] = rec.incidents["i1"].model_copy(update={"detection_ns": T0 + 1090 * MS, "permit_withdrawn_ns": T0 + 1092 * MS})
    out = stop_after_frame(rec)
    # i1: received at 1090 ms, so tripped by frame 65 (captured 1083.33 ms, published 1086.33 ms),
    # withdrawn at 1092 ms: 5.67 ms. i4 (received and withdrawn at 9650 ms): frame 578, published
    # 9636.33 ms: 13.67 ms. i2 and i5 are plc-red's, which recorded no Detections; i3 is no intrusion.
    assert out["stops"] == 2
    assert out["median_ms"] == pytest.approx((5.667 + 13.667) / 2, abs=1e-2)
    assert out["max_ms"] == pytest.approx(13.667, abs=1e-2) and out["unresolved"] == 0
    # the observer missed plc-blue's Detections after 9 s: i4 cannot be timed from its frame
    rec.detections["plc-blue"] = [d for d in rec.detections["plc-blue"] if d.capture_ns < T0 + 9000 * MS]
    out = stop_after_frame(rec)
    assert out["stops"] == 1 and out["unresolved"] == 1 and out["max_ms"] == pytest.approx(5.667, abs=1e-2)


def test_latency_from_the_curtain_is_timed_from_the_actors_entry_into_the_stopping_sensors_curtain():
    rec = _recording()
    # the hand came into plc-blue's curtain 300 ms before its zone entry (and once long before,
    # outside the trial's window: not this trial's), and into plc-red's 40 ms before its plane
    rec.curtain_entries = {"plc-blue": {"hand": [T0 - 5000 * MS, T0 + 700 * MS, T0 + 1005 * MS]}, "plc-red": {"hand": [T0 + 4980 * MS]}}
    trials, _ = match_trials(rec)
    rows = {r["robot"]: r for r in curtain_trials(rec, trials)}
    a1 = rows["a1"]
    assert a1["entry_ns"] == T0 + 700 * MS
    # plc-blue's frames with hits on the hand start at frame 60 (1000 ms): 300 ms after the entry
    assert a1["first_hit_ms"] == pytest.approx(300) and a1["detected_ms"] == pytest.approx(320)
    assert a1["stop_issued_ms"] == pytest.approx(390) and a1["stopped_ms"] == pytest.approx(670)
    b1 = rows["b1"]
    assert b1["stop_issued_ms"] == pytest.approx(60) and b1["first_hit_ms"] is None  # no plc-red frames recorded
    assert rows["a2"]["entry_ns"] is None  # the cap never entered a curtain in this recording
    # per robot, when recorded: the entry into a1's own columns (a later one) times a1's stop
    rec.robot_curtain_entries = {"plc-blue": {"a1": {"hand": [T0 + 800 * MS]}}}
    rows = {r["robot"]: r for r in curtain_trials(rec, trials)}
    assert rows["a1"]["stop_issued_ms"] == pytest.approx(290) and rows["a1"]["entry_of"] == "own"
    rec.robot_curtain_entries = {"plc-blue": {"a2": {"hand": [T0 + 800 * MS]}}}  # never in a1's own columns: the whole curtain
    rows = {r["robot"]: r for r in curtain_trials(rec, trials)}
    assert rows["a1"]["stop_issued_ms"] == pytest.approx(390) and rows["a1"]["entry_of"] == "other_columns"
    dyn = latency_from_curtain(rec, trials, "dynamic")  # ...left out of the figures: a neighbour's stop
    assert dyn["trials"] == 0 and dyn["other_columns"] == 1 and dyn["no_entry"] == 1
    rec.robot_curtain_entries = {}
    dyn = latency_from_curtain(rec, trials, "dynamic")
    # with no per-robot entries recorded (an older recording) the whole curtain is the robot's own
    assert dyn["trials"] == 1 and dyn["no_entry"] == 1 and dyn["median_ms"]["stop_issued"] == pytest.approx(390)
    report = build_report(rec)
    assert report["latency_from_curtain"]["planar"]["median_ms"]["stopped"] == pytest.approx(340)
    assert "Latency from the curtain" in render_markdown(report)
    # a1 was held for something else from 650 ms and resumed at 750 ms: the entry at 700 ms was
    # answered by that stop; the next crossing, at 1005 ms, is the one this stop answers
    rec.states = [(T0, {"a1": "RUNNING"}), (T0 + 650 * MS, {"a1": "STOPPING"}), (T0 + 750 * MS, {"a1": "RUNNING"})]
    a1 = {r["robot"]: r for r in curtain_trials(rec, trials)}["a1"]
    assert a1["entry_ns"] == T0 + 1005 * MS and a1["stop_issued_ms"] == pytest.approx(85)
    # resumed at 1010 ms, after the hand's last entry: it was in the curtain as the robot resumed
    rec.states[-1] = (T0 + 1010 * MS, {"a1": "RUNNING"})
    a1 = {r["robot"]: r for r in curtain_trials(rec, trials)}["a1"]
    assert a1["entry_of"] == "before_resume" and a1["stop_issued_ms"] is None
    dyn = latency_from_curtain(rec, trials, "dynamic")
    assert dyn["trials"] == 0 and dyn["before_resume"] == 1
