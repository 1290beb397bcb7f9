"""Curtain planner core: geometry, margin, galvo, input checks. No network."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.config import IntrinsicsConfig, SensorConfig, load_cell
from common.robot import RobotModel, pose_matrix
from common.safety import ResponseTimes, protective_margin, response_times
from common.sensor import SensorModel
from lab.bench import naive_planner as naive
from services.curtain_planner.core import (
    CurtainPlanner,
    GuardedRobot,
    JointSample,
    PlannerOptions,
    curtain_message,
    static_fallback_ranges,
    to_float32_conservative,
)
from services.curtain_planner.galvo import make_feasible
from reference.planner_geometry import distance_to_polygon, grown_entry_ranges, hull_xz

CELL = load_cell("testbed")
GP4 = CELL.robot_models["gp4-a1"]
NOW_NS = 10**18

BOX_URDF = """<?xml version="1.0"?>
<robot name="box">
  <link name="base_link">
    <collision><origin xyz="0 0 0" rpy="0 0 0"/><geometry><box size="{sx} {sy} {sz}"/></geometry></collision>
  </link>
  <link name="a"/>
  <link name="b"/>
  <joint name="j1" type="revolute">
    <parent link="base_link"/><child link="a"/><origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="1" effort="1"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="a"/><child link="b"/><origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" velocity="1" effort="1"/>
  </joint>
</robot>
"""


def sensor_model(xyz=(0.0, 0.0, 3.0), rpy_deg=(180.0, 0.0, 0.0), width=128, fov_deg=60.8, laser_fov_deg=40.0) -> SensorModel:
    fx = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    cfg = SensorConfig(
        id="s",
        xyz_m=tuple(xyz),
        rpy_deg=tuple(rpy_deg),
        intrinsics=IntrinsicsConfig(fx=fx, fy=fx, cx=(width - 1) / 2, cy=50.0, width=width, height=100),
        laser_fov_deg=laser_fov_deg,
        guards=["r"],
    )
    return SensorModel.from_config(cfg)


def times(reaction_s=0.09, stopping_s=0.28, frame_s=1 / 60) -> ResponseTimes:
    return ResponseTimes(reaction_s, stopping_s, frame_s)


def still(model: RobotModel, q, stamp_ns=NOW_NS, qdot=None) -> JointSample:
    q = np.asarray(q, dtype=np.float64)
    return JointSample(model.joint_names, q, np.zeros_like(q) if qdot is None else np.asarray(qdot, float), stamp_ns)


def box_model(tmp_path: Path, size=(0.4, 0.3, 0.5)) -> RobotModel:
    path = tmp_path / "box.urdf"
    path.write_text(BOX_URDF.format(sx=size[0], sy=size[1], sz=size[2]))
    return RobotModel.from_urdf(path)


def segment_distances(points: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(K,) min distance from points (P, 2) to each segment [0, ends[k]] (K, 2)."""
    length2 = np.einsum("ij,ij->i", ends, ends)
    s = np.clip(points @ ends.T / length2, 0.0, 1.0)  # (P, K)
    foot = s[..., None] * ends[None]
    return np.min(np.linalg.norm(points[:, None, :] - foot, axis=2), axis=0)


# ----------------------------------------------------------------------------- property


