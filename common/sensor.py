"""Geometry of a programmable light curtain: camera columns, laser sheet, thickness, galvo.

Sensor frame (DESIGN section 3): z along the optical axis, x along the baseline (the laser
sits at x = +baseline), y down the image columns. A curtain is ruled along y: one control
point per camera column, at range ``r`` along the column's ray direction ``d_c`` in the x-z
plane. The laser sheet passes through the laser origin and the control point, parallel to y.

Galvo limits are applied to the optical (beam) angle of the laser sheet, measured from the
sensor's z axis in the x-z plane. The mirror turns half as far as the beam, so limiting the
beam angle is the conservative reading of the mirror's datasheet limits.

Pure numpy; shared by the planner (ranges -> angles, feasibility), the driver (imaging,
3D points of hits) and the reconstructor (back-projection). Never imports zenoh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from common.config import SensorConfig
from common.safety import curtain_thickness_m


def pixels_above(image: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the pixels of a 2-D image above threshold, in row-major order.

    Same result as ``np.nonzero(image > threshold)``, which on a 2-D mask takes ~20x longer
    (1.3 ms against 0.07 ms on a 640 x 512 frame here): the flat index is split instead."""
    rows, cols = np.divmod(np.flatnonzero(image.ravel() > threshold), image.shape[1])
    return rows, cols


