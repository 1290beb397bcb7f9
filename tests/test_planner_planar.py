"""Fixed planar curtains (the paper's baseline): one constant-depth plane in front of the
robots, fixed at start-up, carrying the dynamic plan's flags."""

from __future__ import annotations

import numpy as np

from common.bus import now_ns
from common.config import load_cell
from services.curtain_planner.core import CurtainPlanner, JointSample
from services.curtain_planner.planar import FixedPlanar

CELL = load_cell("testbed")


def _joints(t: int, q_scale: float = 0.0, stale: str | None = None) -> dict:
    out = {}
    for rid in CELL.sensor("plc-blue").guards:
        m = CELL.robot_models[rid]
        q = q_scale * (m.upper_rad - m.lower_rad) / 4
        out[rid] = JointSample(m.joint_names, q, np.zeros(len(q)), t if rid != stale else t - 10**9)
    return out


def test_plane_is_fixed_at_the_front_of_the_first_envelope_and_never_touches_the_robots():
    planner = CurtainPlanner.from_cell(CELL, "plc-blue")
    planar = FixedPlanar(planner.sensor)
    t = now_ns()
    first = planner.plan(_joints(t), t)
    p1 = planar.apply(first)
    lit = np.isfinite(p1.ranges_m)
    depth = planner.sensor.depth_m(p1.ranges_m)[lit]
    assert lit.sum() > 100 and np.allclose(depth, depth[0])
    owned = first.owners >= 0
    assert depth[0] == np.min(planner.sensor.depth_m(first.raw_ranges_m)[owned & np.isfinite(first.raw_ranges_m)])
    assert p1.feasible
    for rid in first.robots:  # every robot point lies behind the plane
        pts = planner.sensor.to_sensor(CELL.robot_models[rid].collision_points_in_world(np.zeros(6), CELL.robot(rid).world_from_base))
        assert pts[:, 2].min() > depth[0]
    # later plans, with the robots elsewhere, image the same plane
    t2 = now_ns()
    p2 = planar.apply(planner.plan(_joints(t2, 0.3), t2))
    assert np.array_equal(p2.ranges_m, p1.ranges_m, equal_nan=True) and np.array_equal(p2.owners, p1.owners)
    # its reported margin covers how far in front of the robots the plane lies
    assert p1.margin_m >= first.margin_m
    for rid in first.robots:
        pts = planner.sensor.to_sensor(CELL.robot_models[rid].collision_points_in_world(np.zeros(6), CELL.robot(rid).world_from_base))
        on_plane = planner.sensor.control_points_xz(p1.ranges_m)[lit & (first.owners == first.robots.index(rid))]
        if on_plane.size:  # (one arm may hide the other's columns)
            gap = np.min(np.linalg.norm(on_plane[:, None, :] - pts[None, :, [0, 2]], axis=2), axis=1)
            assert gap.max() <= p1.margin_m + 1e-6


def test_flags_still_stop_and_an_unplaced_plane_is_laser_off():
    planner = CurtainPlanner.from_cell(CELL, "plc-blue")
    planar = FixedPlanar(planner.sensor)
    t = now_ns()
    unplaced = planar.apply(planner.plan(_joints(t, stale="gp4-a2"), t))
    assert np.isnan(unplaced.ranges_m).all() and set(unplaced.flagged_robots) >= {"gp4-a2"}
    placed = planar.apply(planner.plan(_joints(t), t))
    assert not placed.flagged
    later = planar.apply(planner.plan(_joints(t, stale="gp4-a1"), t))
    assert later.flagged_robots == ["gp4-a1"] and np.isfinite(later.ranges_m).any()


def test_configured_depth():
    planner = CurtainPlanner.from_cell(CELL, "plc-blue")
    t = now_ns()
    p = FixedPlanar(planner.sensor, 2.25).apply(planner.plan(_joints(t), t))
    lit = np.isfinite(p.ranges_m)
    assert np.allclose(planner.sensor.depth_m(p.ranges_m)[lit], 2.25)
