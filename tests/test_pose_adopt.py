"""A sensor's refined pose: the bound (common.pose), what the driver and the planner do with an
estimate, who may publish it, and the pairwise registration and its combination with the model
(services/reconstructor/pairwise.py). The closed loop is tests/test_pose_bump.py."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.config import load_cell
from common.messages import SensorPoseEstimate, decode, encode
from common.pose import PoseBound, pose_delta
from common.sensor import SensorModel
from deploy.acl import ROLE_PUTS, CellIds
from deploy.calibrate.sim import cell_with_sensor_pose
from services.curtain_planner.core import CurtainPlanner, JointSample
from services.plc_driver.core import DriverCore
from services.plc_driver.devices.sim import SimDevice
from services.reconstructor.pairwise import ModelConstraint, PairRegistration, combine, from_vec, register_pair, to_vec

CELL = load_cell("testbed")
SENSOR = "plc-blue"
CAL = CELL.sensor(SENSOR).world_from_sensor


def moved(pose: np.ndarray, dx_m=(0.0, 0.0, 0.0), rot_deg: float = 0.0, axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    """The pose moved by dx in world and turned about an axis through its origin."""
    out = pose.copy()
    out[:3, :3] = Rotation.from_rotvec(math.radians(rot_deg) * np.asarray(axis, float)).as_matrix() @ pose[:3, :3]
    out[:3, 3] += dx_m
    return out


def estimate(pose: np.ndarray, *, stamp_ns: int = 1, sensor: str = SENSOR, calibrated: np.ndarray = CAL, stated=None) -> SensorPoseEstimate:
    t, r = pose_delta(pose, calibrated) if stated is None else stated
    return SensorPoseEstimate(stamp_ns=stamp_ns, seq=stamp_ns, sensor=sensor, sweep_id=7, world_from_sensor=pose, calibrated_world_from_sensor=calibrated,
                              translation_m=t, rotation_deg=r, fitness=0.97, rmse_m=0.004, constraints=["model"], constraint_fitness=[0.97])


# --------------------------------------------------------------------------- the bound


def test_within_the_bound_is_adopted_beyond_is_a_fault_that_latches():
    bound = PoseBound.from_cell(CELL, SENSOR)
    assert (bound.max_m, bound.max_deg) == (0.02, 0.5)  # the cell's defaults
    v = bound.judge(estimate(moved(CAL, (0.012, -0.01, 0.0), 0.3), stamp_ns=1))
    assert v.kind == "adopt" and v.translation_m == pytest.approx(math.hypot(0.012, 0.01)) and v.rotation_deg == pytest.approx(0.3)
    assert bound.judge(estimate(moved(CAL, rot_deg=0.6, axis=(1, 0, 0)), stamp_ns=2)).kind == "fault"  # turned too far
    v = bound.judge(estimate(CAL, stamp_ns=3))  # back at the cell pose: still latched
    assert v.kind == "latched" and "0.60 deg" in v.reason
    fresh = PoseBound.from_cell(CELL, SENSOR)
    v = fresh.judge(estimate(moved(CAL, (0.03, -0.04, 0.0)), stamp_ns=1))
    assert v.kind == "fault" and "50.0 mm" in v.reason and "exceeds the bound 20 mm / 0.5 deg" in v.reason


def test_the_bound_is_measured_from_the_cell_pose_so_small_steps_cannot_walk_out():
    bound = PoseBound.from_cell(CELL, SENSOR)
    verdicts = [bound.judge(estimate(moved(CAL, (0.0045 * k, 0.0, 0.0)), stamp_ns=k)).kind for k in range(1, 7)]
    assert verdicts == ["adopt"] * 4 + ["fault", "latched"]


@pytest.mark.parametrize("bad, why", [
    (dict(sensor="plc-red"), "for sensor"),
    (dict(pose=np.diag([1.0, 1.0, 2.0, 1.0])), "not orthonormal"),
    (dict(pose=np.vstack([CAL[:3], [0.0, 0.0, 0.1, 1.0]])), "last row"),
    (dict(calibrated=moved(CAL, (0.1, 0.0, 0.0))), "another calibrated pose"),
    (dict(stated=(0.001, 0.0)), "its poses give"),
])
def test_a_malformed_estimate_is_invalid_and_changes_nothing(bad, why):
    bound = PoseBound.from_cell(CELL, SENSOR)
    pose = bad.pop("pose", moved(CAL, (0.01, 0.0, 0.0)))
    v = bound.judge(estimate(pose, **bad))
    assert v.kind == "invalid" and why in v.reason
    assert bound.fault is None and bound.last_stamp_ns == -1


def test_an_estimate_not_newer_than_the_last_is_invalid():
    bound = PoseBound.from_cell(CELL, SENSOR)
    assert bound.judge(estimate(moved(CAL, (0.01, 0.0, 0.0)), stamp_ns=5)).kind == "adopt"
    assert bound.judge(estimate(moved(CAL, (0.05, 0.0, 0.0)), stamp_ns=5)).kind == "invalid"  # a replay: no fault from it
    assert bound.fault is None


def test_the_bound_is_configurable_per_cell():
    from common.config import Cell, CellFile

    doc = CELL.doc.model_dump()
    doc["safety"].update(pose_adopt_max_m=0.06, pose_adopt_max_deg=1.0)
    cell = Cell(CELL.path, CellFile.model_validate(doc))
    assert PoseBound.from_cell(cell, SENSOR).judge(estimate(moved(CAL, (0.03, -0.04, 0.0)))).kind == "adopt"
    doc["safety"].update(pose_adopt_max_m=-0.01)
    with pytest.raises(Exception, match="pose_adopt_max_m"):
        CellFile.model_validate(doc)


# --------------------------------------------------------------------------- the driver


@pytest.fixture
def core():
    device = SimDevice(SensorModel.from_config(CELL.sensor(SENSOR)), CELL, seed=0, decimate=8)
    return DriverCore(CELL, SENSOR, device, seed=0)


def test_the_driver_adopts_a_pose_within_the_bound_for_its_hits_and_static_scene(core):
    before = core.static_depth.copy()
    pose = moved(CAL, (0.01, 0.008, -0.005), 0.2, axis=(0, 1, 0))
    assert core.on_pose_estimate(decode(encode(estimate(pose))))
    np.testing.assert_allclose(core.model.world_from_sensor, pose)
    pts = np.array([[0.1, -0.2, 3.0]])
    np.testing.assert_allclose(core.model.to_world(pts), pts @ pose[:3, :3].T + pose[:3, 3])
    assert not np.array_equal(core.static_depth, before)  # the configured scene cast from the refined pose
    assert core.model.width == core.device.model.width  # the device's resolution, only the pose differs
    h = core.health_message(10)
    t, r = pose_delta(pose, CAL)
    assert h.pose_offset_m == pytest.approx(t, abs=1e-4) and h.pose_offset_deg == pytest.approx(r, abs=1e-3)
    assert h.fault == "reference check pending"  # no pose fault (the reference check has not run here)


def test_the_driver_faults_beyond_the_bound_and_keeps_its_pose(core, caplog):
    model = core.model
    with caplog.at_level(logging.ERROR, logger="plcsafe.plc_driver"):
        assert not core.on_pose_estimate(estimate(moved(CAL, (0.03, -0.04, 0.0))))
    assert core.model is model
    assert "exceeds the bound" in caplog.text
    core.health.learned = True  # as after the first reference checks: only the pose is wrong
    assert not core.health.healthy
    h = core.health_message(10)
    assert "pose refinement 50.0 mm" in h.fault and h.pose_offset_m == 0.0
    assert not core.on_pose_estimate(estimate(moved(CAL, (0.001, 0.0, 0.0)), stamp_ns=2))  # latched
    assert not core.health.healthy and core.model is model


def test_the_driver_counts_logs_and_drops_a_malformed_estimate(core, caplog):
    model = core.model
    with caplog.at_level(logging.WARNING, logger="plcsafe.plc_driver"):
        assert not core.on_pose_estimate(estimate(moved(CAL, (0.01, 0.0, 0.0)), sensor="plc-red"))
        assert not core.on_pose_estimate(estimate(moved(CAL, (0.01, 0.0, 0.0)), stated=(0.5, 0.0)))
    assert core.poses_rejected == 2 and core.model is model and core.health.pose_fault is None
    assert caplog.text.count("dropped") == 2


# --------------------------------------------------------------------------- the planner


def test_the_planner_adopting_a_pose_plans_as_if_the_cell_file_said_it():
    pose = moved(CAL, (0.015, -0.01, 0.004), 0.4, axis=(1, 1, 0))
    from services.curtain_planner.core import cell_floor_ranges

    adopted = CurtainPlanner.from_cell(CELL, SENSOR)
    adopted.adopt_pose(pose, cell_floor_ranges(CELL, adopted.sensor.with_pose(pose)))
    reference = CurtainPlanner.from_cell(cell_with_sensor_pose(CELL, SENSOR, pose), SENSOR)
    original = CurtainPlanner.from_cell(CELL, SENSOR)
    t = 10**18
    joints = {}
    for rid in adopted.robot_ids:
        m = CELL.robot_models[rid]
        joints[rid] = JointSample(m.joint_names, np.array([0.3, 0.4, -0.2, 0.0, 0.6, 0.0]), np.zeros(6), t)
    a, b, c = (p.plan(joints, t, target_capture_ns=t).ranges_m for p in (adopted, reference, original))
    np.testing.assert_allclose(a, b, atol=1e-6, equal_nan=True)
    assert not np.allclose(a, c, equal_nan=True)


# --------------------------------------------------------------------------- who may say it


def test_only_the_reconstructor_may_put_a_sensor_pose():
    ids = CellIds("p", ("gp4-a1",), ("plc-blue", "plc-red"))
    k = ids.keys
    for role, name in (("reconstructor", "main"), ("driver", "plc-blue"), ("planner", "plc-blue"), ("sim", "main"), ("arbiter", "main"), ("operator", "o")):
        puts = ROLE_PUTS[role](k, ids, name)
        assert (k.pose("plc-blue") in puts) == (role == "reconstructor"), role


# --------------------------------------------------------------------------- pairwise registration


def scene(rng: np.random.Generator, n: int = 20000) -> np.ndarray:
    """Points on a floor patch, a table top with two of its sides and two walls (all shared by
    two views)."""
    floor = np.c_[rng.uniform(0, 3, n), rng.uniform(0, 2, n), np.zeros(n)]
    top = np.c_[rng.uniform(1.0, 2.0, n // 4), rng.uniform(0.5, 1.5, n // 4), np.full(n // 4, 0.7)]
    side_x = np.c_[np.full(n // 2, 1.0), rng.uniform(0.5, 1.5, n // 2), rng.uniform(0, 0.7, n // 2)]
    side_y = np.c_[rng.uniform(1.0, 2.0, n // 2), np.full(n // 2, 0.5), rng.uniform(0, 0.7, n // 2)]
    wall_x = np.c_[np.full(n // 2, 3.0), rng.uniform(0, 2, n // 2), rng.uniform(0, 1.0, n // 2)]
    wall_y = np.c_[rng.uniform(0, 3, n // 2), np.full(n // 2, 2.0), rng.uniform(0, 1.0, n // 2)]
    return np.concatenate([floor, top, side_x, side_y, wall_x, wall_y]) + [2.0, 1.0, 0.0]


def test_a_pair_recovers_a_known_relative_correction_from_identity():
    rng = np.random.default_rng(1)
    truth = from_vec(np.array([0.004, -0.006, 0.01, 0.03, -0.02, 0.015]))
    target = scene(rng) + rng.normal(0, 0.002, (1, 3))
    source = (scene(rng) - truth[:3, 3]) @ truth[:3, :3]  # truth moves the source onto the target
    pair = register_pair("a", "b", source, target)
    assert pair.accepted and pair.pinned == 6 and pair.fitness > 0.9
    err = to_vec(pair.correction @ np.linalg.inv(truth))
    assert np.abs(err[:3]).max() < math.radians(0.1) and np.linalg.norm(pair.correction[:3, 3] - truth[:3, 3]) < 0.01


def test_a_floor_only_overlap_pins_three_directions_and_leaves_the_others_at_the_start():
    rng = np.random.default_rng(2)
    floor = lambda: np.c_[rng.uniform(0, 3, 20000), rng.uniform(0, 2, 20000), np.zeros(20000)]  # noqa: E731
    init = from_vec(np.array([0.0, 0.0, 0.002, 0.05, 0.04, 0.0]))  # a slide along the floor: nothing contradicts it
    src = floor()
    src[:, 2] += 0.01  # 1 cm high: the pair must bring it down
    pair = register_pair("a", "b", src, floor(), init=init)
    assert pair.accepted and pair.pinned == 3
    assert abs(pair.correction[2, 3] - init[2, 3] + 0.01) < 0.002  # height fixed ...
    np.testing.assert_allclose(pair.correction[:2, 3], init[:2, 3], atol=0.02)  # ... the slide kept (x, y unpinned)
    eig = np.linalg.eigvalsh(pair.information)
    assert (eig > 1e-6 * eig.max()).sum() == 3


def test_clouds_that_do_not_overlap_give_no_constraint():
    rng = np.random.default_rng(3)
    a = scene(rng)
    pair = register_pair("a", "b", a, a + [10.0, 0.0, 0.0])
    assert not pair.accepted and "overlap" in pair.reason and not pair.information.any()


def _pair(source, target, correction, information) -> PairRegistration:
    return PairRegistration(source, target, correction, 0.9, 0.003, 0.3, 1000, information, True, "", 6, np.array([3.0, 2.0, 0.0]))


def test_combine_weighs_constraints_by_their_information_and_leaves_out_a_disagreeing_pair():
    x_a = from_vec(np.array([0.001, 0.002, -0.003, 0.02, -0.01, 0.005]))
    x_b = from_vec(np.array([-0.002, 0.001, 0.002, -0.01, 0.03, 0.0]))
    eye6 = np.eye(6) * 1e6
    # a alone has a model registration; the pair gives b through a (b ≈ a · C_ba)
    c_ba = np.linalg.inv(x_a) @ x_b
    x, left_out = combine(["a", "b"], {"a": ModelConstraint(x_a, eye6, 0.9)}, [_pair("b", "a", c_ba, eye6)])
    assert not left_out
    np.testing.assert_allclose(x["a"], x_a, atol=1e-9)
    np.testing.assert_allclose(x["b"], x_b, atol=1e-9)
    # both have one, and they agree with the pair: unchanged
    model = {"a": ModelConstraint(x_a, eye6, 0.9), "b": ModelConstraint(x_b, eye6, 0.9)}
    x, left_out = combine(["a", "b"], model, [_pair("b", "a", c_ba, eye6)])
    np.testing.assert_allclose(x["b"], x_b, atol=1e-9)
    # a pair 3 cm off the two model registrations is left out, with why
    x, left_out = combine(["a", "b"], model, [_pair("b", "a", from_vec(np.array([0, 0, 0, 0.03, 0, 0])) @ c_ba, eye6)])
    assert "disagrees with the model registrations by 30.0 mm" in left_out[("b", "a")]
    np.testing.assert_allclose(x["b"], x_b, atol=1e-9)
    # a sensor no constraint reaches gets no estimate
    assert set(combine(["a", "b", "c"], model, [])[0]) == {"a", "b"}


def test_bench_recon_reports_each_pairs_error_against_the_true_relative_pose():
    import argparse

    from lab.bench.recon import run

    args = argparse.Namespace(cell="testbed-4plc", frames=200, offset_m=0.0043, decimate=2, seed=1, repeats=1, perturb_m=0.05, perturb_deg=3.0,
                              max_range_m=4.0, dense_fraction=0.0, refine="centroid", out=None, no_pairwise=False)
    out = run(args)
    assert len(out["pairs"]) == 6  # every pair of the four sensors, registered or not (and why)
    used = {k: p for k, p in out["pairs"].items() if p["accepted"]}
    assert {"plc-blue~plc-blue-far", "plc-red~plc-red-far"} <= set(used), {k: p["reason"] for k, p in out["pairs"].items()}
    for p in used.values():
        assert p["trans_err_mm"] < 20 and p["rot_err_deg"] < 0.3, p  # from 5 cm / 3 deg per sensor: the calibrated poses' error
        assert p["calibrated"]["trans_err_mm"] > 50
    assert out["pairs"]["plc-blue~plc-red"]["reason"].startswith("overlap")  # the two workstations' sensors barely overlap
    assert out["pair_trans_err_mm"] == max(p["trans_err_mm"] for p in used.values())
    assert out["trans_err_m"] < 0.01