@st.composite
def scenes(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    sensor = sensor_model(
        xyz=(rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(2.6, 3.6)),
        rpy_deg=(180 + rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-180, 180)),
        width=96,
    )
    robots, joints = [], {}
    for k in range(2):
        base = pose_matrix((rng.uniform(-0.9, 0.9), rng.uniform(-0.9, 0.9), rng.uniform(0.0, 0.8)), (0, 0, rng.uniform(-math.pi, math.pi)))
        rid = f"r{k}"
        robots.append(GuardedRobot(rid, GP4, base, times()))
        q = rng.uniform(GP4.lower_rad, GP4.upper_rad)
        qdot = rng.normal(0.0, 0.3, len(q))
        joints[rid] = JointSample(GP4.joint_names, q, qdot, NOW_NS - int(rng.uniform(0, 0.05) * 1e9))
    fallback = draw(st.sampled_from(["off", "fixed", "floor"]))
    return sensor, robots, joints, fallback


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_curtain_never_touches_a_robot_and_is_tight(scene):
    sensor, robots, joints, fallback = scene
    planner = CurtainPlanner(sensor, robots, PlannerOptions(fallback=fallback, capture_lead_s=0.01))
    plan = planner.plan(joints, NOW_NS)
    assert plan.target_capture_ns == NOW_NS + 10_000_000
    finite = np.isfinite(plan.ranges_m)
    ends = sensor.column_dirs_xz[finite] * plan.ranges_m[finite, None]
    checked = 0
    for i, robot in enumerate(robots):
        if robot.robot_id in plan.flagged:
            assert "inside" in plan.flagged[robot.robot_id]
            assert not np.any(plan.owners == i)
            continue
        margin = plan.margins[i].total_m
        # The hull input is the robot's collision points at the predicted pose, in the sensor x-z plane.
        points = plan.points_xz[i]
        if ends.size:
            # Along every lit column ray, the stretch from the sensor to the curtain stays a
            # full margin away from every collision point of every robot.
            assert segment_distances(points, ends).min() >= margin - 1e-6
        # Tight: each planned point on a hull lies on the grown boundary.
        hull = plan.hulls_xz[i]
        for c in np.flatnonzero(plan.owners == i):
            p = plan.raw_ranges_m[c] * sensor.column_dirs_xz[c]
            if plan.raw_ranges_m[c] >= sensor.max_range_m:
                continue
            assert abs(distance_to_polygon(p, hull) - margin) <= 1e-3
            checked += 1
    assert np.all(~finite | (plan.ranges_m <= np.nan_to_num(plan.raw_ranges_m, nan=np.inf) + 1e-12))
    # galvo: what is published is followable
    assert plan.feasible
    assert sensor.galvo_feasible(to_float32_conservative(plan.ranges_m).astype(np.float64))
    assert checked or not np.any(plan.owners >= 0)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_predicted_pose_points_and_hull(seed):
    """The hull is built from the collision points at q + qdot·(target - stamp), clamped."""
    rng = np.random.default_rng(seed)
    sensor = sensor_model(width=64)
    base = pose_matrix((0.3, 0.0, 0.0), (0, 0, 0))
    planner = CurtainPlanner(sensor, [GuardedRobot("r", GP4, base, times())], PlannerOptions(fallback="off"))
    q = rng.uniform(GP4.lower_rad, GP4.upper_rad)
    qdot = rng.normal(0, 1.0, 6)
    stamp = NOW_NS - 20_000_000
    target = NOW_NS + 15_000_000
    plan = planner.plan({"r": JointSample(GP4.joint_names, q, qdot, stamp)}, NOW_NS, target_capture_ns=target)
    q_pred = np.clip(q + qdot * 0.035, GP4.lower_rad, GP4.upper_rad)
    expect = sensor.to_sensor(GP4.collision_points_in_world(q_pred, base))[:, [0, 2]]
    np.testing.assert_allclose(plan.points_xz[0], expect, atol=1e-9)
    assert plan.target_capture_ns == target
    assert plan.joint_stamps_ns == [stamp]
    hull = hull_xz(expect)
    assert all(distance_to_polygon(p, hull) < 1e-9 for p in expect)


# ----------------------------------------------------------------------------- hand-checked


def test_box_in_front_of_the_sensor_gives_the_trigonometric_ranges(tmp_path):
    """Sensor 3 m above the floor looking down; a 0.4 x 0.3 x 0.5 m box centred 0.25 m
    above the floor under it. In the sensor x-z plane the box is x in [-0.2, 0.2], depth
    in [2.5, 3.0]; grown by m = 0.1 its top face is at depth 2.4 for |x| <= 0.2 and the
    corners are arcs of radius 0.1 around (±0.2, 2.5)."""
    box = box_model(tmp_path)
    sensor = sensor_model(width=128)
    base = pose_matrix((0.0, 0.0, 0.25), (0, 0, 0))
    planner = CurtainPlanner(sensor, [GuardedRobot("box", box, base, times())], PlannerOptions(fallback="off", fixed_margin_m=0.1, galvo=False))
    plan = planner.plan({"box": still(box, [0.0, 0.0])}, NOW_NS)
    assert plan.margin_m == pytest.approx(0.1)
    dirs = sensor.column_dirs_xz
    alpha = np.arctan2(dirs[:, 0], dirs[:, 1])
    checked_top = checked_arc = 0
    for c in range(sensor.width):
        tan_a = math.tan(alpha[c])
        x_at_top = 2.4 * tan_a
        if abs(x_at_top) <= 0.2:  # through the grown top face
            assert plan.ranges_m[c] == pytest.approx(2.4 / math.cos(alpha[c]), abs=1e-9)
            assert plan.owners[c] == 0
            checked_top += 1
        else:
            # ray vs circle around (±0.2, 2.5), r = 0.1: t² - 2t(d·v) + |v|² - r² = 0
            vx = math.copysign(0.2, tan_a)
            b = dirs[c, 0] * vx + dirs[c, 1] * 2.5
            disc = b * b - (vx * vx + 2.5**2 - 0.01)
            if disc >= 0:
                assert plan.ranges_m[c] == pytest.approx(b - math.sqrt(disc), abs=1e-9)
                checked_arc += 1
            else:  # passes outside the corner arc: misses the grown box (its sides face away)
                assert math.isnan(plan.ranges_m[c]) and plan.owners[c] == -1
    assert checked_top >= 10 and checked_arc >= 1


