"""A sensor's refined pose against the cell file's, and the bound within which a service adopts it.

The reconstructor publishes a :class:`common.messages.SensorPoseEstimate` per sensor (its
registration to the static model and to the sensors overlapping it). A driver or a planner
holds the cell file's pose as the calibrated one and judges each estimate with
:class:`PoseBound`:

- ``invalid``: not for this sensor, not a rigid transform, relative to another calibrated pose
  than this cell file's (a reconstructor running another cell file), its stated refinement not
  the one its poses give, or older than the estimate in use: counted, logged and dropped by the
  caller; the pose in use stays;
- ``fault``: a refinement moving the sensor more than ``safety.pose_adopt_max_m`` or turning it
  more than ``safety.pose_adopt_max_deg`` from the cell file's pose. A sensor that moved that far
  was bumped or its calibration is wrong: its curtain and its hits are no longer where the
  cell file says, and adopting the change silently would move the protection without anyone
  looking. The driver latches a health fault, the arbiter stops the robots the sensor guards;
- ``adopt``: within the bound; the service uses the refined pose from now on;
- ``latched``: a valid estimate after a fault: the fault holds until the service restarts (a
  person must look at a sensor that moved; a later estimate back within the bound does not
  clear it), and nothing more is adopted.

The bound is measured from the cell file's pose, never from the pose last adopted, so a drift
in small steps cannot walk a sensor out of it. Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from common.messages import SensorPoseEstimate

RIGID_TOL = 1e-6  # orthonormality of a rotation, and agreement of two poses, per entry
STATED_TOL_M = 1e-4  # agreement of a stated refinement with the one its poses give
STATED_TOL_DEG = 1e-3


def rotation_angle_deg(rot: np.ndarray) -> float:
    """Angle of a rotation matrix, degrees."""
    c = (float(np.trace(rot)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def pose_delta(world_from_sensor: np.ndarray, calibrated: np.ndarray) -> tuple[float, float]:
    """(m, deg): how far the pose moves the sensor's origin from the calibrated pose, and the
    angle between their orientations."""
    t = float(np.linalg.norm(world_from_sensor[:3, 3] - calibrated[:3, 3]))
    return t, rotation_angle_deg(world_from_sensor[:3, :3] @ calibrated[:3, :3].T)


def rigid_error(pose: np.ndarray) -> str | None:
    """Why a (4, 4) array is not a rigid transform, or None."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return "not a finite 4x4 matrix"
    if np.abs(pose[3] - [0.0, 0.0, 0.0, 1.0]).max() > RIGID_TOL:
        return f"last row {pose[3].tolist()}, expected [0, 0, 0, 1]"
    rot = pose[:3, :3]
    if np.abs(rot @ rot.T - np.eye(3)).max() > RIGID_TOL or np.linalg.det(rot) < 0:
        return "rotation part not orthonormal with determinant +1"
    return None


@dataclass(frozen=True)
class PoseVerdict:
    """What a service does with one estimate (see the module docstring)."""

    kind: Literal["adopt", "fault", "invalid", "latched"]
    translation_m: float = 0.0
    rotation_deg: float = 0.0
    reason: str = ""


@dataclass
class PoseBound:
    """Judges a sensor's pose estimates against its cell-file pose and the cell's bound."""

    sensor_id: str
    calibrated: np.ndarray  # (4, 4) the cell file's world_from_sensor
    max_m: float
    max_deg: float
    last_stamp_ns: int = -1
    fault: str | None = None  # the first estimate beyond the bound, latched

    @classmethod
    def from_cell(cls, cell, sensor_id: str) -> "PoseBound":
        return cls(sensor_id, cell.sensor(sensor_id).world_from_sensor, cell.safety.pose_adopt_max_m, cell.safety.pose_adopt_max_deg)

    def judge(self, msg: SensorPoseEstimate) -> PoseVerdict:
        if msg.sensor != self.sensor_id:
            return PoseVerdict("invalid", reason=f"for sensor {msg.sensor!r}")
        for name in ("world_from_sensor", "calibrated_world_from_sensor"):
            why = rigid_error(getattr(msg, name))
            if why is not None:
                return PoseVerdict("invalid", reason=f"{name}: {why}")
        if np.abs(msg.calibrated_world_from_sensor - self.calibrated).max() > RIGID_TOL:
            return PoseVerdict("invalid", reason="relative to another calibrated pose than this cell file's (the reconstructor runs another cell file?)")
        t, r = pose_delta(msg.world_from_sensor, self.calibrated)
        if abs(t - msg.translation_m) > STATED_TOL_M or abs(r - msg.rotation_deg) > STATED_TOL_DEG:
            return PoseVerdict("invalid", t, r, f"states {msg.translation_m:.4f} m / {msg.rotation_deg:.3f} deg, its poses give {t:.4f} m / {r:.3f} deg")
        if msg.stamp_ns <= self.last_stamp_ns:
            return PoseVerdict("invalid", t, r, "not newer than the estimate judged before")
        self.last_stamp_ns = msg.stamp_ns
        if self.fault is not None:
            return PoseVerdict("latched", t, r, self.fault)
        if t > self.max_m or r > self.max_deg:
            self.fault = (
                f"pose refinement {t * 1e3:.1f} mm / {r:.2f} deg from the cell file's pose exceeds the bound "
                f"{self.max_m * 1e3:.0f} mm / {self.max_deg:g} deg (sweep {msg.sweep_id}, from {', '.join(msg.constraints) or 'nothing'}): "
                "sensor moved or miscalibrated; not adopted")
            return PoseVerdict("fault", t, r, self.fault)
        return PoseVerdict("adopt", t, r)
