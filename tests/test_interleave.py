"""Interleaving a sensor's safety frames between the robots it guards (``interleave = true``):
the planner plans one curtain per robot with the longer frame period's margin, the driver images
them in turn and reports a robot without its own curtain uncovered on its turn, the arbiter
counts each robot's runs and deadlines on its own frames only, and the closed loop stops the
approached robot."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import Cell, load_cell
from common.messages import SafetyCurtain, StopCause
from common.safety import debounce_window_frames, stationary_margin_m
from common.sensor import SensorModel
from services.curtain_planner.core import JointSample, planners_for
from services.plc_driver.core import DriverCore
from services.plc_driver.devices.sim import SimDevice
from services.plc_driver.scheduler import planar_ranges
from services.stop_arbiter.core import Arbiter, safety_gap_frames
from test_arbiter_support import NEAR_A1_ONLY, Clock, base_cell, detection
from test_lockstep import SHORT_WALK  # the same short walk-in

A1, A2 = "gp4-a1", "gp4-a2"
SENSOR = "plc-blue"


def interleaved_cell() -> Cell:
    """The testbed with every sensor interleaved (the models shared with the tests' base cell)."""
    base = base_cell()
    cell = base.with_interleave()
    cell.__dict__["robot_models"] = base.robot_models
    return cell


@pytest.fixture(scope="module")
def cell_file(tmp_path_factory):
    """The testbed's cell file with ``interleave = true`` written on both sensors."""
    text = load_cell("testbed").path.read_text()
    assert text.count('guards = ["') == 2
    path = tmp_path_factory.mktemp("cell") / "testbed-interleaved.toml"
    path.write_text(text.replace('guards = ["', 'interleave = true\nguards = ["'))
    return path


def test_the_flag_is_off_by_default_and_read_from_the_cell_file(cell_file):
    plain = load_cell("testbed")
    assert not any(s.interleave for s in plain.sensors) and all(s.turns == 1 for s in plain.sensors)
    cell = load_cell(cell_file)
    s = cell.sensor(SENSOR)
    assert s.interleave and s.turns == 2 and s.robot_frame_period_s == pytest.approx(2 / s.fps)


# --------------------------------------------------------------------------- planner


def _home(cell: Cell, stamp_ns: int = 0) -> dict[str, JointSample]:
    return {r.id: JointSample(cell.robot_models[r.id].joint_names, np.zeros(6), np.zeros(6), stamp_ns) for r in cell.robots}


def test_the_planner_plans_one_curtain_per_robot_with_the_longer_periods_margin():
    plain, cell = base_cell(), interleaved_cell()
    [whole] = planners_for(plain, SENSOR)
    planners = planners_for(cell, SENSOR)
    assert [p.robot_ids for p in planners] == [(A1,), (A2,)]
    joined = whole.plan(_home(plain), 0, target_capture_ns=0)
    period = cell.sensor(SENSOR).frame_period_s
    for p, rid in zip(planners, (A1, A2)):
        plan = p.plan(_home(cell), 0, target_capture_ns=0)
        assert plan.robots == (rid,) and not plan.flagged
        assert set(np.unique(plan.owners)) <= {-1, 0} and (plan.owners == 0).any()
        # at rest: the stationary margin of two frame periods and ceil(K / 2) + 1 of them (+ the hull's sampling error) ...
        sampling = cell.robot_models[rid].sampling_error_m
        assert plan.margin_m == pytest.approx(stationary_margin_m(cell, rid, 2 * period, 2) + sampling)
        # ... the person's approach during the longer debounce window beyond the joint curtain's:
        # 3 frames of 2 camera frames against K + 1 = 5 camera frames
        own, joint = debounce_window_frames(cell, rid, 2), debounce_window_frames(cell, rid)
        assert (own, joint) == (3, 5)
        assert plan.margin_m - joined.margins[joined.robots.index(rid)].total_m == pytest.approx(cell.safety.human_speed_mps * (2 * own - joint) * period)
        # each robot owns at least the columns it owns on the joint curtain (no mate hull in front of it)
        assert (plan.owners == 0).sum() >= (joined.owners == joined.robots.index(rid)).sum()


def test_a_robot_flagged_on_input_is_flagged_on_its_own_curtain_only():
    cell = interleaved_cell()
    joints = _home(cell)
    joints[A1] = "unusable joint message"
    plans = [p.plan(joints, 0, target_capture_ns=0) for p in planners_for(cell, SENSOR)]
    assert plans[0].flagged_robots == [A1] and plans[1].flagged_robots == []
    assert not (plans[0].owners >= 0).any() and (plans[1].owners == 0).any()


# --------------------------------------------------------------------------- driver


def _curtain(model: SensorModel, robot: str | list[str], seq: int, stamp_ns: int) -> SafetyCurtain:
    robots = [robot] if isinstance(robot, str) else robot
    owners = np.full(model.width, -1, dtype=np.int16)
    owners[200:300] = 0
    return SafetyCurtain(
        stamp_ns=stamp_ns, seq=seq, sensor=SENSOR, ranges_m=planar_ranges(model, 3.0).astype(np.float32), owners=owners,
        robots=robots, joint_stamps_ns=[stamp_ns] * len(robots), margin_m=0.3, plan_ns=1000, feasible=True, flagged_robots=[],
    )


def test_the_driver_alternates_the_curtains_and_reports_a_robot_without_one_uncovered():
    cell = interleaved_cell()
    model = SensorModel.from_config(cell.sensor(SENSOR))
    core = DriverCore(cell, SENSOR, SimDevice(model, cell, seed=3, decimate=4), seed=1)
    period = core.period_ns
    assert not core.on_curtain(_curtain(model, [A1, A2], 1, 0)) and core.curtains_rejected == 1  # not one robot's
    assert not core.on_curtain(_curtain(model, "gp4-b1", 2, 0)) and core.curtains_rejected == 2  # not guarded here
    assert core.on_curtain(_curtain(model, A1, 3, 0))
    dets = [out.detection for i in range(12) if (out := core.step(i * period)).detection is not None]
    assert len(dets) >= 8
    for d in dets:
        assert len(d.robots) == 1
    assert [d.robots[0] for d in dets] == [(A1, A2)[k % 2] for k in range(len(dets))]  # in turn, from the first safety slot
    for d in dets:
        if d.robots == [A1]:
            assert d.curtain_seq == 3 and A2 not in d.uncovered_robots
        else:  # no curtain of its own: the laser images nothing on its turn, it is uncovered
            assert d.curtain_seq == -1 and d.uncovered_robots == [A2]
    t = 12 * period
    assert core.on_curtain(_curtain(model, A2, 4, t))
    dets = [out.detection for i in range(12, 20) if (out := core.step(i * period)).detection is not None]
    assert {d.curtain_seq for d in dets if d.robots == [A2]} == {4} and {d.curtain_seq for d in dets if d.robots == [A1]} == {3}
    assert not any(A2 in d.uncovered_robots for d in dets)
    assert not core.on_curtain(_curtain(model, A2, 5, t - 1))  # older than A2's curtain in use
    assert core.on_curtain(_curtain(model, A1, 6, t - 1))  # (not older than A1's)


def test_a_sensor_guarding_one_robot_is_unchanged_by_the_flag():
    base = base_cell()
    sensors = [s.model_copy(update=dict(guards=[A1], interleave=True)) if s.id == SENSOR else s for s in base.doc.sensors]
    cell = Cell(base.path, base.doc.model_copy(update=dict(sensors=sensors)))
    cell.__dict__["robot_models"] = base.robot_models
    assert cell.sensor(SENSOR).turns == 1 and [p.robot_ids for p in planners_for(cell, SENSOR)] == [(A1,)]
    model = SensorModel.from_config(cell.sensor(SENSOR))
    core = DriverCore(cell, SENSOR, SimDevice(model, cell, seed=3, decimate=4), seed=1)
    assert core.on_curtain(_curtain(model, A1, 1, 0))
    dets = [out.detection for i in range(8) if (out := core.step(i * core.period_ns)).detection is not None]
    assert dets and all(d.robots == [A1] and d.curtain_seq == 1 for d in dets)


# --------------------------------------------------------------------------- arbiter


class TurnClock(Clock):
    """The tests' arbiter clock on an interleaved cell: each sensor's frame k is of its
    (k mod n)-th guard's curtain, or of ``only``'s when set."""

    only: dict[str, str] = {}

    def frame(self, hits=None, owners=None, **det_kw):
        self.now += self.period_ns
        self.seq += 1
        from services.stop_arbiter.core import Actions

        acts = Actions()
        for r in self.cell.robots:
            acts.extend(self.arbiter.on_joints(_joints(self.cell, r.id, self.now, self.seq), self.now))
        for s in self.cell.sensors:
            turn = self.only.get(s.id) or s.guards[self.seq % len(s.guards)]
            det = detection(s.id, self.seq, self.now, (hits or {}).get(s.id, ()), (owners or {}).get(s.id), **det_kw)
            acts.extend(self.arbiter.on_detection(det.model_copy(update={"robots": [turn]}), self.now))
        acts.extend(self.arbiter.tick(self.now))
        return self.record(acts)

    def warm_up(self) -> None:
        self.frame()
        self.report_stopped()
        self.frames(2 * (self.cell.safety.resume_clear_frames + 1))
        assert all(self.permitted().values()), [self.arbiter.blocking(r.id, self.now) for r in self.cell.robots]


def _joints(cell, robot, now, seq):
    from test_arbiter_support import joints

    return joints(robot, now, seq=seq)


def test_hits_on_a_robots_curtain_stop_it_alone_and_the_mates_frames_do_not_reset_its_run():
    clock = TurnClock(interleaved_cell())
    clock.warm_up()
    limit = clock.arbiter.robots[A1].runs[SENSOR].limit
    assert limit == 3  # ceil(K / 2) + 1 of its own frames: K = 4 camera frames (common.safety.debounce_window_frames)
    # frame k is A1's when k is even: the hit on A1's frames only; A2's frames between them are
    # clear (no hit), which must not reset A1's run
    for a1_frame in range(1, limit + 1):
        if clock.seq % 2 == 1:  # the next frame is A1's
            clock.frame(hits={SENSOR: np.array([NEAR_A1_ONLY])})
        else:
            clock.frame()
            clock.frame(hits={SENSOR: np.array([NEAR_A1_ONLY])})
        if a1_frame < limit:
            assert all(clock.permitted().values()), a1_frame
        clock.frame()  # A2's, clear
    assert {r for r, ok in clock.permitted().items() if not ok} == {A1}
    [incident] = clock.incidents()
    assert incident.cause == StopCause.INTRUSION and f"for {limit} consecutive frame(s)" in incident.detail


def test_a_hit_on_the_mates_curtain_within_a_robots_reach_counts_for_it_but_only_its_own_frames_clear_it():
    clock = TurnClock(interleaved_cell())
    clock.warm_up()
    arb = clock.arbiter
    limit = arb.robots[A1].runs[SENSOR].limit
    clock.only = {SENSOR: A2}
    # in a column of A2's curtain A2 does not own: near A1 (within its reach), far from A2
    for _ in range(limit - 1):
        clock.frame(hits={SENSOR: np.array([NEAR_A1_ONLY])}, owners={SENSOR: [-1]})
    assert arb.robots[A1].runs[SENSOR].hits == limit - 1 and all(clock.permitted().values())
    clock.frames(3)  # A2's frames, clear: A1's run goes on (they vouch for A2 only)
    assert arb.robots[A1].runs[SENSOR].hits == limit - 1 and arb.robots[A2].runs[SENSOR].clear >= 3
    clock.only = {SENSOR: A1}
    clock.frame()  # A1's own clear frame ends its run
    assert arb.robots[A1].runs[SENSOR].hits == 0
    clock.only = {SENSOR: A2}
    clock.frames(limit, hits={SENSOR: np.array([NEAR_A1_ONLY])}, owners={SENSOR: [-1]})
    assert {r for r, ok in clock.permitted().items() if not ok} == {A1}  # stopped on the mate's curtain, A2 untouched
    assert [i.cause for i in clock.incidents()] == [StopCause.INTRUSION]


def test_a_robots_safety_frame_deadline_counts_its_own_frames_every_nth_slot():
    cell = interleaved_cell()
    cfg = cell.sensor(SENSOR)
    assert safety_gap_frames(cfg.schedule, 1) == 3 and safety_gap_frames(cfg.schedule, 2) == 4  # 19 safety + 1 sweep
    assert safety_gap_frames(["safety"], 2) == 3 and safety_gap_frames(["safety", "safety", "safety", "sweep"], 2) == 4
    clock = TurnClock(cell)
    clock.warm_up()
    assert clock.arbiter.sensors[SENSOR].safety_deadline_ns == int(cell.safety.detection_deadline_frames * 4 * cfg.frame_period_s * 1e9)
    while clock.seq % 2 != 0:  # the last frame was A2's
        clock.frame()
    clock.only = {SENSOR: A1}
    plain_deadline_frames = int(cell.safety.detection_deadline_frames * safety_gap_frames(cfg.schedule))  # 9: the whole sensor's
    clock.frames(plain_deadline_frames + 2)
    assert clock.permitted()[A2]  # beyond a non-interleaved sensor's deadline, within A2's own
    clock.frames(3)
    assert not clock.permitted()[A2] and clock.permitted()[A1]
    assert [c.kind for c in clock.arbiter.causes_of(A2)] == [StopCause.NO_SAFETY_FRAMES]


def test_a_detection_naming_the_wrong_robots_is_malformed_and_stops_the_sensors_robots():
    clock = TurnClock(interleaved_cell())
    clock.warm_up()
    arb: Arbiter = clock.arbiter
    for robots in ([A1, A2], ["gp4-b1"], []):
        clock.now += clock.period_ns
        clock.seq += 1
        det = detection(SENSOR, clock.seq, clock.now).model_copy(update={"robots": robots})
        clock.record(arb.on_detection(det, clock.now))
        assert not clock.permitted()[A1] and not clock.permitted()[A2] and clock.permitted()["gp4-b1"]
        assert {c.kind for r in (A1, A2) for c in arb.causes_of(r)} == {StopCause.DECODE_ERROR}
    det = detection(SENSOR, clock.seq + 1, clock.now + 1).model_copy(update={"robots": [A1], "uncovered_robots": [A2]})
    arb.on_detection(det, clock.now + 1)
    assert arb.malformed == 4
    clock.frames(2 * (clock.cell.safety.resume_clear_frames + 1))
    clock.report_stopped([A1, A2])
    clock.frames(2)
    assert all(clock.permitted().values())  # good frames clear it, as after an undecodable one


def test_a_curtains_margin_is_its_robots_alone():
    clock = TurnClock(interleaved_cell())
    arb = clock.arbiter
    c = SafetyCurtain(stamp_ns=clock.now, seq=0, sensor=SENSOR, ranges_m=np.full(8, 2.5, dtype=np.float32), owners=np.zeros(8, dtype=np.int16),
                      robots=[A1], joint_stamps_ns=[clock.now], margin_m=1.0, plan_ns=1000, feasible=True, flagged_robots=[A1])
    arb.on_curtain(c, clock.now)
    assert arb.sensors[SENSOR].margin_m == {A1: 1.0}
    assert StopCause.CURTAIN_FLAGGED in {c.kind for c in arb.causes_of(A1)}
    assert StopCause.CURTAIN_FLAGGED not in {c.kind for c in arb.causes_of(A2)}
    p = clock.cell.sensor(SENSOR).frame_period_s
    assert arb.robots[A2].default_margin_m[SENSOR] == pytest.approx(stationary_margin_m(clock.cell, A2, 2 * p, 2))


# --------------------------------------------------------------------------- closed loop

def test_a_lockstep_walk_in_on_an_interleaved_cell_stops_the_approached_robot(cell_file, tmp_path):
    from common.messages import Incident
    from lab.lockstep import Lockstep
    from services.testbed_sim.scenario import load_scenario

    walk = tmp_path / "short-walk.toml"
    walk.write_text(SHORT_WALK)
    incidents: list[Incident] = []
    curtains: list[SafetyCurtain] = []

    def record(msg, t_ns):
        if isinstance(msg, Incident) and msg.robot_stopped_ns == 0:
            incidents.append(msg)
        elif isinstance(msg, SafetyCurtain):
            curtains.append(msg)

    loop = Lockstep(load_cell(cell_file), load_scenario(walk), decimate=4, recorder=record)
    loop.run(3_500_000_000)
    # the planner nodes sent one curtain per robot each frame, the robots' own
    assert {tuple(c.robots) for c in curtains if c.sensor == SENSOR} == {(A1,), (A2,)}
    # the walker (from 0.8 s, 1.25 m at 1.4 m/s to gp4-a1's table edge) trips gp4-a1 on its own curtain's hits
    tripped = [i for i in incidents if i.robot == A1 and "intrusion (plc-blue)" in i.detail]
    assert tripped and 0.8e9 < tripped[0].detection_ns < 0.8e9 + 1.25 / 1.4 * 1e9 + 0.5e9, [(i.robot, i.detail) for i in incidents]
    assert not any("intrusion" in i.detail for i in incidents if i.robot in ("gp4-b1", "gp4-b2"))


def test_the_planner_node_publishes_each_robots_curtain_every_tick(router):
    import threading

    from common.bus import Bus, Shutdown, wait_for_liveliness
    from common.runtime import run
    from conftest import wait_until
    from services.curtain_planner.node import NodeOptions, PlannerService
    from test_planner_node import Curtains

    cell = interleaved_cell()
    shutdown = Shutdown(install=False)
    service = PlannerService(cell, SENSOR, planners_for(cell, SENSOR), NodeOptions(rate_hz=50))
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("rc", run(service, router.client(), shutdown=shutdown)), daemon=True)
    thread.start()
    try:
        with Bus(router.client(), cell.keys, "test", "client") as bus:
            assert wait_for_liveliness(bus.session, cell.keys.alive("curtain_planner", SENSOR), 10.0)
            curtains = Curtains(bus)
            assert wait_until(lambda: len(curtains.after(0)) >= 6, 10.0)
            got = curtains.after(0)
            curtains.close()
    finally:
        shutdown.set()
        thread.join(timeout=5)
    assert not thread.is_alive() and result.get("rc") == 0
    # no joints yet: each curtain holds one robot, flagged on its own curtain only, in turn
    assert all(len(c.robots) == 1 and c.flagged_robots == c.robots for c in got)
    assert {c.robots[0] for c in got} == {A1, A2}
    seqs = [c.seq for c in got]
    assert seqs == sorted(seqs) and all(got[k].robots != got[k + 1].robots for k in range(len(got) - 1))
