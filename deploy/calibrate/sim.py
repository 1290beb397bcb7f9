"""The calibration rig in simulation: the simulated PLC's camera and a robot with a tag on its flange.

The simulated sensor can sit somewhere other than where the cell file says
(``world_from_sensor``): the file's pose is then the hand-typed nominal the procedure plans
its views with, and the rig's the ground truth it must find. Likewise the tag's true mounting
``flange_from_tag`` may differ from the nominal one. The robot is put at each pose, not moved
there (a real robot needs a collision-free path between them; see docs/calibration.md); the
cell's other robots stand at their home poses. Each capture is ``SimDevice.flood_image``:
ambient light, the tag drawn exactly, defocus blur, shot and read noise, 8-bit output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from common.config import Cell, SensorConfig
from common.messages import WorldState
from common.sensor import SensorModel
from deploy.calibrate.cellfile import rpy_deg_from_matrix
from deploy.calibrate.core import Calibration, Camera, TagSpec, calibrate_images, pose_error, to_gray8
from deploy.calibrate.poses import Obstacle, ViewPlan, plan_poses
from services.plc_driver.devices.sim import SimDevice
from services.plc_driver.devices.simtag import FlangeTag

DEFAULT_TAG = TagSpec(tag_id=0, size_m=0.20)  # ~25 px across from the testbed's mounts, ~4 m away
DEFAULT_TAG_OFFSET_M = 0.045  # the plate's face beyond tool0: clear of the GP4's 40 mm tool stub
# White border around the tag, in code cells: with one cell, the blur carries the dark scene
# beyond the plate into the margin and the edge fit reads the square 0.05-0.1 px small
# (2-3 mm of depth error at 4 m); with two, under 0.015 px (docs/calibration.md).
DEFAULT_MARGIN_CELLS = 2.0


def home_positions(cell: Cell) -> dict[str, np.ndarray]:
    """Joint vector (rad) of each robot at its home pose (``home_deg``, else zeros)."""
    out = {}
    for r in cell.robots:
        n = len(cell.robot_models[r.id].joint_names)
        out[r.id] = np.radians(np.asarray(r.home_deg, dtype=np.float64)) if r.home_deg is not None else np.zeros(n)
    return out


def cell_with_sensor_pose(cell: Cell, sensor_id: str, world_from_sensor: np.ndarray) -> Cell:
    """A copy of the cell with one sensor's pose replaced (the file is not touched)."""
    xyz = tuple(float(v) for v in world_from_sensor[:3, 3])
    sensors: list[SensorConfig] = [
        s.model_copy(update=dict(xyz_m=xyz, rpy_deg=rpy_deg_from_matrix(world_from_sensor[:3, :3]))) if s.id == sensor_id else s
        for s in cell.sensors
    ]
    return Cell(cell.path, cell.doc.model_copy(update=dict(sensors=sensors)))


def perturbed(pose: np.ndarray, rng: np.random.Generator, trans_m: float, rot_deg: float) -> np.ndarray:
    """The pose moved by ``trans_m`` in a random direction and turned ``rot_deg`` about a random axis."""
    def unit() -> np.ndarray:
        v = rng.standard_normal(3)
        return v / np.linalg.norm(v)

    out = pose.copy()
    out[:3, 3] += trans_m * unit()
    out[:3, :3] = Rotation.from_rotvec(math.radians(rot_deg) * unit()).as_matrix() @ pose[:3, :3]
    return out