def test_two_robots_split_owners_where_their_hulls_meet(tmp_path):
    box = box_model(tmp_path, size=(0.3, 0.3, 0.4))
    sensor = sensor_model(width=128)
    left = GuardedRobot("left", box, pose_matrix((-0.35, 0.0, 0.3), (0, 0, 0)), times())
    right = GuardedRobot("right", box, pose_matrix((0.25, 0.0, 0.5), (0, 0, 0)), times())  # higher: nearer the sensor
    opts = PlannerOptions(fallback="off", fixed_margin_m=0.15, galvo=False)
    both = CurtainPlanner(sensor, [left, right], opts).plan({"left": still(box, [0, 0]), "right": still(box, [0, 0])}, NOW_NS)
    only_left = CurtainPlanner(sensor, [left], opts).plan({"left": still(box, [0, 0])}, NOW_NS)
    only_right = CurtainPlanner(sensor, [right], opts).plan({"right": still(box, [0, 0])}, NOW_NS)
    a = np.nan_to_num(only_left.ranges_m, nan=np.inf)
    b = np.nan_to_num(only_right.ranges_m, nan=np.inf)
    expect = np.minimum(a, b)
    np.testing.assert_allclose(np.nan_to_num(both.ranges_m, nan=np.inf), expect)
    hit = np.isfinite(expect)
    np.testing.assert_array_equal(both.owners[hit], np.where(a <= b, 0, 1)[hit])
    assert np.all(both.owners[~hit] == -1)
    # Owners split once, left robot's columns first (sensor x = world x here)
    owned = both.owners[both.owners >= 0]
    assert owned[0] == 0 and owned[-1] == 1
    assert np.count_nonzero(np.diff(owned) != 0) == 1


def test_naive_reference_agrees_with_the_vectorised_core():
    planner = CurtainPlanner.from_cell(CELL, "plc-blue", galvo=False)
    rng = np.random.default_rng(7)
    for _ in range(3):
        joints = {r.robot_id: still(r.model, rng.uniform(r.model.lower_rad, r.model.upper_rad) * 0.6) for r in planner.robots}
        plan = planner.plan(joints, NOW_NS)
        hulls = [None if h is None else [tuple(v) for v in h] for h in plan.hulls_xz]
        margins = [0.0 if m is None else m.total_m for m in plan.margins]
        ranges, owners = naive.plan_ranges(planner.sensor.column_dirs_xz.tolist(), hulls, margins, planner.fallback_ranges_m.tolist(), planner.sensor.max_range_m)
        np.testing.assert_allclose(np.array(ranges), plan.raw_ranges_m, atol=1e-6, equal_nan=True)
        np.testing.assert_array_equal(np.array(owners), plan.owners)


def test_floor_fallback_follows_the_floor_and_the_table():
    """Straight down from 3.35 m over a 0.7 m high table: the centre column meets the table top
    at 2.65 m, a column beyond the table's edge meets the floor."""
    sensor = sensor_model(xyz=(0.0, 0.0, 3.35), width=128)
    table = (pose_matrix((0.0, 0.0, 0.35), (0, 0, 0)), np.array([1.0, 0.8, 0.7]))
    ranges = static_fallback_ranges(sensor, 0.0, [table])
    floor = static_fallback_ranges(sensor, 0.0, [])
    dz = sensor.column_dirs_xz[:, 1]
    x_at_top = sensor.column_dirs_xz[:, 0] / dz * 2.65
    on_table = np.abs(x_at_top) < 0.5 - 1e-6
    off_table = np.abs(x_at_top) > 0.5 + 1e-6  # passes outside the table top, so outside the table
    assert on_table.any() and off_table.any()
    np.testing.assert_allclose(floor, 3.35 / dz, rtol=1e-12)
    np.testing.assert_allclose(ranges[on_table], 2.65 / dz[on_table], rtol=1e-12)
    np.testing.assert_allclose(ranges[off_table], 3.35 / dz[off_table], rtol=1e-12)
    # the testbed planner's fallback is never beyond the floor, and nearer where the table is
    planner = CurtainPlanner.from_cell(CELL, "plc-blue", fallback="floor")
    bare = static_fallback_ranges(planner.sensor, CELL.static.floor_z_m, [])
    both = np.isfinite(bare) & np.isfinite(planner.fallback_ranges_m)
    assert np.all(planner.fallback_ranges_m[both] <= bare[both] + 1e-12)
    assert np.any(planner.fallback_ranges_m[both] < bare[both] - 0.5)
    plan = planner.plan({}, NOW_NS)  # no joints: every robot flagged, the floor/table curtain only
    assert set(plan.flagged) == {"gp4-a1", "gp4-a2"}
    assert np.all(plan.owners == -1)


# ----------------------------------------------------------------------------- margin


