"""A bumped sensor stops its robots (issue 19): the whole cell's services, unchanged, in memory on
a virtual clock — the simulator, both planners and drivers, the reconstructor and the arbiter.

plc-blue's simulated device sits somewhere other than the cell file says (its true pose moved
after calibration); everything else uses the cell file. The reconstructor registers plc-blue's
first sweep, publishes its refined pose, and the driver judges it against the cell file's pose
and the cell's bound (2 cm / 0.5 deg):

- moved 5 cm: the estimate exceeds the bound, the driver's Health goes unhealthy naming the
  pose, and the arbiter withdraws the permits of plc-blue's robots with a health-fault incident
  while plc-red's keep running;
- moved 5 mm: the estimate is adopted (Health shows the offset, no fault) and every robot keeps
  running.

plc-blue sweeps every other frame at 2 cm steps (101 curtains, ~3.4 s) instead of the testbed's
1-in-20 at 1 cm, and the devices image at 1/4 resolution, so the run takes seconds.
"""

from __future__ import annotations

import numpy as np

from common.config import Cell, load_cell
from common.pose import pose_delta
from common.runtime import Runtime, VirtualClock
from common.runtime.memory import MemoryBus, MemoryTransport, lockstep
from common.sensor import SensorModel
from services.curtain_planner.core import CurtainPlanner
from services.curtain_planner.node import PlannerService
from services.plc_driver.devices.sim import SimDevice
from services.plc_driver.node import DriverService
from services.reconstructor.node import ReconstructorService
from services.reconstructor.pipeline import Reconstructor
from services.stop_arbiter.incidents import read_incidents
from services.stop_arbiter.node import ArbiterService
from services.testbed_sim.node import SimOptions, SimService
from services.testbed_sim.scenario import parse_scenario

T0 = 1_800_000_000_000_000_000
S = 1_000_000_000
BUMPED = "plc-blue"
A = {"gp4-a1", "gp4-a2"}  # guarded by plc-blue
B = {"gp4-b1", "gp4-b2"}  # guarded by plc-red


def fast_sweep_cell() -> Cell:
    """The testbed with plc-blue sweeping every other frame at 2 cm steps."""
    cell = load_cell("testbed")
    sensors = [s.model_copy(update=dict(schedule=["safety", "sweep"], sweep_step_m=0.02)) if s.id == BUMPED else s for s in cell.sensors]
    return Cell(cell.path, cell.doc.model_copy(update=dict(sensors=sensors)))


def moved(pose: np.ndarray, offset_m: np.ndarray) -> np.ndarray:
    out = pose.copy()
    out[:3, 3] += offset_m
    return out


def run_cell(tmp_path, offset_m: np.ndarray, seconds: float):
    cell = fast_sweep_cell()
    truth = moved(cell.sensor(BUMPED).world_from_sensor, offset_m)
    clock = VirtualClock(T0)
    mem = MemoryBus(clock)
    scenario = parse_scenario({"seed": 1, "duration_s": 60.0, "actors": []})
    services = [SimService(cell, scenario, SimOptions(world_rate_hz=60.0), start_ns=T0),
                ArbiterService(cell, incident_log=tmp_path / "incidents.jsonl", start_ns=T0)]
    drivers, planners = {}, {}
    for s in cell.sensors:
        planners[s.id] = PlannerService(cell, s.id, CurtainPlanner.from_cell(cell, s.id))
        services.append(planners[s.id])
        device = SimDevice(SensorModel.from_config(s), cell, seed=3, decimate=4, true_world_from_sensor=truth if s.id == BUMPED else None)
        drivers[s.id] = DriverService(cell, s.id, device, seed=3, start_ns=T0)
        services.append(drivers[s.id])
    rec = Reconstructor(cell, learn_sweeps=1, min_sweeps=1)
    services.append(ReconstructorService(cell, rec))
    runtimes = [Runtime(svc, MemoryTransport(mem, cell.keys), clock) for svc in services]
    for rt in runtimes:
        rt.__enter__()
    try:
        lockstep(runtimes, clock, until_ns=T0 + int(seconds * S))
    finally:
        for rt in reversed(runtimes):
            rt.__exit__(None, None, None)
    arbiter = services[1].arbiter
    return cell, truth, rec, drivers, planners, arbiter, list(read_incidents(tmp_path / "incidents.jsonl").values())


def test_a_sensor_moved_5_cm_is_a_health_fault_that_stops_its_robots(tmp_path):
    cell, truth, rec, drivers, planners, arbiter, incidents = run_cell(tmp_path, np.array([0.03, -0.04, 0.0]), 5.0)
    est = rec.estimates[BUMPED]
    t, r = pose_delta(est.world_from_sensor, cell.sensor(BUMPED).world_from_sensor)
    assert 0.045 < t < 0.055, t  # the reconstructor found the 5 cm ...
    assert pose_delta(est.world_from_sensor, truth)[0] < 0.01  # ... where the sensor really is
    health = drivers[BUMPED].core.health
    assert health.pose_fault is not None and "exceeds the bound" in health.pose_fault
    assert not health.healthy and health.pose_offset == (0.0, 0.0)  # not adopted
    assert drivers[BUMPED].core.model.world_from_sensor is drivers[BUMPED].device.model.world_from_sensor
    assert drivers["plc-red"].core.health.pose_fault is None
    np.testing.assert_array_equal(planners[BUMPED].planner.sensor.world_from_sensor, cell.sensor(BUMPED).world_from_sensor)  # nor by the planner
    faults = [i for i in incidents if i["cause"] == "health_fault" and i["sensor"] == BUMPED]
    assert {i["robot"] for i in faults} == A, incidents
    assert all("pose refinement" in i["detail"] and "exceeds the bound" in i["detail"] for i in faults), faults
    assert all(i["permit_withdrawn_ns"] > 0 for i in faults)
    for rid in A:
        assert arbiter.robots[rid].state != "RUNNING"
    for rid in B:
        assert arbiter.robots[rid].state == "RUNNING"


def test_a_sensor_moved_5_mm_is_adopted_and_the_robots_keep_running(tmp_path):
    cell, truth, rec, drivers, planners, arbiter, incidents = run_cell(tmp_path, np.array([0.003, -0.004, 0.0]), 5.0)
    core = drivers[BUMPED].core
    assert core.health.pose_fault is None and core.health.healthy
    t, r = core.health.pose_offset
    assert 0.0 < t < 0.02 and r < 0.5
    # the driver now takes its hits to world through the refined pose, near the true one
    assert pose_delta(core.model.world_from_sensor, truth)[0] < pose_delta(cell.sensor(BUMPED).world_from_sensor, truth)[0]
    # and the planner plans its curtains through the same pose
    np.testing.assert_array_equal(planners[BUMPED].planner.sensor.world_from_sensor, core.model.world_from_sensor)
    assert not [i for i in incidents if i["cause"] == "health_fault"], incidents
    for rid in A | B:
        assert arbiter.robots[rid].state == "RUNNING"
