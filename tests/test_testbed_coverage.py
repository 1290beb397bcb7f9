"""The testbed's PLC mounts are usable: the planner's ISO 13855 envelope of each pair stays
inside the camera image, clear of the reference-sheet columns, and (almost all of it) inside
the 40 deg laser fan, over random arm poses. This is what chose the mounts in testbed.toml."""

from __future__ import annotations

import numpy as np

from common.bus import now_ns
from common.config import load_cell
from common.sensor import SensorModel
from services.curtain_planner.core import CurtainPlanner, JointSample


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
