"""Robot model: GP4 kinematics against an independent chain, collision points, checks, speed bounds."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import PlcsafeError
from common.robot import GP4_URDF, JointError, RobotModel, collision_points_many, pose_matrix

GP4_JOINTS = ("joint_1_s", "joint_2_l", "joint_3_u", "joint_4_r", "joint_5_b", "joint_6_t")
GP4_LIMITS_DEG = [(-170, 170), (-110, 130), (-65, 200), (-200, 200), (-123, 123), (-455, 455)]
GP4_VELOCITY_DEG_S = [465, 465, 525, 565, 565, 1000]


@pytest.fixture(scope="module")
def gp4() -> RobotModel:
    return RobotModel.from_urdf(GP4_URDF, name="robot_a")


_GP4 = RobotModel.from_urdf(GP4_URDF, name="robot_a")  # for hypothesis tests (no function fixtures)


# -- an independent forward-kinematics chain, from DESIGN.md section 5 -------------------------


def rot(axis, angle):
    """4x4 rotation by angle about a unit axis (Rodrigues), written out here on purpose."""
    x, y, z = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    c, s, v = math.cos(angle), math.sin(angle), 1 - math.cos(angle)
    m = np.eye(4)
    m[:3, :3] = [
        [c + x * x * v, x * y * v - z * s, x * z * v + y * s],
        [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
        [z * x * v - y * s, z * y * v + x * s, c + z * z * v],
    ]
    return m


def trans(x, y, z):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def gp4_chain(q):
    """base_from_<frame> for every GP4 link and tool0, by hand."""
    frames = {}
    t = trans(0, 0, 0.330) @ rot((0, 0, 1), q[0])
    frames["link_1_s"] = t
    t = t @ rot((0, 1, 0), q[1])
    frames["link_2_l"] = t
    t = t @ trans(0, 0, 0.260) @ rot((0, -1, 0), q[2])
    frames["link_3_u"] = t
    t = t @ trans(0.290, 0, 0.015) @ rot((-1, 0, 0), q[3])
    frames["link_4_r"] = t
    t = t @ rot((0, -1, 0), q[4])
    frames["link_5_b"] = t
    t = t @ rot((-1, 0, 0), q[5])
    frames["link_6_t"] = t
    # tool0: 0.072 m along x, then roll 180 deg and pitch -90 deg (z out of the flange)
    frames["tool0"] = t @ trans(0.072, 0, 0) @ rot((0, 1, 0), -math.pi / 2) @ rot((1, 0, 0), math.pi)
    return frames


def q_in_limits():
    return st.tuples(
        *[st.floats(math.radians(lo), math.radians(hi), allow_nan=False) for lo, hi in GP4_LIMITS_DEG]
    ).map(np.array)


def poses():
    coord = st.floats(-5, 5, allow_nan=False)
    angle = st.floats(-math.pi, math.pi, allow_nan=False)
    return st.tuples(st.tuples(coord, coord, coord), st.tuples(angle, angle, angle)).map(
        lambda xr: pose_matrix(*xr)
    )


# -- kinematics ---------------------------------------------------------------------------------


def test_gp4_tool0_at_zero(gp4):
    base_from_tool = gp4.frame_in_base(np.zeros(6), "tool0")
    np.testing.assert_allclose(base_from_tool[:3, 3], [0.362, 0.0, 0.605], atol=1e-12)
    # ROS-I tool0: z out of the flange, i.e. along the base x axis at zero
    np.testing.assert_allclose(base_from_tool[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)


def test_gp4_joints_and_limits(gp4):
    assert gp4.joint_names == GP4_JOINTS
    np.testing.assert_allclose(gp4.lower_rad, np.radians([lo for lo, _ in GP4_LIMITS_DEG]), atol=1e-12)
    np.testing.assert_allclose(gp4.upper_rad, np.radians([hi for _, hi in GP4_LIMITS_DEG]), atol=1e-12)
    np.testing.assert_allclose(gp4.velocity_limit_rad_s, np.radians(GP4_VELOCITY_DEG_S), atol=1e-12)
    assert {"base_link", "tool0", *[f"link_{i}" for i in ("1_s", "2_l", "3_u", "4_r", "5_b", "6_t")]} <= set(
        gp4.frame_names
    )
    assert gp4.collision_link_names == ("base_link", "link_1_s", "link_2_l", "link_3_u", "link_4_r", "link_5_b", "link_6_t")


@settings(max_examples=60, deadline=None)
@given(q=q_in_limits())
def test_gp4_fk_matches_independent_chain(q):
    expected = gp4_chain(q)
    for frame, base_from_frame in expected.items():
        got = _GP4.frame_in_base(q, frame)
        np.testing.assert_allclose(got[:3, 3], base_from_frame[:3, 3], atol=1e-9, err_msg=frame)
        np.testing.assert_allclose(got[:3, :3], base_from_frame[:3, :3], atol=1e-9, err_msg=frame)


@settings(max_examples=30, deadline=None)
@given(q=q_in_limits(), world_from_base=poses())
def test_world_pose_is_applied(q, world_from_base):
    expected = gp4_chain(q)
    np.testing.assert_allclose(
        _GP4.frame_in_world(q, "tool0", world_from_base), world_from_base @ expected["tool0"], atol=1e-9
    )
    links = _GP4.link_poses_in_world(q, world_from_base)
    for link, world_from_link in zip(_GP4.collision_link_names, links):
        base_from_link = np.eye(4) if link == "base_link" else expected[link]
        np.testing.assert_allclose(world_from_link, world_from_base @ base_from_link, atol=1e-9, err_msg=link)
    points_in_base = _GP4.collision_points_in_world(q, np.eye(4))
    points_in_world = _GP4.collision_points_in_world(q, world_from_base)
    np.testing.assert_allclose(
        points_in_world, points_in_base @ world_from_base[:3, :3].T + world_from_base[:3, 3], atol=1e-9
    )


def test_primitives_match_pinocchio_geometry_loader(gp4):
    """Our XML reading of <collision> agrees with Pinocchio's own (coal) loader, where installed."""
    pin = pytest.importorskip("pinocchio")
    pytest.importorskip("coal")
    geometry = pin.buildGeomFromUrdf(gp4.pin_model, str(GP4_URDF), pin.GeometryType.COLLISION)
    assert len(geometry.geometryObjects) == len(gp4.primitives)
    q = np.array([0.3, -0.4, 0.5, 1.0, -0.7, 2.0])
    data = gp4.pin_model.createData()
    geometry_data = pin.GeometryData(geometry)
    pin.updateGeometryPlacements(gp4.pin_model, data, geometry, geometry_data, q)
    ours = gp4.primitive_poses_in_world(q, np.eye(4))
    for (prim, world_from_prim), obj, placement in zip(ours, geometry.geometryObjects, geometry_data.oMg):
        np.testing.assert_allclose(world_from_prim, placement.homogeneous, atol=1e-12, err_msg=obj.name)
        assert math.isclose(prim.radius_m, getattr(obj.geometry, "radius"))
        if prim.kind == "cylinder":
            assert math.isclose(prim.length_m, 2 * obj.geometry.halfLength)


