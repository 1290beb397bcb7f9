"""The coverage bench (lab/approaches.py, lab/coverage.py): seeded approaches, their judgement on
the simulator's ground truth in closed loop, the summary, the paper's setup."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from common.config import load_cell
from lab.approaches import REACH_HEIGHTS_M, REACH_START_M, Approach, iso13855_speed_mps, make_approaches, run_approach
from lab.coverage import main, paper_cell, sector_of, sensors_for, summarise, tally, _sub_cell
from services.testbed_sim.core import protective_distance_m
from services.testbed_sim.scenario import _clear_of_boxes

CELL = load_cell("testbed")
REFIT_CELL = "testbed-8plc-refit"  # testbed-8plc's mounts refitted for interleaved curtains (plcsafe instrument-cell --refit-interleaved)


def test_approaches_are_seeded_and_shaped_as_specified():
    a = make_approaches(CELL, "gp4-a1", "reach", 20, 7)
    assert a == make_approaches(CELL, "gp4-a1", "reach", 20, 7) and a != make_approaches(CELL, "gp4-a1", "reach", 20, 8)
    base = np.array(CELL.robot("gp4-a1").base_xyz_m)
    s = protective_distance_m(CELL, "gp4-a1")
    assert s > 0.5 and iso13855_speed_mps(s) == 1.6 and iso13855_speed_mps(0.3) == 2.0
    for x in a:
        assert 0 <= x.azimuth_deg < 360 and x.speed_mps == 1.6 and x.separation_m == s
        assert math.isclose(math.dist(x.start_m[:2], base[:2]), REACH_START_M, rel_tol=1e-9)
        assert REACH_HEIGHTS_M[0] <= x.start_m[2] <= REACH_HEIGHTS_M[1]
        assert math.dist(x.target_m, base) < 1.0  # a point of the arm's envelope
    assert len({round(x.azimuth_deg) for x in a}) > 15
    assert all(x.speed_mps == 2.0 for x in make_approaches(CELL, "gp4-b2", "stress", 5, 7))
    for w in make_approaches(CELL, "gp4-b1", "walk_in", 10, 7):  # walkers never walk through a table
        path = np.linspace(w.start_m[:2], w.target_m[:2], 30)
        assert _clear_of_boxes(path, CELL, 0.18)


def test_no_reach_passes_through_a_table_or_another_arm():
    """Checked on the simulator's own bodies of each reach (services.testbed_sim.actors.Reach,
    its capsules' skeletons), every 10 ms of its motion, against the tables (3D) and against
    the other arms wherever their program takes them (every 20 ms of it, exact distance)."""
    from services.testbed_sim import actors as act
    from services.testbed_sim.core import build_trajectory

    cell = load_cell("testbed-8plc")
    mates = ["gp4-a2", "gp4-b1"]  # the mate across the table, and the nearest arm of the other workstation
    qs = {r: build_trajectory(cell.robot_models[r]).sample_many(np.arange(0.0, build_trajectory(cell.robot_models[r]).period_s, 0.02)) for r in mates}
    approaches = make_approaches(cell, "gp4-a1", "reach", 16, 3) + make_approaches(cell, "gp4-a1", "stress", 4, 3)
    assert len(approaches) == 20 and sum(a.rejected for a in approaches) > 0  # some were re-drawn
    for a in approaches:
        reach = act.Reach("hand", start_s=0.0, from_m=a.start_m, target_m=a.target_m, speed_mps=a.speed_mps, stop_short_m=0.0, hold_s=0.0)
        pts, radii = [], []
        for t in np.arange(0.0, reach.end_s / 2 + 1e-9, 0.01):
            for body in reach.bodies_at(min(t, reach.end_s / 2)):
                local, r = act.skeleton(body.spec)
                pts.append(local @ body.world_from_shape[:3, :3].T + body.world_from_shape[:3, 3])
                radii.append(np.full(len(local), r))
        pts, radii = np.concatenate(pts), np.concatenate(radii)
        for box in cell.static.boxes:
            local = (pts - box.world_from_box[:3, 3]) @ box.world_from_box[:3, :3]
            outside = np.linalg.norm(np.maximum(np.abs(local) - 0.5 * np.asarray(box.size_m), 0.0), axis=1)
            assert (outside > radii).all(), (a.index, a.kind, box.id)
        for rid in mates:
            model, wfb = cell.robot_models[rid], cell.robot(rid).world_from_base
            near = np.linalg.norm(pts - wfb[:3, 3], axis=1) < 1.5
            for q in qs[rid]:
                assert (model.distance_to_surface(pts[near], q, wfb) > radii[near]).all(), (a.index, a.kind, rid)


def test_redrawing_keeps_the_azimuths_uniform():
    """Re-drawn reaches keep their azimuth: over 12 sectors a chi-square test at the 1 % level
    with a fixed seed (one that re-draws many near the mate arm, at 330-30 deg)."""
    from scipy.stats import chisquare

    cell = load_cell("testbed-8plc")
    a = make_approaches(cell, "gp4-a1", "reach", 120, 1)
    assert len(a) == 120 and a == make_approaches(cell, "gp4-a1", "reach", 120, 1)
    counts = np.bincount([int(x.azimuth_deg // 30) for x in a], minlength=12)
    mate_side = [x.rejected for x in a if x.azimuth_deg >= 330 or x.azimuth_deg < 30]
    assert sum(mate_side) > 2 * len(mate_side)  # the rejections are there, and did not starve the sector
    assert counts.min() >= 4 and chisquare(counts).pvalue > 0.01, counts


def _reach(azimuth_deg: float, height_m: float = 1.1) -> Approach:
    base = np.array(CELL.robot("gp4-a1").base_xyz_m)
    u = np.array([math.cos(math.radians(azimuth_deg)), math.sin(math.radians(azimuth_deg))])
    start = (*(base[:2] + REACH_START_M * u), height_m)
    target = (base[0] + 0.25 * u[0], base[1] + 0.25 * u[1], base[2] + 0.35)
    return Approach("gp4-a1", "reach", 0, azimuth_deg, 1.6, tuple(map(float, start)), tuple(map(float, target)), 0.0,
                    protective_distance_m(CELL, "gp4-a1"), 3)


def test_a_reach_from_the_sensors_side_is_stopped_in_time_and_one_from_the_far_side_is_missed():
    cell = _sub_cell(str(CELL.path), "ours", "gp4-a1")
    assert [s.id for s in cell.sensors] == sensors_for(CELL, "gp4-a1") == ["plc-blue"]
    near = run_approach(cell, _reach(250.0), decimate=2)  # from the aisle plc-blue hangs over
    assert near["outcome"] == "in_time", near
    assert near["stop_cause"] == "intrusion" and near["rest_ms"] < (near["contact_ms"] or math.inf)
    far = run_approach(cell, _reach(90.0), decimate=2)  # the long side away from every sensor
    assert far["outcome"] == "missed", far
    assert far["zone_ms"] is not None and far["stop_ms"] is None
    assert run_approach(cell, _reach(250.0), decimate=2) == near  # deterministic


def test_a_robot_resumed_with_the_hand_still_in_its_zone_is_counted_restarted():
    """The hand holds at the arm's path behind the curtain, unseen: under auto resume the arbiter
    lets the arm move again with the hand in its zone: a failure, not in time."""
    cell = _sub_cell(str(CELL.path), "ours", "gp4-a1")
    # seed 1's reach 10 at gp4-a1 (plcsafe bench coverage --cell testbed); the reach from 184 deg this
    # test first used is missed since the planner brings the fallback down beside a robot's run
    hand = Approach("gp4-a1", "reach", 10, 290.39, 1.6, (3.2968, 1.0753, 0.7891), (2.6233, 3.086, 1.2018), 5.57946,
                    protective_distance_m(CELL, "gp4-a1"), 100013)
    out = run_approach(cell, hand, decimate=2)
    assert out["outcome"] == "restarted", out
    assert out["stop_cause"] == "intrusion" and out["zone_ms"] <= out["rest_ms"] <= out["restart_ms"]


def test_the_far_mounts_of_the_four_plc_cell_keep_the_program_in_view():
    """testbed-4plc's far sensors are the near ones turned 180 deg about their workstation: over
    the arms' program at speed nothing is flagged, cut off at the image edge or on the sheet."""
    cell = load_cell("testbed-4plc")
    assert sensors_for(cell, "gp4-a1") == ["plc-blue", "plc-blue-far"]
    _assert_program_in_view(cell, ("plc-blue-far", "plc-red-far"))


