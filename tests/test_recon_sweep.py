"""Reconstructor against the driver's simulated device (reduced resolution): a box on the
floor, registration of perturbed poses, interrupted sweeps, and the static map fed back to
the driver's intrusion detection."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import load_cell
from common.messages import Shape
from common.sensor import SensorModel
from services.curtain_planner.core import CurtainPlanner, GuardedRobot, JointSample, PlannerOptions, static_fallback_ranges
from common.safety import response_times
from services.plc_driver.detect import StaticMapIndex, find_hits
from services.plc_driver.devices.sim import SimDevice
from lab.bench.recon import sim_sweep, sweep_depths, world_state
from services.reconstructor.pipeline import Reconstructor
from services.reconstructor.register import perturb_pose, pose_error

CELL = load_cell("testbed")
DECIMATE = 4
Q0 = np.array([0.3, 0.4, -0.2, 0.0, 0.6, 0.0])


def _device(sensor_id: str, world) -> SimDevice:
    dev = SimDevice(SensorModel.from_config(CELL.sensor(sensor_id)), CELL, seed=3, decimate=DECIMATE)
    dev.set_world(world)
    return dev


def _box(center, size, yaw_deg=0.0, owner="box") -> Shape:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = center
    return Shape(owner=owner, kind="box", world_from_shape=pose, size_m=list(size), reflectance=0.5)


def _sweep(sensor_id: str, world, sweep_id: int = 1, start_ns: int = 1_000_000, offset_m: float = 0.0043):
    dev = _device(sensor_id, world)
    return dev, sim_sweep(dev, CELL.sensor(sensor_id).noise_floor, sweep_depths(CELL, sensor_id, None, offset_m), sweep_id=sweep_id, start_ns=start_ns)


def test_a_box_on_the_floor_is_reconstructed_within_the_curtain_thickness_of_its_faces():
    size = np.array([0.5, 0.4, 0.45])
    centre = np.array([1.55, 3.0, size[2] / 2])
    box = _box(centre, size, yaw_deg=20.0)
    dev, frames = _sweep("plc-blue", world_state(CELL, shapes=[box]))
    rec = Reconstructor(CELL, register=False)
    result = rec.process_sweep("plc-blue", 1, frames)
    pts = result.points_world
    pose = np.asarray(box.world_from_shape)
    local = (pts - pose[:3, 3]) @ pose[:3, :3]
    near = np.all(np.abs(local[:, :2]) < size[:2] / 2 + 0.15, axis=1) & (pts[:, 2] > 0.05)
    assert near.sum() > 100  # the box is in view and was seen
    q = np.abs(local[near]) - size / 2
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    dist = outside + np.minimum(q.max(axis=1), 0)  # signed distance to the box's faces
    depth = (pts[near] - dev.model.world_from_sensor[:3, 3]) @ dev.model.world_from_sensor[:3, 2]
    half_thickness = dev.model.thickness_m(depth) / 2
    assert np.all(np.abs(dist) <= half_thickness)
    # and much better than that in the bulk: the refinement resolves below the 1 cm step
    assert np.median(np.abs(dist)) < 0.005
    top = near & (np.abs(pts[:, 2] - size[2]) < 0.02)
    assert top.sum() > 0.5 * (size[0] * size[1]) / (0.01 * 0.01) * 0.1  # the top is covered


@pytest.mark.parametrize("seed", [11, 12])
def test_registration_recovers_a_known_perturbation(seed):
    world = world_state(CELL)
    rng = np.random.default_rng(seed)
    rec = Reconstructor(CELL)
    for s in CELL.sensors:
        _dev, frames = _sweep(s.id, world)
        truth = s.world_from_sensor
        rec.poses[s.id] = perturb_pose(truth, rng, translation_m=0.05, rotation_deg=3.0)
        assert pose_error(rec.poses[s.id], truth)[1] == pytest.approx(3.0)
        result = rec.process_sweep(s.id, 1, frames)
        reg = result.registration
        assert reg.accepted and reg.fitness > 0.9 and reg.rmse_m < 0.01
        te, re = pose_error(result.world_from_sensor, truth)
        assert te <= 0.01 and re <= 0.5, (s.id, te, re)
        assert reg.rotation_deg == pytest.approx(3.0, abs=0.5)
        assert rec.poses[s.id] is result.world_from_sensor  # used for the next sweep


def test_a_sweep_interrupted_by_a_driver_restart_is_discarded_never_merged():
    # The first, interrupted sweep sees a big crate; the complete one after the restart does not.
    crate = _box((1.5, 2.4, 0.4), (0.5, 0.5, 0.8), owner="crate")
    _d, with_crate = _sweep("plc-blue", world_state(CELL, shapes=[crate]), sweep_id=1000)
    _d, without = _sweep("plc-blue", world_state(CELL), sweep_id=5000, start_ns=10_000_000_000)
    rec = Reconstructor(CELL, register=False)
    results = []
    for f in with_crate[: len(with_crate) // 2] + without:
        r = rec.add_frame(f, f.capture_ns)
        if r is not None:
            results.append(r)
    assert [r.sweep_id for r in results] == [5000]
    assert sum(rec.counters()["plc-blue"]["discarded"].values()) == 1
    pts = results[0].points_world
    in_crate = np.all(np.abs(pts[:, :2] - [1.5, 2.4]) < 0.25, axis=1) & (pts[:, 2] > 0.3)
    assert len(pts) > 1000
    assert not in_crate.any()


def _planner(dev: SimDevice, margin_m: float | None = None) -> CurtainPlanner:
    cfg = CELL.sensor("plc-blue")
    robots = [
        GuardedRobot(r.id, CELL.robot_models[r.id], r.world_from_base, response_times(CELL, r.id, dev.model.frame_period_s))
        for r in CELL.robots if r.id in cfg.guards
    ]
    boxes = [(b.world_from_box, np.asarray(b.size_m)) for b in CELL.static.boxes]
    floor = static_fallback_ranges(dev.model, CELL.static.floor_z_m, boxes)
    return CurtainPlanner(dev.model, robots, PlannerOptions.from_cell(CELL, dev.model.frame_period_s, fixed_margin_m=margin_m), floor_ranges_m=floor)


def _q(t_s: float, phase: float) -> np.ndarray:
    """A slow pick-and-place-like motion around Q0."""
    return Q0 + np.array([0.5 * math.sin(0.7 * t_s + phase), 0.15 * math.sin(1.1 * t_s + phase), 0.15 * math.cos(0.9 * t_s), 0.0, 0.2 * math.sin(t_s), 0.0])


def test_static_map_fed_back_silences_the_empty_cell_but_not_a_person():
    sensor = "plc-blue"
    cfg = CELL.sensor(sensor)
    robots = [r.id for r in CELL.robots]
    rec = Reconstructor(CELL, learn_sweeps=1, min_sweeps=1)
    # Learn the static map from one sweep with the robots working (their joints on the bus).
    period_ns = int(1e9 / cfg.fps)
    # The sweep must reach every depth the safety curtain can put its foot at: the planner's
    # floor fallback lies up to ~6.5 m deep from the mount, beyond the testbed's configured
    # sweep_max_m (4.9 m), and the 0.3 m-margin hulls come nearer than its sweep_min_m (2.9 m),
    # so this sweep runs from 2.5 m to 6.7 m.
    depths = np.arange(2.5, 6.7, cfg.sweep_step_m) + 0.0043
    dev = _device(sensor, world_state(CELL))
    frames = []
    for k, z in enumerate(depths):
        t_ns = 1_000_000_000 + k * period_ns
        qs = {r: _q(t_ns / 1e9, i) for i, r in enumerate(robots)}
        for r, q in qs.items():
            rec.add_joints(r, t_ns, q)
        dev.set_world(world_state(CELL, q=qs, stamp_ns=t_ns))
        frames += sim_sweep(dev, cfg.noise_floor, depths[k : k + 1], sweep_id=9, start_ns=t_ns)
    for i, f in enumerate(frames):  # one sweep, frames renumbered as the driver numbers them
        f = f.model_copy(update=dict(sweep_index=i, sweep_size=len(frames)))
        rec.add_frame(f, f.capture_ns)
    msg = rec.static_map_message(1, 0)
    assert len(msg.occupied_world) > 1000
    index = StaticMapIndex(msg.occupied_world, msg.voxel_m)
    no_config_mask = np.full((dev.rows, dev.cols), np.inf, dtype=np.float32)  # no hand-made masks
    # The paper's fixed 0.30 m margin leaves the columns beyond the robots' hulls on the
    # planner's floor fallback: the curtain's foot lies on the floor in those columns (with the
    # testbed's computed ~0.6 m margin the hulls fill nearly the whole laser fan).
    planner = _planner(dev, margin_m=0.3)
    names = tuple(CELL.robot_models[robots[0]].joint_names)

    def frame_hits(t_ns: int, shapes: list, use_map: bool = True) -> int:
        qs = {r: _q(t_ns / 1e9, i) for i, r in enumerate(robots)}
        dev.set_world(world_state(CELL, q=qs, shapes=shapes, stamp_ns=t_ns))
        joints = {r: JointSample(names, qs[r], np.zeros(6), t_ns) for r in cfg.guards}
        plan = planner.plan(joints, t_ns, target_capture_ns=t_ns)
        assert not plan.flagged
        df = dev.image(plan.ranges_m, t_ns)
        hits = find_hits(
            df.intensity, df.imaged_ranges_m, dev.model, no_config_mask, noise_floor=cfg.noise_floor,
            tolerance_m=0.0, ignore_columns=dev.reference_columns, static_map=index if use_map else None,
        )
        return len(hits.rows)

    t0 = 100_000_000_000
    # Without the map the curtain's foot on the floor and tables lights up: the test can fail.
    assert frame_hits(t0, [], use_map=False) > 0
    empty = [frame_hits(t0 + k * period_ns, []) for k in range(1000)]
    assert sum(empty) == 0, f"{sum(1 for h in empty if h)} of 1000 frames had hits"
    # A person walks up to workstation A and reaches in towards gp4-a1: detected for more
    # than the debounce, through the same static map.
    person_hits = []
    for k in range(60):
        t_ns = t0 + (1000 + k) * period_ns
        x = 1.0 + 0.9 * k / 60  # 1.0 -> 1.9 m at ~0.9 m/s
        body = np.eye(4)
        body[:3, 3] = (x, 2.95, 0.9)
        arm = np.eye(4)
        arm[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # along world x
        arm[:3, 3] = (x + 0.45, 2.8, 1.25)
        person = [
            Shape(owner="person", kind="capsule", world_from_shape=body, size_m=[0.2, 1.4, 0.0], reflectance=0.4),
            Shape(owner="person", kind="capsule", world_from_shape=arm, size_m=[0.05, 0.5, 0.0], reflectance=0.4),
        ]
        person_hits.append(frame_hits(t_ns, person))
    lit = np.array(person_hits) > 0
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], lit.astype(int), [0]]))))[::2]
    assert runs.size and runs.max() > CELL.debounce_frames("gp4-a1")


def _straight_down_cell():
    """The testbed with its PLCs straight above the workstations looking down (its first mount):
    a view of horizontal planes only, where x, y and yaw must come from the table edges."""
    from common.config import Cell

    sensors = [
        s.model_copy(update=dict(xyz_m=(x, 2.95, 3.35), rpy_deg=(180.0, 0.0, 0.0), sweep_min_m=2.0, sweep_max_m=3.5))
        for s, x in zip(CELL.doc.sensors, (2.9, 6.2))
    ]
    return Cell(CELL.path, CELL.doc.model_copy(update=dict(sensors=sensors)))


def test_a_straight_down_mount_is_registered_on_the_table_edges():
    from services.reconstructor.register import auto_method

    cell = _straight_down_cell()
    rng = np.random.default_rng(21)
    rec = Reconstructor(cell)
    for s in cell.sensors:
        assert auto_method(s.world_from_sensor) == "constrained"
        dev = SimDevice(SensorModel.from_config(s), cell, seed=3, decimate=DECIMATE)
        dev.set_world(world_state(cell))
        frames = sim_sweep(dev, s.noise_floor, sweep_depths(cell, s.id, None, 0.0043))
        rec.poses[s.id] = perturb_pose(s.world_from_sensor, rng, translation_m=0.05, rotation_deg=3.0)
        result = rec.process_sweep(s.id, 1, frames)
        assert result.registration.accepted
        te, re = pose_error(result.world_from_sensor, s.world_from_sensor)
        assert te <= 0.01 and re <= 0.5, (s.id, te, re)


def test_random_curtain_returns_accumulate_into_the_map_between_sweeps():
    from services.plc_driver.scheduler import random_ranges
    from lab.bench.recon import sparse_frame

    cfg = CELL.sensor("plc-blue")
    dev = _device("plc-blue", world_state(CELL))
    rec = Reconstructor(CELL, register=False)
    rng = np.random.default_rng(4)
    sizes = []
    for k in range(40):
        df = dev.image(random_ranges(dev.model, rng, cfg.sweep_min_m, cfg.sweep_max_m), 1_000_000 + k * 16_666_667)
        frame = sparse_frame(dev.model, df.intensity, df.imaged_ranges_m, noise_floor=cfg.noise_floor, capture_ns=df.capture_ns, sweep_id=-1, sweep_index=-1, sweep_size=0, kind="random")
        assert rec.add_frame(frame, frame.capture_ns) is None
        sizes.append(len(rec.random))
    assert sizes[-1] > sizes[0] > 0  # the map grows frame by frame, no sweep needed
    pts, _ = rec.map_points()
    assert len(pts) > 0
    # each return lies on its curtain, within the slab of the surface that returned it
    depth = (pts - dev.model.world_from_sensor[:3, 3]) @ dev.model.world_from_sensor[:3, 2]
    floor_like = pts[:, 2] < 0.2
    for b in CELL.static.boxes:  # away from the tables' sides
        floor_like &= ~np.all(np.abs(pts[:, :2] - b.center_xyz_m[:2]) < np.array(b.size_m[:2]) / 2 + 0.3, axis=1)
    assert floor_like.any()
    assert np.all(np.abs(pts[floor_like, 2]) <= dev.model.thickness_m(depth[floor_like]) / 2 + rec.random.voxel_m)