def test_margin_equals_iso13855_for_a_stationary_robot():
    s = CELL.safety
    t = response_times(CELL, "gp4-a1", 1 / 60)
    expect_t = (s.debounce_frames + 1) / 60 + s.planning_s + s.transport_s + s.robot_stopping_time_s
    assert t.total_s == pytest.approx(expect_t)
    m = protective_margin(t, human_speed_mps=s.human_speed_mps, robot_speed_mps=0.0, intrusion_allowance_m=0.05)
    assert m.total_m == pytest.approx(s.human_speed_mps * expect_t + 0.05)
    assert m.iso13855_m == pytest.approx(m.total_m)
    # and in the planner, a robot at rest gets K·T + C + its uncertainty terms only
    planner = CurtainPlanner.from_cell(CELL, "plc-blue", position_uncertainty_m=0.0)
    q = np.zeros(6)
    plan = planner.plan({r.robot_id: still(r.model, q) for r in planner.robots}, NOW_NS)
    got = plan.margins[0]
    assert got.robot_speed_mps == 0.0
    assert got.total_m == pytest.approx(s.human_speed_mps * expect_t + s.intrusion_allowance_m + GP4.sampling_error_m)
    assert plan.margin_m == pytest.approx(got.total_m)


def test_margin_grows_with_robot_speed_and_response_time():
    planner = CurtainPlanner.from_cell(CELL, "plc-blue")
    q = np.array([0.3, 0.2, -0.1, 0.5, 0.4, 0.0])
    margins = []
    for scale in (0.0, 0.2, 0.5, 1.0):
        qdot = scale * np.array([1.0, -0.8, 0.6, 1.5, 1.0, 2.0])
        plan = planner.plan({r.robot_id: still(r.model, q, qdot=qdot) for r in planner.robots}, NOW_NS)
        margins.append(plan.margins[0].total_m)
    assert all(b > a for a, b in zip(margins, margins[1:]))
    base = protective_margin(times(0.09, 0.28), human_speed_mps=1.6, robot_speed_mps=0.5)
    slower_stop = protective_margin(times(0.09, 0.5), human_speed_mps=1.6, robot_speed_mps=0.5)
    slower_react = protective_margin(times(0.2, 0.28), human_speed_mps=1.6, robot_speed_mps=0.5)
    assert slower_stop.total_m > base.total_m and slower_react.total_m > base.total_m
    fixed = protective_margin(times(), human_speed_mps=1.6, robot_speed_mps=2.0, fixed_margin_m=0.3)
    assert fixed.total_m == pytest.approx(0.3)


def test_strict_robot_reacts_after_one_frame():
    t = response_times(CELL, "gp4-a1", 0.02)
    assert t.reaction_s == pytest.approx(0.02 * (CELL.debounce_frames("gp4-a1") + 1) + CELL.safety.planning_s + CELL.safety.transport_s)


