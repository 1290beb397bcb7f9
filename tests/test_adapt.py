"""The demo's slow-machine adaptation: the verdict from a warm-up's measured rates (no timing)."""

from __future__ import annotations

import numpy as np

from common.messages import Incident
from deploy.adapt import Load, Warmup, decide, ladder, measure_warmup, shifted_scenario, with_fps
from deploy.report import CurtainRecord, DetectionRecord, Recording

BASE = Load(60.0, 2, ("plc-blue", "plc-red"))


def _warmup(**kw) -> Warmup:
    w = Warmup(seconds=5.0, world_hz=100.0, world_wanted_hz=100.0, safety_hz={"plc-blue": 57.0, "plc-red": 57.0},
               safety_wanted_hz={"plc-blue": 57.0, "plc-red": 57.0}, driver_lag_ms_p95={"plc-blue": 12.0, "plc-red": 12.0},
               frame_period_ms=1000 / 60, joint_age_ms_p95=30.0, joint_budget_ms=150.0)
    for k, v in kw.items():
        setattr(w, k, v)
    return w


def test_the_ladder_only_goes_down_and_drops_a_sensor_last():
    loads = ladder(BASE, keep_sensor="plc-blue")
    costs = [x.cost(BASE) for x in loads]
    assert loads[0] == BASE and all(a > b for a, b in zip(costs, costs[1:]))
    two = [x for x in loads if len(x.sensors) == 2]
    assert loads[: len(two)] == two and loads[-1].sensors == ("plc-blue",)
    assert loads[1] == Load(45.0, 2, BASE.sensors)  # the camera rate goes first


def test_a_load_that_keeps_up_is_kept():
    d = decide(BASE, _warmup(), ladder(BASE))
    assert d.next is None and d.why.startswith("kept up")


def test_a_starved_simulator_lowers_the_load_in_proportion():
    loads = ladder(BASE, keep_sensor="plc-blue")
    d = decide(BASE, _warmup(world_hz=13.0), loads)  # 13 of 100 world states/s, as on the slow day
    assert d.next is not None and d.next.cost(BASE) <= 0.8 * 0.13 + 1e-9
    assert "world rate 13%" in d.why
    # a small shortfall lowers to the first load within the headroom, not to the bottom
    d = decide(BASE, _warmup(safety_hz={"plc-blue": 45.0, "plc-red": 57.0}), loads)  # 79 %: at most 63 % of the cost
    assert d.next == Load(30.0, 2, BASE.sensors) and "plc-blue safety frames 79%" in d.why
    assert decide(d.next, _warmup(), loads).next is None


def test_stale_joints_a_lagging_driver_or_a_watchdog_stop_each_mean_not_keeping_up():
    loads = ladder(BASE)
    for w in (_warmup(joint_age_ms_p95=120.0), _warmup(driver_lag_ms_p95={"plc-blue": 200.0, "plc-red": 12.0}),
              _warmup(flagged_curtains=3), _warmup(watchdog_stops={"stale_detections": 1})):
        d = decide(BASE, w, loads)
        assert d.next is not None and d.next.cost(BASE) < 1.0, w


def test_at_the_bottom_of_the_ladder_the_demo_runs_on_and_says_so():
    loads = ladder(BASE)
    d = decide(loads[-1], _warmup(world_hz=10.0), loads)
    assert d.next is None and "nothing is left to lower" in d.why


def test_the_warmup_is_measured_from_the_recording():
    t0 = 1_800_000_000_000_000_000
    rec = Recording(sensor_modes={"plc-blue": "dynamic"})
    rec.world_stamps_ns = [t0 + k * 20_000_000 for k in range(250)]  # 50 Hz over 5 s
    rec.detections["plc-blue"] = [DetectionRecord(t0 + k * 25_000_000, 0, 0, {}, 0, True, t0 + k * 25_000_000 + 30_000_000) for k in range(200)]
    rec.curtains["plc-blue"] = [CurtainRecord(t0 + k * 25_000_000, 300_000, True, 0.5, [], 40_000_000) for k in range(200)]
    rec.incidents["i1"] = Incident(stamp_ns=t0, seq=0, incident_id="i1", robot="gp4-a1", cause="curtain_stale", sensor="plc-blue",
                                   first_hit_capture_ns=0, detection_ns=0, permit_withdrawn_ns=t0 + 1_000_000_000, robot_stopped_ns=0,
                                   hit_points_world=np.zeros((0, 3), dtype=np.float32))
    w = measure_warmup(rec, t0, t0 + 5_000_000_000, world_wanted_hz=100.0, safety_share=0.95, fps=60.0, joint_budget_s=0.15)
    assert abs(w.world_hz - 50.0) < 0.5 and abs(w.safety_hz["plc-blue"] - 40.0) < 0.5 and abs(w.safety_wanted_hz["plc-blue"] - 57.0) < 1e-9
    assert abs(w.driver_lag_ms_p95["plc-blue"] - 30.0) < 1e-6 and abs(w.joint_age_ms_p95 - 40.0) < 1e-6
    assert w.watchdog_stops == {"curtain_stale": 1}
    assert set(w.shortfalls()) == {"world rate", "plc-blue safety frames", "watchdog stops"}


def test_run_files_lower_the_camera_rate_and_delay_the_actors(tmp_path):
    cell = "[[sensors]]\nid = \"a\"\nfps = 60\n[[sensors]]\nid = \"b\"\nfps = 60   # camera\n"
    assert with_fps(cell, 30.0, tmp_path / "c.toml").count("fps = 30 ") == 2
    sc = 'duration_s = 27.0\n[[actors]]\nid = "x"\nstart_s = 1.0\n[[actors]]\nid = "y"\nstart_s = 8.5\n'
    out = shifted_scenario(sc, 5.0)
    assert "duration_s = 32.0" in out and "start_s = 6.00" in out and "start_s = 13.50" in out


def test_an_intrusion_that_finds_its_robot_stopped_by_a_watchdog_means_the_run_did_not_keep_up():
    from common.messages import IntrusionEvent
    from deploy.adapt import intrusions_lost_to_watchdogs

    t0 = 1_800_000_000_000_000_000
    rec = Recording(sensor_modes={"plc-blue": "dynamic"}, guards={"plc-blue": ["gp4-a1"]}, actor_kinds={"hand": "hand", "cap": "cap"})
    rec.intrusions = [IntrusionEvent(stamp_ns=t0, seq=0, actor="hand", robot="gp4-a1", intrusion_ns=t0 + 3_000_000_000, point_world=[0, 0, 0]),
                      IntrusionEvent(stamp_ns=t0, seq=1, actor="cap", robot="gp4-a1", intrusion_ns=t0 + 3_100_000_000, point_world=[0, 0, 0])]
    rec.states = [(t0, {"gp4-a1": "RUNNING"}), (t0 + 2_000_000_000, {"gp4-a1": "STOPPED"})]

    def stop(cause: str) -> Incident:
        return Incident(stamp_ns=t0, seq=0, incident_id=cause, robot="gp4-a1", cause=cause, sensor="plc-blue", first_hit_capture_ns=0,
                        detection_ns=0, permit_withdrawn_ns=t0 + 2_000_000_000, robot_stopped_ns=0, hit_points_world=np.zeros((0, 3), dtype=np.float32))

    rec.incidents = {"w": stop("curtain_flagged")}
    assert intrusions_lost_to_watchdogs(rec) == ["hand"]  # the cap crosses a curtain in a frame: it owes no stop
    rec.incidents = {"w": stop("intrusion")}  # stopped for a person before: the cell doing its job
    assert intrusions_lost_to_watchdogs(rec) == []
