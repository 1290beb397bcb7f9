"""The testbed's PLC mounts are usable: the planner's ISO 13855 envelope of each pair stays
inside the camera image, clear of the reference-sheet columns, and (almost all of it) inside
the 40 deg laser fan, over random arm poses; and over the pick-and-place program the simulated
arms run, at speed, every planned column is within the laser fan and clear of the sheet. This is what chose the
mounts in testbed.toml."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.bus import now_ns
from common.config import load_cell
from common.sensor import SensorModel
from services.curtain_planner.core import CurtainPlanner, JointSample
from services.testbed_sim.core import SimCore
from services.testbed_sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def test_envelope_of_each_pair_fits_its_sensor():
    cell = load_cell("testbed")
    rng = np.random.default_rng(7)
    for sensor in cell.sensors:
        planner = CurtainPlanner.from_cell(cell, sensor.id)
        model = SensorModel.from_config(sensor)
        a, b = sensor.reference.columns
        owned_total = unlit_total = 0
        for _ in range(15):
            t = now_ns()
            joints = {}
            for rid in sensor.guards:
                m = cell.robot_models[rid]
                q = rng.uniform(0.4 * m.lower_rad, 0.4 * m.upper_rad)
                joints[rid] = JointSample(names=m.joint_names, position_rad=q, velocity_rad_s=np.zeros(len(q)), stamp_ns=t)
                pts = model.to_sensor(m.collision_points_in_world(q, cell.robot(rid).world_from_base))
                col = model.cx + model.fx * pts[:, 0] / pts[:, 2]
                row = model.cy + model.fy * pts[:, 1] / pts[:, 2]
                assert (pts[:, 2] > 0).all() and ((col >= 0) & (col < model.width) & (row >= 0) & (row < model.height)).all()
            plan = planner.plan(joints, t)
            owned = plan.owners >= 0
            assert not owned[0] and not owned[-1], "envelope cut off at the image edge"
            assert not owned[a:b].any(), "envelope on the reference-sheet columns"
            owned_total += owned.sum()
            unlit_total += (owned & ~model.in_laser_fov(plan.raw_ranges_m)).sum()
        assert unlit_total / owned_total < 0.02, (sensor.id, unlit_total / owned_total)


def test_program_at_speed_never_leaves_its_sensor():
    """A planned column the driver cannot image (behind the reference sheet, or beyond the laser
    fan) makes its robot uncovered, and the arbiter stops it: with the previous mounts and sheet
    (columns 488-511) gp4-a1's envelope reached the sheet for ~0.15 s of every 5.6 s cycle and
    the demo stopped it each time."""
    cell = load_cell("testbed")
    sim = SimCore(cell, load_scenario(ROOT / "deploy" / "scenarios" / "empty.toml"))
    period_s = max(rc.trajectory.period_s for rc in sim.robots.values())
    for sensor in cell.sensors:
        planner = CurtainPlanner.from_cell(cell, sensor.id)
        model = SensorModel.from_config(sensor)
        a, b = sensor.reference.columns
        for t in np.arange(0.0, period_s, 0.01):
            joints = {}
            for rid in sensor.guards:
                rc = sim.robots[rid]
                q, dq = rc.trajectory.sample(rc.s + t)  # the path rate is 1 at full speed
                joints[rid] = JointSample(names=rc.model.joint_names, position_rad=q, velocity_rad_s=dq, stamp_ns=0)
            plan = planner.plan(joints, 0, target_capture_ns=0)
            owned = plan.owners >= 0
            assert not plan.flagged, (sensor.id, t, plan.flagged)
            assert not owned[0] and not owned[-1], (sensor.id, t, "envelope cut off at the image edge")
            assert not owned[a:b].any(), (sensor.id, t, "envelope on the reference-sheet columns")
            lit = owned & np.isfinite(plan.ranges_m)  # unlit columns are NaN already (docs/curtain_planner.md)
            beyond = np.abs(model.laser_angles_rad(plan.ranges_m))[lit] - model.laser_half_fov_rad
            assert (beyond <= 1e-9).all(), (sensor.id, t, "a planned column the laser cannot reach")