# ----------------------------------------------------------------------------- galvo


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["steps", "noise", "spikes"]))
def test_galvo_makes_infeasible_curtains_feasible_only_moving_towards_the_sensor(seed, kind):
    rng = np.random.default_rng(seed)
    sensor = sensor_model(width=256, laser_fov_deg=60)
    w = sensor.width
    if kind == "steps":
        raw = np.repeat(rng.uniform(1.5, 4.0, 8), w // 8)
    elif kind == "noise":
        raw = 2.5 + rng.normal(0, 0.3, w)
    else:
        raw = np.full(w, 3.0)
        raw[rng.integers(0, w, 6)] = rng.uniform(1.0, 2.0, 6)
    raw[rng.integers(0, w, 3)] = np.nan if seed % 2 else raw[0]
    assert not sensor.galvo_feasible(raw)
    out, feasible, lit = make_feasible(sensor, raw)
    assert feasible and sensor.galvo_feasible(out)
    assert sensor.galvo_feasible(to_float32_conservative(out).astype(np.float64))
    both = np.isfinite(out)
    assert np.all(np.isfinite(raw[both]))
    assert np.all(out[both] <= raw[both] + 1e-12)  # only ever towards the sensor
    np.testing.assert_array_equal(lit, both)


def test_galvo_leaves_a_feasible_curtain_alone():
    sensor = sensor_model(width=256)
    raw = np.full(sensor.width, 2.5) / sensor.column_dirs_xz[:, 1]  # a plane at depth 2.5
    raw[~sensor.in_laser_fov(raw)] = np.nan
    assert sensor.galvo_feasible(raw)
    out, feasible, _ = make_feasible(sensor, raw)
    assert feasible
    np.testing.assert_allclose(out, raw, rtol=1e-12, equal_nan=True)


def test_testbed_curtains_are_feasible_after_the_galvo_stage():
    planner = CurtainPlanner.from_cell(CELL, "plc-blue")
    rng = np.random.default_rng(3)
    for _ in range(10):
        joints = {r.robot_id: JointSample(r.model.joint_names, rng.uniform(r.model.lower_rad, r.model.upper_rad) * 0.7, rng.normal(0, 0.3, 6), NOW_NS) for r in planner.robots}
        plan = planner.plan(joints, NOW_NS)
        assert plan.feasible
        finite = np.isfinite(plan.ranges_m)
        assert np.all(plan.ranges_m[finite] <= plan.raw_ranges_m[finite] + 1e-12)


def test_float32_rounding_is_towards_the_sensor():
    r = np.random.default_rng(0).uniform(0.5, 8.0, 1000)
    r[::7] = np.nan
    out = to_float32_conservative(r)
    assert out.dtype == np.float32
    finite = np.isfinite(r)
    assert np.all(out[finite].astype(np.float64) <= r[finite])
    assert np.all(np.abs(out[finite] - r[finite]) < 1e-6)
    assert np.all(np.isnan(out[~finite]))


# ----------------------------------------------------------------------------- bad input


def test_stale_joints_flag_one_robot_and_the_other_keeps_its_curtain():
    planner = CurtainPlanner.from_cell(CELL, "plc-blue")
    q = np.array([0.2, 0.3, 0.1, 0.0, 0.5, 0.0])
    fresh = {r.robot_id: still(r.model, q) for r in planner.robots}
    good = planner.plan(fresh, NOW_NS)
    assert not good.flagged and set(np.unique(good.owners)) >= {0, 1}
    timeout_ns = int(CELL.safety.joint_timeout_s * 1e9)
    stale = dict(fresh, **{"gp4-a2": still(GP4, q, stamp_ns=NOW_NS - timeout_ns - 1)})
    plan = planner.plan(stale, NOW_NS)
    assert list(plan.flagged) == ["gp4-a2"] and "stale" in plan.flagged["gp4-a2"]
    assert plan.flagged_robots == ["gp4-a2"]
    assert plan.hulls_xz[1] is None and not np.any(plan.owners == 1)
    assert plan.joint_stamps_ns == [NOW_NS, 0]  # nothing of a2's was used
    # robot 0 keeps exactly the curtain it has on its own
    alone = planner.plan({"gp4-a1": fresh["gp4-a1"]}, NOW_NS)
    np.testing.assert_array_equal(plan.owners, alone.owners)
    np.testing.assert_allclose(plan.ranges_m, alone.ranges_m, equal_nan=True)
    assert np.any(plan.owners == 0)


@pytest.mark.parametrize(
    "names, position, velocity, why",
    [
        (GP4.joint_names, [0, np.nan, 0, 0, 0, 0], None, "invalid"),
        (GP4.joint_names, [0, 0, 9.0, 0, 0, 0], None, "invalid"),  # out of limits
        (("joint_1_s", "joint_2_l", "joint_3_u", "joint_4_r", "joint_5_b", "bogus"), [0] * 6, None, "invalid"),
        (GP4.joint_names[:5], [0] * 5, None, "invalid"),
        (GP4.joint_names, [0] * 6, [0, 0, np.inf, 0, 0, 0], "velocit"),
    ],
)
def test_invalid_joints_flag_the_robot(names, position, velocity, why):
    planner = CurtainPlanner.from_cell(CELL, "plc-blue")
    position = np.asarray(position, dtype=np.float64)
    velocity = np.zeros(len(position)) if velocity is None else np.asarray(velocity, dtype=np.float64)
    joints = {"gp4-a1": JointSample(tuple(names), position, velocity, NOW_NS), "gp4-a2": still(GP4, np.zeros(6))}
    plan = planner.plan(joints, NOW_NS)
    assert list(plan.flagged) == ["gp4-a1"] and why in plan.flagged["gp4-a1"]
    assert not np.any(plan.owners == 0) and np.any(plan.owners == 1)


def test_joint_names_in_another_order_are_mapped():
    planner = CurtainPlanner.from_cell(CELL, "plc-blue")
    q = np.array([0.2, 0.3, 0.1, 0.4, 0.5, 0.6])
    qdot = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    order = [5, 3, 1, 0, 2, 4]
    shuffled = JointSample(tuple(GP4.joint_names[i] for i in order), q[order], qdot[order], NOW_NS)
    a = planner.plan({"gp4-a1": shuffled}, NOW_NS)
    b = planner.plan({"gp4-a1": still(GP4, q, qdot=qdot)}, NOW_NS)
    np.testing.assert_allclose(a.ranges_m, b.ranges_m, equal_nan=True)
    assert a.margins[0].total_m == pytest.approx(b.margins[0].total_m)


def test_sensor_inside_a_grown_hull_flags_the_robot(tmp_path):
    box = box_model(tmp_path)
    sensor = sensor_model(xyz=(0.0, 0.0, 1.0))
    base = pose_matrix((0.0, 0.0, 0.25), (0, 0, 0))  # box top 0.5 m, sensor 0.5 m above it
    planner = CurtainPlanner(sensor, [GuardedRobot("box", box, base, times())], PlannerOptions(fallback="fixed", fallback_range_m=2.0, fixed_margin_m=0.6))
    plan = planner.plan({"box": still(box, [0, 0])}, NOW_NS)
    assert "inside" in plan.flagged["box"]
    assert np.all(plan.owners == -1)
    assert grown_entry_ranges(sensor.column_dirs_xz, hull_xz(plan.points_xz[0]), 0.6) is None


# ----------------------------------------------------------------------------- speed bound


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_compiled_chain_is_pinocchio_and_its_speed_bound_is_the_robot_model_bound(seed):
    """The planner's compiled kinematics give Pinocchio's samples in any sensor frame, and its
    v_r (on the extreme samples only) is RobotModel's bound, exactly."""
    from common.kinematics import Chain, extreme_point_index

    rng = np.random.default_rng(seed)
    extreme = extreme_point_index(GP4)
    assert 0 < len(extreme) < GP4.n_points
    chain = Chain.from_model(GP4, extreme)
    base = pose_matrix(rng.uniform(-2, 2, 3), rng.uniform(-math.pi, math.pi, 3))
    sensor_from_world = np.linalg.inv(pose_matrix(rng.uniform(-3, 3, 3), rng.uniform(-math.pi, math.pi, 3)))
    rot_xz_t = np.ascontiguousarray(sensor_from_world[[0, 2], :3].T)
    trans_xz = sensor_from_world[[0, 2], 3].copy()
    q = rng.uniform(GP4.lower_rad, GP4.upper_rad)
    qdot = rng.normal(0.0, 2.0, 6)
    xz, extreme_xz = np.empty((GP4.n_points, 2)), np.empty((len(extreme), 2))
    speed = chain.geometry(q, qdot, base, rot_xz_t, trans_xz, xz, extreme_xz)
    points = GP4.collision_points_in_world(q, base)
    np.testing.assert_allclose(xz, points @ rot_xz_t + trans_xz, atol=1e-12)
    np.testing.assert_array_equal(extreme_xz, xz[extreme])
    assert speed == pytest.approx(GP4.point_velocity_bound_mps(q, qdot), rel=1e-9)
    # and it is a bound: no sample moves faster over a short step
    dt = 1e-6
    moved = GP4.collision_points_in_world(np.clip(q + qdot * dt, GP4.lower_rad, GP4.upper_rad), base)
    assert np.max(np.linalg.norm(moved - points, axis=1)) / dt <= speed * (1 + 1e-3) + 1e-6


def test_compiled_chain_refuses_a_model_it_disagrees_with():
    """The chain checks itself against Pinocchio when built: a wrong joint placement is refused."""
    from common.kinematics import Chain, extreme_point_index

    good = Chain.from_model(GP4, extreme_point_index(GP4))
    placement = good.placement.copy()
    placement[3, 2, 3] += 1e-6  # joint 3 a micrometre off
    bad = Chain(good.parent, placement, good.axis, good.kind, good.q_index, good.points_local, good.point_joint, good.extreme, good.moved, good.widen, good.actuated)
    with pytest.raises(RuntimeError, match="disagrees with Pinocchio"):
        bad._check(GP4)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 300))