def test_the_gap_and_end_mounts_keep_the_program_in_view():
    """testbed-6plc adds the near mounts turned 90 deg towards the gap, testbed-8plc those
    turned the other way, to the end walls: each keeps the program in view as the near ones."""
    six, eight = load_cell("testbed-6plc"), load_cell("testbed-8plc")
    assert sensors_for(six, "gp4-b2") == ["plc-red", "plc-red-far", "plc-red-gap"]
    assert len(sensors_for(eight, "gp4-a1")) == 4
    _assert_program_in_view(eight, ("plc-blue-gap", "plc-red-gap", "plc-blue-end", "plc-red-end"))


def test_the_interleaved_curtains_of_the_refitted_eight_fit_their_images():
    """Interleaved (each arm's own hull at half the frame rate, a larger margin), no arm's
    curtain comes near the reference sheet or the image's edges and none is flagged over the
    program (the driver would report it uncovered: a fail-closed false stop); the mounts of
    testbed.toml, fitted for the pair's 60 Hz curtain, do not fit so, and the refitted mounts
    still fit the pair's curtain (the cell runs without interleaving too)."""
    from deploy.instrument.cellplace import Workstation, interleaved_misfits

    old = load_cell("testbed")
    ws = Workstation(old, ["gp4-a1", "gp4-a2"], 1, 7)
    misfits = interleaved_misfits(ws, old, "plc-blue")
    assert misfits and {r for _, r, _ in misfits} <= {"gp4-a1", "gp4-a2"} and any(w == "on the reference sheet" for *_, w in misfits)
    cell = load_cell(REFIT_CELL)
    for wsid in ("A", "B"):
        robots = [r.id for r in cell.robots if r.workstation == wsid]
        ws = Workstation(cell, robots, 1, 7)
        for s in (s for s in cell.sensors if set(robots) & set(s.guards)):
            assert interleaved_misfits(ws, cell, s.id) == [], s.id
    _assert_program_in_view(cell, tuple(s.id for s in cell.sensors))