# -- collision points ---------------------------------------------------------------------------


def test_point_count_and_sampling_error(gp4):
    assert 100 <= gp4.n_points <= 400
    assert 0 < gp4.sampling_error_m <= 0.003
    assert set(np.unique(gp4.point_primitive_index)) == set(range(len(gp4.primitives)))


@settings(max_examples=20, deadline=None)
@given(qs=st.lists(q_in_limits(), min_size=1, max_size=5), world_from_base=poses())
def test_batched_points_equal_per_config(qs, world_from_base):
    q_batch = np.stack(qs)
    batched = _GP4.collision_points_in_world(q_batch, world_from_base)
    assert batched.shape == (len(qs), _GP4.n_points, 3) and batched.dtype == np.float64
    for q, points in zip(qs, batched):
        np.testing.assert_allclose(points, _GP4.collision_points_in_world(q, world_from_base), atol=1e-12)
    # one base pose per configuration
    per_config_poses = np.stack([world_from_base @ pose_matrix([i, 0, 0], [0, 0, 0.1 * i]) for i in range(len(qs))])
    batched = _GP4.collision_points_in_world(q_batch, per_config_poses)
    for q, pose, points in zip(qs, per_config_poses, batched):
        np.testing.assert_allclose(points, _GP4.collision_points_in_world(q, pose), atol=1e-12)


