"""The closed loop in virtual time (lab/lockstep.py): deterministic, the services' own cores, the
walk-in stops the robots it should, and messages keep their order on a link."""

from __future__ import annotations

import json

import pytest

from common.config import load_cell
from lab.lockstep import Delay, Delays, Lockstep, run_report
from services.testbed_sim.scenario import parse_scenario
from test_arbiter_support import cell_variant

CELL = load_cell("testbed")
A = {"gp4-a1", "gp4-a2"}
B = {"gp4-b1", "gp4-b2"}

# walk.toml, shortened: a person walks from the aisle at gp4-a1, stands at the table edge, leaves
SHORT_WALK = """
name = "short-walk"
seed = 11
duration_s = 3.5

[[actors]]
id = "walker"
kind = "person"
start_s = 0.8
path_m = [[2.6, 1.0], [2.6, 2.25], [2.6, 1.0]]
dwell_s = [0.0, 0.5, 0.0]
speed_mps = 1.4
"""


@pytest.fixture(scope="module")
def walk_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("scenario") / "short-walk.toml"
    path.write_text(SHORT_WALK)
    return path


@pytest.fixture(scope="module")
def two_runs(walk_file, tmp_path_factory):
    out = [tmp_path_factory.mktemp(f"run{k}") for k in range(2)]
    reports = [run_report(CELL, str(walk_file), d, decimate=4) for d in out]
    return out, reports


def test_the_same_scenario_and_seed_give_identical_reports(two_runs):
    (a, b), _ = two_runs
    assert (a / "report.json").read_bytes() == (b / "report.json").read_bytes()
    assert (a / "report.md").read_text() == (b / "report.md").read_text()
    assert (a / "timeline.png").is_file()


def test_the_walk_in_stops_workstation_a_for_the_walker_and_nothing_at_b(two_runs):
    _, (report, _) = two_runs
    stopped = {t["robot"] for t in report["trials"]}
    assert "gp4-a1" in stopped and stopped <= A
    assert report["intrusions_missed"] == [] and report["stops"]["false_stops"] == []
    assert set(report["stops"]["by_cause"]) == {"intrusion"}  # no watchdog fired: nothing is late in virtual time
    assert report["detections_per_actor"]["walker"]["detected"]
    rates = report["curtain_rates"]
    assert all(r["safety_frames_hz"] > 56 for r in rates.values())  # every safety slot of the schedule kept
    assert "modelled delays" in report["notes"][-1]


def test_links_deliver_in_order_and_detections_leave_after_their_frame_work():
    scenario = parse_scenario(__import__("tomllib").loads(SHORT_WALK))
    msgs = []
    slow = Delays(transport=Delay(4.0, 30.0), frame_work=Delay(12.0, 60.0))  # jitter far above a frame period
    loop = Lockstep(CELL, scenario, seed=5, delays=slow, decimate=4, recorder=lambda m, t: msgs.append((type(m).__name__, m, t)))
    loop.run(2_000_000_000)
    # a link delivers in order (Zenoh does): no Detection reaches the arbiter out of capture order
    assert loop.arbiter.out_of_order == 0
    for sensor in ("plc-blue", "plc-red"):
        dets = [m for kind, m, _ in msgs if kind == "Detection" and m.sensor == sensor]
        assert len(dets) > 50 and all(a.capture_ns < b.capture_ns and a.stamp_ns < b.stamp_ns for a, b in zip(dets, dets[1:]))
    # a Detection leaves at least the frame work after its slot ended
        assert all(d.stamp_ns - d.capture_ns >= 8_000_000 for d in dets)


def test_delays_parse_and_refuse_nonsense():
    d = Delays().with_overrides(["transport=1/4", "planning=0.2"])
    assert d.transport == Delay(1.0, 4.0) and d.planning == Delay(0.2, 0.2)
    with pytest.raises(ValueError, match="NAME=MEDIAN/P99"):
        Delays().with_overrides(["latency=1/2"])
    with pytest.raises(ValueError, match="median <= p99"):
        Delay.parse("3/1")
    assert Delays().describe()["frame_work"] == {"median_ms": 9.0, "p99_ms": 17.0}


def test_cli_writes_the_report(walk_file, tmp_path, capsys):
    from plcsafe.cli import main

    assert main(["lockstep", str(walk_file), "--decimate", "4", "--duration-s", "1.005", "--json", "--out", str(tmp_path)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["lockstep"]["virtual_s"] == 1.005 and (tmp_path / "report.md").is_file()
    assert main(["lockstep", str(walk_file), "--delay", "bogus"]) == 2


def test_with_the_zone_check_the_held_robots_zones_are_swept_before_they_start():
    """safety.zone_check_shells = 4: at start-up every robot is held; its planner learns that
    from the permits and, the robot at rest, sweeps its zone in shells; the arbiter starts it
    only once each shell came back clear, and its curtains are protective again once it runs."""
    cell = cell_variant(zone_check_shells=4)
    scenario = parse_scenario(__import__("tomllib").loads(SHORT_WALK.replace("start_s = 0.8", "start_s = 3.0")))
    curtains = []
    loop = Lockstep(cell, scenario, seed=5, decimate=4, recorder=lambda m, t: curtains.append((t, m)) if type(m).__name__ == "SafetyCurtain" else None)
    loop.run(1_500_000_000)
    assert all(loop.arbiter.permitted(r.id) for r in cell.robots), [loop.arbiter.blocking(r.id, loop.t_ns) for r in cell.robots]
    blue = [m for _, m in curtains if m.sensor == "plc-blue"]
    swept = {k for m in blue for k in m.shells}
    assert swept == {-1, 0, 1, 2, 3}
    assert blue[-1].shells == [-1, -1]  # running: protective
