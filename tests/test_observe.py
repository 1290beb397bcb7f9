"""The observer's ground truth of a fixed planar curtain: when an actor first reaches it."""

from __future__ import annotations

import numpy as np

from common.config import load_cell
from common.messages import Shape
from common.sensor import SensorModel
from deploy.observe import _Plane

CELL = load_cell("testbed")


def _sphere_at(sensor: SensorModel, point_sensor, r=0.05) -> Shape:
    pose = np.eye(4)
    pose[:3, 3] = sensor.to_world(np.asarray([point_sensor], dtype=np.float64))[0]
    return Shape(owner="hand", kind="sphere", world_from_shape=pose, size_m=[r, 0, 0], reflectance=0.5)


def test_a_shape_touches_the_plane_only_within_its_slab_and_extent():
    sensor = SensorModel.from_config(CELL.sensor("plc-blue"))
    depth = 2.0
    ranges = depth / sensor.column_dirs_xz[:, 1]
    ranges[: sensor.width // 4] = np.nan  # a quarter of the columns unlit (outside the laser fan)
    plane = _Plane.of(sensor, ranges)
    assert plane is not None and abs(plane.depth_m - depth) < 1e-9
    half = plane.half_thickness_m
    assert not plane.touches(_sphere_at(sensor, (0.0, 0.0, depth - half - 0.06)))  # short of the slab
    assert plane.touches(_sphere_at(sensor, (0.0, 0.0, depth - half - 0.04)))  # its front reaches it
    assert plane.touches(_sphere_at(sensor, (0.0, 0.0, depth)))
    assert not plane.touches(_sphere_at(sensor, (0.0, 0.0, depth + half + 0.06)))  # beyond it
    lit_x = depth * np.tan(np.arctan2(sensor.column_dirs_xz[-1, 0], sensor.column_dirs_xz[-1, 1])) * 0.9
    unlit_x = depth * np.tan(np.arctan2(sensor.column_dirs_xz[0, 0], sensor.column_dirs_xz[0, 1])) * 0.9
    assert plane.touches(_sphere_at(sensor, (lit_x, 0.0, depth)))
    assert not plane.touches(_sphere_at(sensor, (unlit_x, 0.0, depth)))  # where no curtain is
    assert not plane.touches(_sphere_at(sensor, (0.0, depth * 2.0, depth)))  # above the camera's rows
    assert _Plane.of(sensor, np.full(sensor.width, np.nan)) is None