def test_collision_points_many(gp4):
    other = RobotModel.from_urdf(GP4_URDF, name="robot_b")
    models = [gp4, other, gp4.renamed("robot_c")]
    rng = np.random.default_rng(1)
    qs = [rng.uniform(gp4.lower_rad, gp4.upper_rad) for _ in models]
    bases = [pose_matrix([i, 1.0, 0.7], [0, 0, i]) for i in range(3)]
    out = collision_points_many(models, qs, bases)
    assert len(out) == 3
    for model, q, base, points in zip(models, qs, bases, out):
        np.testing.assert_allclose(points, model.collision_points_in_world(q, base), atol=1e-12)
    with pytest.raises(ValueError):
        collision_points_many(models, qs[:2], bases)


@settings(max_examples=20, deadline=None)
@given(q=q_in_limits(), world_from_base=poses())
def test_points_lie_on_their_primitive_surface(q, world_from_base):
    points = _GP4.collision_points_in_world(q, world_from_base)
    per_primitive = _GP4.distances_to_primitives(points, q, world_from_base)
    own = per_primitive[_GP4.point_primitive_index, np.arange(len(points))]
    np.testing.assert_allclose(own, 0.0, atol=1e-12)
    # on its own surface, so never outside the robot (points inside another primitive are < 0)
    assert np.all(_GP4.distance_to_surface(points, q, world_from_base) <= 1e-12)


@settings(max_examples=20, deadline=None)
@given(q=q_in_limits())
def test_geometry_covers_the_kinematic_skeleton(q):
    """Every segment between successive joint origins, and tool0, lies inside the primitives."""
    chain = gp4_chain(q)
    origins = [np.array([0.0, 0.0, 0.01])] + [chain[f][:3, 3] for f in ("link_1_s", "link_3_u", "link_4_r", "tool0")]
    t = np.linspace(0.0, 1.0, 25)[:, None]
    skeleton = np.concatenate([a + t * (b - a) for a, b in zip(origins[:-1], origins[1:])])
    assert np.all(_GP4.distance_to_surface(skeleton, q, np.eye(4)) < -0.005)