def test_galvo_lower_hull_is_the_qhull_lower_hull(seed, n):
    from scipy.spatial import ConvexHull

    from services.curtain_planner.kernels import lower_hull

    rng = np.random.default_rng(seed)
    y = np.cumsum(rng.normal(0, 1, n)) + rng.normal(0, 0.1, n) * rng.integers(0, 2)
    idx = lower_hull(y)
    assert idx[0] == 0 and idx[-1] == n - 1
    c = np.arange(n, dtype=np.float64)
    env = np.interp(c, c[idx], y[idx])
    assert np.all(env <= y + 1e-9)  # a minorant
    assert np.all(np.diff(env, 2) >= -1e-9)  # convex
    pts = np.column_stack([c, y])
    vertices = ConvexHull(pts).vertices  # ccw: from the leftmost point the lower chain first
    ordered = np.roll(vertices, -int(np.argmin(pts[vertices, 0])))
    lower = ordered[: int(np.argmax(pts[ordered, 0])) + 1]
    np.testing.assert_allclose(env, np.interp(c, c[lower], y[lower]), atol=1e-9)


# ----------------------------------------------------------------------------- compiled kernels vs the numpy reference


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["cloud", "collinear", "coincident", "near"]))
def test_compiled_hull_and_cast_agree_with_the_numpy_reference(seed, kind):
    """kernels.hull_ccw is Qhull's hull, and kernels.cast_hulls gives the numpy reference's entry ranges
    (and its "sensor inside" verdict) to 1e-9 m, on ordinary, degenerate and close hulls."""
    from services.curtain_planner.kernels import cast_hulls, hull_ccw

    rng = np.random.default_rng(seed)
    sensor = sensor_model(width=256)
    dirs = np.ascontiguousarray(sensor.column_dirs_xz)
    angles = np.arctan2(dirs[:, 0], dirs[:, 1])
    centre = np.array([rng.uniform(-1.5, 1.5), rng.uniform(0.3, 4.0) if kind == "near" else rng.uniform(2.0, 5.0)])
    if kind == "cloud":
        points = centre + rng.normal(0, 0.3, (int(rng.integers(3, 200)), 2))
    elif kind == "coincident":
        points = np.repeat(centre[None], 5, axis=0)
    elif kind == "collinear":
        points = centre + np.outer(rng.uniform(-0.5, 0.5, 20), rng.normal(size=2))
    else:
        points = centre + rng.uniform(-0.4, 0.4, (30, 2))
    margin = float(rng.uniform(0.0, 1.5))
    out = np.empty((len(points) + 1, 2))
    count = hull_ccw(points, out)
    hull = out[:count]
    # every point within the hull (to rounding), and each vertex one of the points
    assert all(distance_to_polygon(p, hull) < 1e-9 for p in points) if count >= 3 else True
    assert all(np.min(np.abs(points - v).sum(axis=1)) == 0.0 for v in hull)
    if kind in ("cloud", "near"):
        np.testing.assert_allclose(np.sort(hull, axis=0), np.sort(hull_xz(points), axis=0), atol=1e-12)
    entry = np.empty((1, len(dirs)))
    inside = cast_hulls(dirs, angles, hull[None].copy(), np.array([count]), np.array([margin]), entry)
    if count >= 3:
        expect = grown_entry_ranges(dirs, hull, margin)
        assert inside[0] == (expect is None)
        if expect is not None:
            assert np.array_equal(np.isfinite(entry[0]), np.isfinite(expect))
            both = np.isfinite(expect)
            np.testing.assert_allclose(entry[0][both], expect[both], atol=1e-9)
    nearest = float(np.min(np.hypot(hull[:, 0], hull[:, 1]))) if count < 3 else None
    if count == 1:  # a point: its grown hull is the disc
        assert inside[0] == (nearest <= margin)
    if count == 2:  # a segment: the origin is inside its stadium within the margin
        a, b = hull
        s_foot = np.clip(-a @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        assert inside[0] == (float(np.hypot(*(a + s_foot * (b - a)))) <= margin)
    if not inside[0]:  # against the pure-Python reference too (a point is a disc for it)
        py_hull = [(float(x), float(z)) for x, z in hull]
        if count == 1:
            (vx, vz), = py_hull
            b_dot = dirs @ hull[0]
            disc = b_dot**2 - (vx * vx + vz * vz - margin * margin)
            expect_py = np.where((disc >= 0) & (b_dot > 0), b_dot - np.sqrt(np.maximum(disc, 0.0)), np.inf)
        else:
            expect_py = [naive.entry_range(float(dx), float(dz), py_hull, margin) for dx, dz in dirs]
        np.testing.assert_allclose(entry[0], expect_py, atol=1e-9)
    else:
        assert np.all(np.isinf(entry[0]))


def test_a_held_robot_at_rest_has_its_zone_swept_in_shells_and_a_moving_one_never(tmp_path):
    """zone_check_shells = 3: while held and at rest, the box's hull is grown from just clear
    of its own surface (the curtain's half-thickness at its bottom, 3.0 m deep, + 2 cm position
    uncertainty + the sampling error) in 3 steps towards its 0.4 m margin, then by the whole of
    it, frame by frame; interleaved between two robots (turns = 2) the cycle gets one more
    protective frame, so that a curtain imaged on every other tick still shows every shell. The
    other robot's curtain stays protective; let run, the protective curtain comes back."""
    box = box_model(tmp_path)
    sensor = sensor_model(width=128)
    robots = [GuardedRobot("box", box, pose_matrix((0.0, 0.0, 0.25), (0, 0, 0)), times()),
              GuardedRobot("far", box, pose_matrix((5.0, 0.0, 0.25), (0, 0, 0)), times())]
    planner = CurtainPlanner(sensor, robots, PlannerOptions(fallback="off", fixed_margin_m=0.4, galvo=False, zone_check_shells=3, turns=2))
    joints = {"box": still(box, [0.0, 0.0]), "far": still(box, [0.0, 0.0])}
    top = int(np.argmin(np.abs(sensor.column_dirs_xz[:, 0])))  # the column straight down, through the top face at depth 2.5
    depth = lambda plan: float(plan.ranges_m[top] * sensor.column_dirs_xz[top, 1])  # noqa: E731
    protective = planner.plan(joints, NOW_NS)
    assert protective.shells == [-1, -1] and depth(protective) == pytest.approx(2.5 - 0.4)
    planner.set_held("box", True)
    plans = [planner.plan(joints, NOW_NS) for _ in range(10)]
    assert [p.shells[0] for p in plans] == [0, 1, 2, -1, -1] * 2 and all(p.shells[1] == -1 for p in plans)
    inner = 0.5 * float(sensor.thickness_m(3.0)) + 0.02 + box.sampling_error_m
    assert 0.02 < inner < 0.2
    assert [depth(p) for p in plans[:4]] == pytest.approx([2.5 - inner - (0.4 - inner) * k / 3 for k in range(3)] + [2.1])
    assert all(p.margin_m == pytest.approx(0.4) for p in plans)  # the protective distance the arbiter maps by stays
    planner.set_held("box", False)
    assert planner.plan(joints, NOW_NS).shells == [-1, -1]
    msg = curtain_message("s", plans[0], 0, NOW_NS)
    assert msg.shells == [0, -1]
    assert CurtainPlanner(sensor, robots[:1], PlannerOptions(fallback="off", fixed_margin_m=0.4, galvo=False)).plan(joints, NOW_NS).shells == []


def test_a_held_robot_that_moves_keeps_its_protective_curtain():
    """Whatever a Permit says, the zone is swept only once the robot's own joints say it is at
    rest: a robot still stopping (or one a wrong permit calls held) keeps its protective curtain."""
    planner = CurtainPlanner.from_cell(CELL, "plc-blue", zone_check_shells=4)
    q = np.array([0.3, 0.2, -0.1, 0.5, 0.4, 0.0])
    moving = {r.robot_id: still(r.model, q, qdot=0.2 * np.array([1.0, -0.8, 0.6, 1.5, 1.0, 2.0])) for r in planner.robots}
    at_rest = {r.robot_id: still(r.model, q) for r in planner.robots}
    planner.set_held("gp4-a1", True)
    assert [planner.plan(moving, NOW_NS).shells for _ in range(3)] == [[-1, -1]] * 3
    assert [planner.plan(at_rest, NOW_NS).shells[0] for _ in range(5)] == [0, 1, 2, 3, -1]


def test_a_run_of_a_robots_columns_is_joined_from_the_fallback_without_a_hole():
    """Traced on testbed-8plc (plc-blue-end, gp4-a1): the floor behind the hull's silhouette lay
    further out than the hull's edge, and the galvo stage's parabola under that step dipped into
    the robot's first columns beyond the laser fan (unlit). With the fallback columns beside the
    run brought down to its edge (kernels._join_runs) the run is lit, its columns no further
    than planned, and the chain is followable."""
    from services.curtain_planner.kernels import JOIN_COLUMNS, _join_runs, make_feasible_angles

    sensor = SensorModel.from_config(load_cell("testbed-8plc").sensor("plc-blue-end"))
    w, dirs, b, fov = sensor.width, sensor.column_dirs_xz, sensor.baseline_m, sensor.laser_half_fov_rad
    owners = np.full(w, -1, dtype=np.int16)
    owners[143:230] = 0
    c = np.arange(w)
    theta = np.where(owners >= 0, math.radians(-18.1) + math.radians(0.1) * (c - 143), math.radians(-17.3) + math.radians(0.1) * (c - 139))
    ranges = b * np.cos(theta) / (dirs[:, 0] * np.cos(theta) - dirs[:, 1] * np.sin(theta))
    assert np.all(ranges > 0) and np.allclose(sensor.laser_angles_rad(ranges), theta)
    owned = owners >= 0

    def galvo(theta0, raw):
        out = np.empty(w)
        feasible = make_feasible_angles(raw, theta0.copy(), dirs, b, fov, sensor.max_step_rad, sensor.max_step_change_rad, out)
        return out, feasible

    plain, _ = galvo(theta, ranges)
    assert np.isnan(plain[owned]).sum() >= 5  # the hole, as traced

    joined, raw = theta.copy(), ranges.copy()
    changed = _join_runs(joined, raw, owners, dirs, b, fov, sensor.max_range_m, JOIN_COLUMNS)
    assert changed.any() and not changed[owned].any() and np.array_equal(raw[owned], ranges[owned])  # only fallback columns move
    assert np.all(raw[changed] < ranges[changed]) and not changed[:143 - JOIN_COLUMNS].any()  # nearer, and only beside the run
    assert np.allclose(sensor.laser_angles_rad(raw), joined) and np.all((raw[changed] > 0) & (raw[changed] <= sensor.max_range_m))
    out, feasible = galvo(joined, raw)
    assert feasible and sensor.galvo_feasible(out)
    assert np.isfinite(out[owned]).all()
    assert np.all(out[owned] <= ranges[owned] + 1e-12)  # never further out than planned where a robot is