class SimRig:
    """The simulated camera of one sensor and the robot carrying the tag."""

    def __init__(self, cell: Cell, sensor_id: str, robot_id: str, tag: TagSpec, flange_from_tag: np.ndarray, *,
                 world_from_sensor: np.ndarray | None = None, seed: int = 0, decimate: int = 1, margin_cells: float = DEFAULT_MARGIN_CELLS):
        truth = cell if world_from_sensor is None else cell_with_sensor_pose(cell, sensor_id, world_from_sensor)
        self.cell = truth
        self.robot_id = robot_id
        self.device = SimDevice(SensorModel.from_config(truth.sensor(sensor_id)), truth, seed=seed, decimate=decimate)
        self.camera = Camera.from_intrinsics(self.device.config.intrinsics)
        self.world_from_sensor = self.device.model.world_from_sensor
        self.tag = FlangeTag(robot_id, tag.tag_id, tag.size_m, np.asarray(flange_from_tag, dtype=np.float64), margin_cells=margin_cells)
        self._home = home_positions(truth)
        self._seq = 0

    def capture(self, q: np.ndarray) -> np.ndarray:
        """Put the robot at q (n,) rad and return the camera's 8-bit image (H, W)."""
        self._seq += 1
        positions = dict(self._home)
        positions[self.robot_id] = np.asarray(q, dtype=np.float64)
        stamp = self._seq * 1_000_000_000
        world = WorldState(seq=self._seq, stamp_ns=stamp, sim_time_ns=stamp, robots=list(positions),
                           positions=list(positions.values()), shapes=[])
        return to_gray8(self.device.flood_image(world, [self.tag]))


@dataclass(frozen=True, eq=False)
class SimCalibration:
    """One simulated calibration: the poses planned, the images the tag was found in, the
    solution, the estimated and true world_from_sensor and the error between them."""

    robot_id: str
    poses_q: np.ndarray
    used: list[int]
    calibration: Calibration
    world_from_sensor: np.ndarray
    truth_world_from_sensor: np.ndarray
    trans_err_m: float
    rot_err_deg: float


def simulate_calibration(cell: Cell, sensor_id: str, n_poses: int, *, robot_id: str | None = None, seed: int = 0,
                         tag: TagSpec = DEFAULT_TAG, tag_offset_m: float = DEFAULT_TAG_OFFSET_M,
                         sensor_error: tuple[float, float] = (0.0, 0.0), mount_error: tuple[float, float] = (0.0, 0.0),
                         decimate: int = 1, candidates: int = 6000, min_poses: int = 6) -> SimCalibration:
    """Calibrate a sensor of the cell against one of its robots (default: the first it guards),
    all in simulation. The simulated sensor sits ``sensor_error`` = (m, deg) away from the
    file's pose, the tag ``mount_error`` away from its nominal mounting (``tag_offset_m`` out
    of the flange along its z), both in random directions drawn from ``seed``; the views are
    planned with the file's pose and the nominal mounting only."""
    sensor = cell.sensor(sensor_id)
    robot_id = robot_id or sensor.guards[0]
    robot = cell.robot(robot_id)
    rng = np.random.default_rng(seed)
    nominal = sensor.world_from_sensor
    truth = perturbed(nominal, rng, *sensor_error)
    flange_from_tag_nominal = np.eye(4)
    flange_from_tag_nominal[2, 3] = tag_offset_m
    flange_from_tag_true = perturbed(flange_from_tag_nominal, rng, *mount_error)
    rig = SimRig(cell, sensor_id, robot_id, tag, flange_from_tag_true, world_from_sensor=truth, seed=seed, decimate=decimate)
    model = cell.robot_models[robot_id]
    home = home_positions(cell)
    obstacles = [Obstacle(cell.robot_models[r.id], home[r.id], r.world_from_base) for r in cell.robots if r.id != robot_id]
    view = ViewPlan(nominal, rig.camera.K, rig.camera.width, rig.camera.height, flange_from_tag_nominal, rig.tag.plate_half_m)
    qs = plan_poses(model, robot.world_from_base, view, n_poses, obstacles=obstacles, static=cell.static, seed=seed,
                    candidates=candidates)
    images = [rig.capture(q) for q in qs]
    flanges = [model.frame_in_base(q, view.frame) for q in qs]
    cal, used = calibrate_images(images, flanges, rig.camera, tag, min_poses=min_poses)
    estimate = robot.world_from_base @ cal.base_from_camera
    trans_err, rot_err = pose_error(estimate, truth)
    return SimCalibration(robot_id, qs, used, cal, estimate, truth, trans_err, rot_err)