def test_hull_of_samples_encloses_each_primitive_within_sampling_error(gp4):
    """max over directions of (true support - sample support) is the hull's shortfall."""
    q = np.array([0.2, 0.3, -0.1, 0.4, 0.5, 0.6])
    points = gp4.collision_points_in_world(q, np.eye(4))
    directions = np.random.default_rng(0).normal(size=(20000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    worst = 0.0
    for index, (prim, base_from_prim) in enumerate(gp4.primitive_poses_in_world(q, np.eye(4))):
        local = (points[gp4.point_primitive_index == index] - base_from_prim[:3, 3]) @ base_from_prim[:3, :3]
        sample_support = (directions @ local.T).max(axis=1)
        if prim.kind == "sphere":
            true_support = np.full(len(directions), prim.radius_m)
        else:
            true_support = prim.radius_m * np.hypot(directions[:, 0], directions[:, 1]) + 0.5 * prim.length_m * np.abs(
                directions[:, 2]
            )
        worst = max(worst, float((true_support - sample_support).max()))
    assert 0.0 < worst <= gp4.sampling_error_m + 1e-12
    # and the bound is not loose by more than a factor ~2 (the planner pays for it in margin)
    assert worst > 0.5 * gp4.sampling_error_m


def test_distance_to_surface_known_values(gp4):
    q = np.zeros(6)
    world_from_base = pose_matrix([2.0, 1.0, 0.7], [0.0, 0.0, math.pi / 2])
    points_in_base = np.array(
        [
            [0.30, 0.0, 0.10],  # 0.20 beside the base cylinder (r 0.10), far from everything else
            [0.00, 0.0, 0.10],  # inside the base, 0.10 from its side wall and its floor
            [0.30, 0.0, -0.10],  # below the base: nearest point is the rim (0.10, 0, 0)
            [0.29, 0.0, 0.805],  # 0.20 above the wrist centre (sphere r 0.06) -> 0.14
        ]
    )
    points_in_world = points_in_base @ world_from_base[:3, :3].T + world_from_base[:3, 3]
    np.testing.assert_allclose(
        gp4.distance_to_surface(points_in_world, q, world_from_base),
        [0.20, -0.10, math.hypot(0.2, 0.1), 0.14],
        atol=1e-12,
    )
    with pytest.raises(ValueError, match=r"\(K, 3\)"):
        gp4.distance_to_surface(np.zeros((3, 2)), q, world_from_base)


# -- joint checks ---------------------------------------------------------------------------------


def test_check_joints_reorders(gp4):
    q = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    names = list(reversed(GP4_JOINTS))
    np.testing.assert_array_equal(gp4.check_joints(names, q[::-1]), q)
    np.testing.assert_array_equal(gp4.check_joints(GP4_JOINTS, q), q)


@pytest.mark.parametrize(
    ("names", "values", "field", "pattern"),
    [
        (("joint_1_s", "joint_2_l", "joint_3_u", "joint_4_r", "joint_5_b", "joint_7"), [0] * 6, "joint_7", "unknown joint 'joint_7'"),
        (GP4_JOINTS, [0, 0, float("nan"), 0, 0, 0], "joint_3_u", "joint 'joint_3_u' position is nan"),
        (GP4_JOINTS, [0, 0, 0, float("inf"), 0, 0], "joint_4_r", "joint 'joint_4_r' position is inf"),
        (GP4_JOINTS, [0, math.radians(131), 0, 0, 0, 0], "joint_2_l", r"joint 'joint_2_l' position 2.28.* outside its limits"),
        (GP4_JOINTS, [math.radians(-171), 0, 0, 0, 0, 0], "joint_1_s", r"joint 'joint_1_s' .*\[-170.0, 170.0\] deg"),
        (GP4_JOINTS[:5], [0] * 5, "joint_6_t", r"missing joint\(s\) \['joint_6_t'\]"),
        (GP4_JOINTS[:5] + ("joint_1_s",), [0] * 6, "joint_1_s", "given twice"),
        (GP4_JOINTS, [0] * 5, "position_rad", "6 joint names"),
    ],
)
def test_check_joints_rejects(gp4, names, values, field, pattern):
    with pytest.raises(JointError, match=pattern) as info:
        gp4.check_joints(names, values)
    assert info.value.field == field
    assert info.value.robot == "robot_a"
    assert "robot 'robot_a'" in str(info.value)
    assert isinstance(info.value, ValueError) and isinstance(info.value, PlcsafeError)


def test_check_joints_tolerance(gp4):
    at_limit = gp4.upper_rad.copy()
    at_limit[1] += 5e-4
    np.testing.assert_array_equal(gp4.check_joints(GP4_JOINTS, at_limit), at_limit)
    with pytest.raises(JointError):
        gp4.check_joints(GP4_JOINTS, at_limit, tolerance_rad=1e-4)


def test_shape_errors(gp4):
    with pytest.raises(ValueError, match=r"\(6,\) or \(B, 6\)"):
        gp4.collision_points_in_world(np.zeros(5), np.eye(4))
    with pytest.raises(ValueError, match="world_from_base"):
        gp4.collision_points_in_world(np.zeros(6), np.eye(3))
    with pytest.raises(ValueError, match="world_from_base"):
        gp4.collision_points_in_world(np.zeros((2, 6)), np.stack([np.eye(4)] * 3))
    with pytest.raises(KeyError, match="unknown frame 'flange'"):
        gp4.frame_in_base(np.zeros(6), "flange")


def test_renamed_shares_geometry(gp4):
    other = gp4.renamed("robot_z")
    assert other.name == "robot_z" and gp4.name == "robot_a"
    q = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    np.testing.assert_array_equal(other.collision_points_in_world(q, np.eye(4)), gp4.collision_points_in_world(q, np.eye(4)))
    with pytest.raises(JointError, match="robot 'robot_z'"):
        other.check_joints(GP4_JOINTS, [9.0] * 6)
    with pytest.raises(AttributeError):
        other.name = "again"


def test_model_is_immutable_and_thread_safe(gp4):
    with pytest.raises(AttributeError):
        gp4.name = "other"
    with pytest.raises(ValueError):
        gp4.lower_rad[0] = 0.0
    rng = np.random.default_rng(2)
    qs = rng.uniform(gp4.lower_rad, gp4.upper_rad, size=(4, 200, 6))
    expected = [gp4.collision_points_in_world(q, np.eye(4)) for q in qs]
    results: list = [None] * 4

    def work(i):
        results[i] = np.stack([gp4.collision_points_in_world(q, np.eye(4)) for q in qs[i]])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for got, want in zip(results, expected):
        np.testing.assert_array_equal(got, want)


def test_pose_matrix_is_urdf_rpy():
    roll, pitch, yaw = 0.3, -0.5, 1.2
    expected = rot((0, 0, 1), yaw) @ rot((0, 1, 0), pitch) @ rot((1, 0, 0), roll)
    expected[:3, 3] = (1, 2, 3)
    np.testing.assert_allclose(pose_matrix([1, 2, 3], [roll, pitch, yaw]), expected, atol=1e-15)
    with pytest.raises(ValueError):
        pose_matrix([1, 2], [0, 0, 0])


# -- speed bounds ---------------------------------------------------------------------------------


def fd_point_speeds(model, q, qdot, dt=1e-6):
    ahead = model.collision_points_in_world(q + dt * qdot, np.eye(4))
    behind = model.collision_points_in_world(q - dt * qdot, np.eye(4))
    return np.linalg.norm(ahead - behind, axis=1) / (2 * dt)


@settings(max_examples=60, deadline=None)
@given(q=q_in_limits(), unit=st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 6).map(np.array))
def test_velocity_bound_holds(q, unit):
    qdot = unit * _GP4.velocity_limit_rad_s
    bound = _GP4.point_velocity_bound_mps(q, qdot)
    assert fd_point_speeds(_GP4, q, qdot).max() <= bound * (1 + 1e-6) + 1e-9
    assert bound <= _GP4.max_point_speed_mps() * (1 + 1e-12)


def test_velocity_bound_single_joint_is_tight(gp4):
    """One joint moving: the bound is the fastest point's speed plus the sampling allowance."""
    q = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    for j in range(6):
        qdot = np.zeros(6)
        qdot[j] = 2.0
        bound = gp4.point_velocity_bound_mps(q, qdot)
        fastest = fd_point_speeds(gp4, q, qdot).max()
        assert fastest <= bound <= fastest + 2.0 * gp4.sampling_error_m + 1e-6
    assert gp4.point_velocity_bound_mps(q, np.zeros(6)) == 0.0


def test_max_point_speed_covers_worst_case(gp4):
    # GP4 at full speed moves its tool tip at several m/s; the bound must at least cover the
    # fastest point found over random stretched-out configurations.
    rng = np.random.default_rng(3)
    worst_seen = 0.0
    for _ in range(200):
        q = rng.uniform(gp4.lower_rad, gp4.upper_rad)
        qdot = gp4.velocity_limit_rad_s * rng.choice([-1.0, 1.0], size=6)
        worst_seen = max(worst_seen, fd_point_speeds(gp4, q, qdot).max())
    assert worst_seen <= gp4.max_point_speed_mps()
    assert gp4.max_point_speed_mps() < 3 * worst_seen  # an honest bound, not a huge one


# -- any URDF -------------------------------------------------------------------------------------

_OTHER_URDF = """<?xml version="1.0"?>
<robot name="gantry">
  <link name="base">
    <collision><origin xyz="0 0 0.05"/><geometry><box size="0.4 0.3 0.1"/></geometry></collision>
  </link>
  <link name="carriage">
    <collision><geometry><sphere radius="0.05"/></geometry></collision>
  </link>
  <link name="arm">
    <collision><origin xyz="0.2 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.03" length="0.4"/></geometry></collision>
  </link>
  <link name="tip"/>
  <joint name="slide" type="prismatic">
    <parent link="base"/><child link="carriage"/>
    <origin xyz="0 0 0.2"/><axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="0.5" effort="10" velocity="1.5"/>
  </joint>
  <joint name="spin" type="continuous">
    <parent link="carriage"/><child link="arm"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit effort="10" velocity="3.0"/>
  </joint>
  <joint name="tip_joint" type="fixed">
    <parent link="arm"/><child link="tip"/><origin xyz="0.4 0 0"/>
  </joint>
</robot>
"""


@pytest.fixture(scope="module")
def gantry(tmp_path_factory) -> RobotModel:
    path = tmp_path_factory.mktemp("urdf") / "gantry.urdf"
    path.write_text(_OTHER_URDF)
    return RobotModel.from_urdf(path)


def test_other_urdf_with_box_prismatic_and_continuous(gantry):
    assert gantry.name == "gantry"
    assert gantry.joint_names == ("slide", "spin")
    np.testing.assert_array_equal(gantry.lower_rad, [-0.5, -np.inf])
    q = np.array([0.3, math.pi / 2])
    np.testing.assert_allclose(gantry.frame_in_base(q, "tip")[:3, 3], [0.3, 0.4, 0.3], atol=1e-12)
    assert gantry.sampling_error_m <= 0.003
    points = gantry.collision_points_in_world(q, np.eye(4))
    per_primitive = gantry.distances_to_primitives(points, q, np.eye(4))
    np.testing.assert_allclose(per_primitive[gantry.point_primitive_index, np.arange(len(points))], 0.0, atol=1e-12)
    # box: 0.1 beyond the +x face and 0.1 above the top -> corner-edge distance
    np.testing.assert_allclose(
        gantry.distances_to_primitives(np.array([[0.3, 0.0, 0.2]]), q, np.eye(4))[0], [math.hypot(0.1, 0.1)]
    )
    # a continuous joint accepts any angle
    np.testing.assert_array_equal(gantry.check_joints(["spin", "slide"], [100.0, 0.1]), [0.1, 100.0])


@settings(max_examples=40, deadline=None)
@given(
    slide=st.floats(-0.5, 0.5, allow_nan=False),
    spin=st.floats(-10, 10, allow_nan=False),
    unit=st.tuples(st.floats(-1, 1, allow_nan=False), st.floats(-1, 1, allow_nan=False)).map(np.array),
)
def test_other_urdf_velocity_bound(gantry, slide, spin, unit):
    q = np.array([slide, spin])
    qdot = unit * gantry.velocity_limit_rad_s
    bound = gantry.point_velocity_bound_mps(q, qdot)
    assert fd_point_speeds(gantry, q, qdot).max() <= bound * (1 + 1e-6) + 1e-9
    assert bound <= gantry.max_point_speed_mps() * (1 + 1e-12)


def test_mesh_collision_is_refused(tmp_path):
    path = tmp_path / "mesh.urdf"
    path.write_text(
        '<robot name="m"><link name="a"><collision><geometry><mesh filename="a.stl"/></geometry>'
        "</collision></link></robot>"
    )
    with pytest.raises(ValueError, match="unsupported collision geometry <mesh>"):
        RobotModel.from_urdf(path)


def test_a_one_joint_robot_has_a_velocity_bound(tmp_path):
    """Pinocchio returns a one-DoF model's Jacobian as a flat array; the bound still holds and
    is tight: a vertical rod 0.25 m off a vertical axis, radius 0.05, turning at 2 rad/s."""
    path = tmp_path / "one.urdf"
    path.write_text(
        '<robot name="one"><link name="base"/>'
        '<link name="arm"><collision><origin xyz="0.25 0 0"/><geometry><cylinder radius="0.05" length="0.5"/></geometry></collision></link>'
        '<joint name="j1" type="revolute"><parent link="base"/><child link="arm"/><origin xyz="0 0 0.3"/><axis xyz="0 0 1"/>'
        '<limit lower="-3" upper="3" velocity="2" effort="10"/></joint></robot>'
    )
    m = RobotModel.from_urdf(path)
    bound = m.point_velocity_bound_mps(np.zeros(1), np.array([2.0]))
    assert 2.0 * 0.30 <= bound <= 2.0 * (0.30 + m.sampling_error_m) + 1e-9