@pytest.mark.parametrize("name", ["testbed-4plc-placed", "testbed-6plc-placed", "testbed-8plc-placed"])
def test_the_placed_mounts_keep_the_program_in_view(name):
    """The cells plcsafe instrument-cell wrote: every sensor keeps the program in view."""
    cell = load_cell(name)
    assert cell.simulated and len(sensors_for(cell, "gp4-a1")) == int(name.split("-")[1][0]) // 2
    _assert_program_in_view(cell, tuple(s.id for s in cell.sensors))


def _assert_program_in_view(cell, sensors):
    from services.curtain_planner.core import CurtainPlanner, JointSample
    from services.testbed_sim.core import build_trajectory

    for sid in sensors:
        planner = CurtainPlanner.from_cell(cell, sid)
        a, b = cell.sensor(sid).reference.columns
        trajs = {r: build_trajectory(cell.robot_models[r]) for r in planner.robot_ids}
        for t in np.arange(0.0, trajs[planner.robot_ids[0]].period_s, 0.1):
            joints = {}
            for k, (rid, tr) in enumerate(trajs.items()):
                q, dq = tr.sample(t + k * tr.period_s / len(trajs))  # the pair half a period apart, as the simulator runs it
                joints[rid] = JointSample(cell.robot_models[rid].joint_names, q, dq, 0)
            plan = planner.plan(joints, 0, target_capture_ns=0)
            owned = plan.owners >= 0
            assert not plan.flagged and not owned[0] and not owned[-1] and not owned[a:b].any(), (sid, t)


