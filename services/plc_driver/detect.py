"""Intrusion detection on a safety frame: returns above the noise floor that the static scene does
not explain, as 3D points in world with the owner of their column.

A pixel (v, c) returns light when some surface along its ray lies inside column c's curtain slab
(depth z_c ± thickness(z_c)/2). The static scene explains the return when its own depth at that
pixel (the configured floor and boxes, cast analytically once per resolution) lies in the slab
widened by a tolerance: without this the curtain's foot on the table would light up every frame.
When the reconstructor's StaticMap is available, a hit whose 3D point lies within a voxel (plus
the slab half-thickness) of an occupied voxel is explained too (``static_mask_from_map``).
Robots are never masked: the planner keeps the curtain off them, so a robot return is a fault
worth stopping for.

Pure numpy/scipy; never imports zenoh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from common.config import StaticSection
from common.sensor import SensorModel, pixels_above
from services.plc_driver.geometry import View, cast_static


def camera_view(model: SensorModel) -> View:
    """The camera's pinhole view at the model's resolution."""
    return View(np.zeros(3), model.fx, model.fy, model.cx, model.cy, model.height, model.width)


def static_depth_m(model: SensorModel, static: StaticSection) -> np.ndarray:
    """(H, W) float32 depth of the configured static scene per pixel (inf = nothing)."""
    depth, _ = cast_static(camera_view(model), static, model.sensor_from_world)
    return depth.astype(np.float32)


@dataclass(frozen=True, eq=False)
class Hits:
    """Unexplained returns of one frame: pixel coordinates, intensities, points (K, 3)."""

    rows: np.ndarray
    cols: np.ndarray
    intensities: np.ndarray
    points_sensor: np.ndarray
    points_world: np.ndarray
    static_explained: int  # returns discounted by the configured static scene
    map_explained: int  # returns discounted by the StaticMap


class StaticMapIndex:
    """A StaticMap ready for queries: a k-d tree over its occupied voxel centres."""

    def __init__(self, occupied_world: np.ndarray, voxel_m: float):
        pts = np.asarray(occupied_world, dtype=np.float64).reshape(-1, 3)
        self.voxel_m = float(voxel_m)
        self.size = pts.shape[0]
        self.tree = cKDTree(pts) if self.size else None


def static_mask_from_map(points_world: np.ndarray, index: StaticMapIndex, slack_m: np.ndarray | float = 0.0) -> np.ndarray:
    """(K,) bool: the hit point (K, 3) in world lies within ``voxel_m + slack_m`` of an occupied
    voxel centre of the map (slack: the curtain's half-thickness at the point, since the surface
    that returned may sit anywhere inside the slab)."""
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if index.tree is None or pts.shape[0] == 0:
        return np.zeros(pts.shape[0], dtype=bool)
    radius = index.voxel_m + np.broadcast_to(np.asarray(slack_m, dtype=np.float64), (pts.shape[0],))
    dist, _ = index.tree.query(pts, k=1, distance_upper_bound=float(radius.max()))
    return dist <= radius


def find_hits(
    intensity: np.ndarray,
    imaged_ranges_m: np.ndarray,
    model: SensorModel,
    static_depth: np.ndarray,
    *,
    noise_floor: float,
    tolerance_m: float,
    ignore_columns: tuple[int, int] = (0, 0),
    static_map: StaticMapIndex | None = None,
) -> Hits:
    """Returns above noise_floor in intensity (H, W) not explained by the static scene, for a
    curtain imaged at imaged_ranges_m (W,) (NaN = laser off: such columns give no hits)."""
    rows, cols = pixels_above(intensity, noise_floor)
    z_c = imaged_ranges_m * model.column_dirs_xz[:, 1]
    keep = np.isfinite(z_c[cols])
    a, b = ignore_columns
    keep &= ~((cols >= a) & (cols < b))
    rows, cols = rows[keep], cols[keep]
    zc = z_c[cols]
    half = 0.5 * model.thickness_m(zc)
    explained = np.abs(static_depth[rows, cols] - zc) < half + tolerance_m
    n_static = int(explained.sum())
    rows, cols, half = rows[~explained], cols[~explained], half[~explained]
    pts = model.pixel_points_sensor(rows, cols, imaged_ranges_m)
    world = model.to_world(pts) if pts.size else np.zeros((0, 3))
    n_map = 0
    if static_map is not None and rows.size:
        on_map = static_mask_from_map(world, static_map, half)
        n_map = int(on_map.sum())
        rows, cols, pts, world = rows[~on_map], cols[~on_map], pts[~on_map], world[~on_map]
    return Hits(rows, cols, intensity[rows, cols].astype(np.float32), pts, world, n_static, n_map)