@dataclass(frozen=True, eq=False)
class SensorModel:
    """Immutable geometry of one PLC, built once from its config."""

    sensor_id: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    laser_half_fov_rad: float
    divergence_rad: float
    galvo_max_velocity_rad_s: float
    galvo_max_accel_rad_s2: float
    fps: float
    max_range_m: float
    world_from_sensor: np.ndarray
    column_dirs_xz: np.ndarray = field(repr=False)  # (W, 2) unit (x, z) per column
    row_slopes: np.ndarray = field(repr=False)  # (H,) y/z per row

    @classmethod
    def from_config(cls, cfg: SensorConfig) -> "SensorModel":
        """Build the geometry of a configured sensor."""
        k = cfg.intrinsics
        cols = np.arange(k.width, dtype=np.float64)
        dx = (cols - k.cx) / k.fx
        norm = np.sqrt(dx * dx + 1.0)
        dirs = np.stack([dx / norm, 1.0 / norm], axis=1)
        dirs.flags.writeable = False
        slopes = (np.arange(k.height, dtype=np.float64) - k.cy) / k.fy
        slopes.flags.writeable = False
        wfs = cfg.world_from_sensor.copy()
        wfs.flags.writeable = False
        return cls(
            sensor_id=cfg.id,
            width=k.width,
            height=k.height,
            fx=k.fx,
            fy=k.fy,
            cx=k.cx,
            cy=k.cy,
            baseline_m=cfg.baseline_m,
            laser_half_fov_rad=math.radians(cfg.laser_fov_deg) / 2.0,
            divergence_rad=math.radians(cfg.divergence_deg),
            galvo_max_velocity_rad_s=math.radians(cfg.galvo_max_velocity_deg_s),
            galvo_max_accel_rad_s2=math.radians(cfg.galvo_max_accel_deg_s2),
            fps=cfg.fps,
            max_range_m=cfg.max_range_m,
            world_from_sensor=wfs,
            column_dirs_xz=dirs,
            row_slopes=slopes,
        )

    def with_pose(self, world_from_sensor: np.ndarray) -> "SensorModel":
        """The same sensor at another pose (a refined one: ``common.pose``)."""
        wfs = np.array(world_from_sensor, dtype=np.float64)
        wfs.flags.writeable = False
        return replace(self, world_from_sensor=wfs)

    # ------------------------------------------------------------------ timing

    @property
    def frame_period_s(self) -> float:
        return 1.0 / self.fps

    @property
    def column_time_s(self) -> float:
        """Time between adjacent columns of the rolling shutter: 1 / (fps · (W − 1))."""
        return 1.0 / (self.fps * (self.width - 1))

    @property
    def max_step_rad(self) -> float:
        """Largest beam-angle change between adjacent columns the galvo can make."""
        return self.galvo_max_velocity_rad_s * self.column_time_s

    @property
    def max_step_change_rad(self) -> float:
        """Largest change of that step from one column to the next (acceleration limit)."""
        return self.galvo_max_accel_rad_s2 * self.column_time_s**2

    # ------------------------------------------------------------------ frames

    @cached_property
    def sensor_from_world(self) -> np.ndarray:
        """The inverse of ``world_from_sensor`` (4, 4), computed once (read-only)."""
        out = np.eye(4)
        rot = self.world_from_sensor[:3, :3]
        out[:3, :3] = rot.T
        out[:3, 3] = -rot.T @ self.world_from_sensor[:3, 3]
        out.setflags(write=False)
        return out

    def to_sensor(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world -> (N, 3) sensor frame."""
        sfw = self.sensor_from_world
        return points_world @ sfw[:3, :3].T + sfw[:3, 3]

    def to_world(self, points_sensor: np.ndarray) -> np.ndarray:
        """(N, 3) sensor frame -> (N, 3) world."""
        wfs = self.world_from_sensor
        return points_sensor @ wfs[:3, :3].T + wfs[:3, 3]

    # ------------------------------------------------------------------ curtain geometry

    def control_points_xz(self, ranges_m: np.ndarray) -> np.ndarray:
        """(W,) ranges -> (W, 2) control points (x, z) in the sensor x-z plane (NaN stays NaN)."""
        return self.column_dirs_xz * np.asarray(ranges_m, dtype=np.float64)[:, None]

    def laser_angles_rad(self, ranges_m: np.ndarray) -> np.ndarray:
        """(W,) ranges -> (W,) beam angle from the z axis that puts the sheet on each control point."""
        p = self.control_points_xz(ranges_m)
        return np.arctan2(p[:, 0] - self.baseline_m, p[:, 1])

    def ranges_from_laser_angles(self, angles_rad: np.ndarray) -> np.ndarray:
        """(W,) beam angles -> (W,) range along each column's ray where the sheet crosses it.

        Solves r·d = (b, 0) + s·(sin θ, cos θ) for r; NaN where the sheet does not cross the
        ray in front of the camera."""
        th = np.asarray(angles_rad, dtype=np.float64)
        dx, dz = self.column_dirs_xz[:, 0], self.column_dirs_xz[:, 1]
        den = dx * np.cos(th) - dz * np.sin(th)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = self.baseline_m * np.cos(th) / den
        return np.where(np.isfinite(r) & (r > 0), r, np.nan)

    def depth_m(self, ranges_m: np.ndarray) -> np.ndarray:
        """(W,) ranges -> (W,) depth z of each control point."""
        return np.asarray(ranges_m, dtype=np.float64) * self.column_dirs_xz[:, 1]

    def thickness_m(self, depth_m: np.ndarray | float) -> np.ndarray:
        """Curtain thickness at a depth (see curtain_thickness_m)."""
        return curtain_thickness_m(depth_m, self.divergence_rad, self.baseline_m)

    def pixel_points_sensor(self, rows: np.ndarray, cols: np.ndarray, ranges_m: np.ndarray) -> np.ndarray:
        """3D points (K, 3) in the sensor frame of pixels (rows, cols) on a curtain of the given
        per-column ranges: the pixel ray intersected with the column's laser sheet."""
        rows = np.asarray(rows, dtype=np.intp)
        cols = np.asarray(cols, dtype=np.intp)
        r = np.asarray(ranges_m, dtype=np.float64)[cols]
        d = self.column_dirs_xz[cols]
        x, z = r * d[:, 0], r * d[:, 1]
        y = self.row_slopes[rows] * z
        return np.stack([x, y, z], axis=1)

    def in_laser_fov(self, ranges_m: np.ndarray) -> np.ndarray:
        """(W,) bool: the control point is reachable by the laser (inside its FOV)."""
        th = self.laser_angles_rad(ranges_m)
        return np.isfinite(th) & (np.abs(th) <= self.laser_half_fov_rad)

    def galvo_feasible(self, ranges_m: np.ndarray, *, tol_rad: float = 1e-9) -> bool:
        """True when the galvo can follow these control points: adjacent beam-angle steps within
        the velocity limit and changes of step within the acceleration limit (NaN columns are
        laser-off and break the chain)."""
        th = self.laser_angles_rad(ranges_m)
        step = np.diff(th)
        ok_v = np.abs(step[np.isfinite(step)]) <= self.max_step_rad + tol_rad
        acc = np.diff(step)
        ok_a = np.abs(acc[np.isfinite(acc)]) <= self.max_step_change_rad + tol_rad
        return bool(ok_v.all() and ok_a.all())