def test_interleave_sets_the_flag_on_every_sensor_guarding_a_pair_and_keeps_the_sensors():
    src = load_cell("testbed-4plc-placed")
    cell = src.with_interleave()
    assert [s.id for s in cell.sensors] == [s.id for s in src.sensors]
    assert all(s.interleave and s.turns == 2 and s.robot_frame_period_s == 2 * s.frame_period_s for s in cell.sensors)
    assert not any(s.interleave for s in src.sensors)
    assert sensors_for(cell, "gp4-b1") == ["plc-red", "plc-red-2"]
    from services.curtain_planner.core import planners_for

    assert [p.robot_ids for p in planners_for(cell, "plc-red")] == [("gp4-b1",), ("gp4-b2",)]
    assert all(s.interleave for s in _sub_cell(str(src.path), "ours", "gp4-a1", True).sensors)


def test_the_summary_counts_judged_approaches_only():
    rec = lambda outcome, az=10.0, kind="reach", robot="gp4-a1", fs=(): {  # noqa: E731
        "outcome": outcome, "azimuth_deg": az, "kind": kind, "robot": robot, "false_stops": list(fs)}
    records = [rec("in_time"), rec("in_time", 200.0), rec("missed", 95.0), rec("late", 95.0), rec("no_intrusion"),
               rec("not_running"), rec("in_time", kind="stress"), rec("in_time", fs=[{"within_speed_margin": False}])]
    records[2]["rejected"] = 3  # re-drawn reaches (an earlier run's records have no such field: 0)
    t = tally([r for r in records if r["kind"] != "stress"])
    assert (t["approaches"], t["in_time"], t["missed"], t["late"], t["in_time_pct"]) == (5, 3, 1, 1, 60.0)
    assert t["excluded"] == {"no_intrusion": 1, "not_running": 1} and t["false_stops"] == 1
    s = summarise(records, ["gp4-a1"], ["plc-blue"])
    assert s["by_sector"]["90-120"] == {"in_time_pct": 0.0, "approaches": 2, "missed": 1, "late": 1, "restarted": 0, "rejected_draws": 3}
    assert t["rejected_draws"] == 3 and s["by_robot"]["gp4-a1"]["rejected_draws"] == 3
    assert s["by_sector"]["0-30"]["in_time_pct"] == 100.0 and s["by_sector"]["30-60"]["in_time_pct"] is None
    assert s["stress_2mps"]["approaches"] == 1 and len(s["by_sector"]) == 12
    assert sector_of(359.9) == "330-360" and sector_of(0.0) == "0-30"


def test_the_paper_setup_looks_straight_down_with_its_fixed_margin():
    paper = paper_cell(CELL)
    assert paper.safety.margin_mode == "fixed" and paper.safety.fixed_margin_m == 0.30
    for s in paper.sensors:
        assert s.world_from_sensor[2, 2] == pytest.approx(-1.0) and s.xyz_m[2] == 3.35
    assert protective_distance_m(paper, "gp4-a1") == 0.30
    # a cell of more sensors, interleaved, with the zone check: the paper's one per pair, neither
    big = paper_cell(load_cell("testbed-8plc").with_interleave())
    assert [s.id for s in big.sensors] == ["plc-blue", "plc-red"] and not any(s.interleave for s in big.sensors)
    assert big.safety.zone_check_shells == 0 and load_cell("testbed-8plc").safety.zone_check_shells == 6


def test_the_bench_prints_its_figures_and_writes_the_plot(tmp_path, capsys):
    assert main(["--approaches", "1", "--stress", "0", "--no-paper", "--workers", "1", "--json", "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    judged = out["approaches"] + sum(out["excluded"].values())
    assert judged == 4 and out["in_time"] + out["late"] + out["missed"] + out["restarted"] == out["approaches"]
    assert set(out["by_robot"]) == {"gp4-a1", "gp4-a2", "gp4-b1", "gp4-b2"} and out["paper_config"] is None
    assert out["sensors"] == ["plc-blue", "plc-red"] and "loop_3m_s" in out["probe"]
    assert (tmp_path / "coverage_polar.png").stat().st_size > 10_000
    assert len((tmp_path / "approaches.jsonl").read_text().splitlines()) == 4
