"""Analytic ray casting of pinhole pixel rays against primitives (plane, box, sphere, cylinder, capsule).

A pinhole *view* has its origin ``origin_sensor`` (3,) and the sensor's orientation; the ray of
pixel (row i, column j) is ``origin + t · (u_j, s_i, 1)`` with ``u_j = (j - cx)/fx`` and
``s_i = (i - cy)/fy`` (pixel centres at integer coordinates, as in ``SensorModel``). Because the
direction's z component is 1, the ray parameter ``t`` *is* the depth (sensor z) of the hit
minus the origin's z (0 for both the camera and the laser origin): every function here returns
depth in metres, ``inf`` where the ray misses.

Shapes follow :class:`common.messages.Shape`: a box is centred with full extents ``size_m``; a
sphere is ``(r, 0, 0)``; a cylinder ``(r, length, 0)`` along its local z, centred, capped flat;
a capsule ``(r, length, 0)`` where ``length`` separates the two hemisphere centres. Robot
primitives (``common.robot.Primitive``) map onto the same kinds.

Pure numpy, float64. Used by the simulated device (rendering, laser shadows) and by detection
(the depth of the configured static scene per pixel). Never imports zenoh or Open3D.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from common.config import StaticSection

_NEAR_M = 0.02  # shapes closer than this to a view origin are cast over the whole image


@dataclass(frozen=True, eq=False)
class View:
    """A pinhole view: origin in the sensor frame, intrinsics, size (rows H, columns W)."""

    origin_sensor: np.ndarray  # (3,)
    fx: float
    fy: float
    cx: float
    cy: float
    rows: int
    cols: int

    @cached_property
    def u(self) -> np.ndarray:
        """(W,) x/z slope of each column's ray."""
        return (np.arange(self.cols, dtype=np.float64) - self.cx) / self.fx

    @cached_property
    def s(self) -> np.ndarray:
        """(H,) y/z slope of each row's ray."""
        return (np.arange(self.rows, dtype=np.float64) - self.cy) / self.fy


@dataclass(frozen=True, eq=False)
class Solid:
    """One primitive placed in the sensor frame: ``sensor_from_shape`` (4, 4), kind, size, reflectance."""

    kind: str  # box | sphere | cylinder | capsule
    sensor_from_shape: np.ndarray
    size_m: tuple[float, float, float]
    reflectance: float
    owner: str = ""

    def half_extents(self) -> np.ndarray:
        """Half extents (3,) of the shape's local bounding box."""
        a, b, c = self.size_m
        if self.kind == "box":
            return np.array([a, b, c]) * 0.5
        if self.kind == "sphere":
            return np.array([a, a, a])
        if self.kind == "cylinder":
            return np.array([a, a, 0.5 * b])
        return np.array([a, a, 0.5 * b + a])  # capsule


def solid_from_world(kind: str, world_from_shape: np.ndarray, size_m, reflectance: float, sensor_from_world: np.ndarray, owner: str = "") -> Solid:
    """A world-frame primitive moved into the sensor frame."""
    return Solid(kind, sensor_from_world @ world_from_shape, tuple(float(v) for v in size_m), float(reflectance), owner)


_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


def pixel_rects(view: View, poses: np.ndarray, half_extents: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised pixel_rect for N solids given their poses (N, 4, 4) (sensor_from_shape) and
    bounding-box half extents (N, 3): rects (N, 4) int (row0, row1, col0, col1), ok (N,) bool
    (False: outside the image), and (N, 2) bounds of each solid's depth in the view."""
    n = poses.shape[0]
    if n == 0:
        return np.zeros((0, 4), dtype=np.int64), np.zeros(0, dtype=bool), np.zeros((0, 2))
    local = _SIGNS[None, :, :] * half_extents[:, None, :]  # (N, 8, 3)
    corners = np.einsum("nij,nkj->nki", poses[:, :3, :3], local) + (poses[:, None, :3, 3] - view.origin_sensor)
    z = corners[..., 2]
    zmin, zmax = z.min(axis=1), z.max(axis=1)
    zs = np.maximum(z, _NEAR_M)
    u = corners[..., 0] / zs
    s = corners[..., 1] / zs
    rects = np.empty((n, 4), dtype=np.int64)
    rects[:, 0] = np.clip(np.floor(view.fy * s.min(axis=1) + view.cy), 0, view.rows)
    rects[:, 1] = np.clip(np.ceil(view.fy * s.max(axis=1) + view.cy) + 1, 0, view.rows)
    rects[:, 2] = np.clip(np.floor(view.fx * u.min(axis=1) + view.cx), 0, view.cols)
    rects[:, 3] = np.clip(np.ceil(view.fx * u.max(axis=1) + view.cx) + 1, 0, view.cols)
    near = zmin <= _NEAR_M
    rects[near] = (0, view.rows, 0, view.cols)  # reaches behind or too near the origin: whole image
    ok = (zmax > _NEAR_M) & (rects[:, 0] < rects[:, 1]) & (rects[:, 2] < rects[:, 3])
    return rects, ok, np.stack([zmin, zmax], axis=1)


def pixel_rect(view: View, solid: Solid) -> tuple[int, int, int, int] | None:
    """(row0, row1, col0, col1) half-open pixel rectangle that contains the solid's projection
    in the view, or None when it projects outside the image; the whole image when the solid
    reaches behind or too near the view origin."""
    e = solid.half_extents()
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    corners = (signs * e) @ solid.sensor_from_shape[:3, :3].T + solid.sensor_from_shape[:3, 3] - view.origin_sensor
    z = corners[:, 2]
    if z.max() <= _NEAR_M:
        return None
    if z.min() <= _NEAR_M:
        return 0, view.rows, 0, view.cols
    u = corners[:, 0] / z
    s = corners[:, 1] / z
    c0 = max(0, math.floor(view.fx * u.min() + view.cx))
    c1 = min(view.cols, math.ceil(view.fx * u.max() + view.cx) + 1)
    r0 = max(0, math.floor(view.fy * s.min() + view.cy))
    r1 = min(view.rows, math.ceil(view.fy * s.max() + view.cy) + 1)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def cast_solid(view: View, solid: Solid, rect: tuple[int, int, int, int]) -> np.ndarray:
    """Depth (h, w) float64 of the solid's nearest surface along the rays of rect; inf = miss."""
    r0, r1, c0, c1 = rect
    u = view.u[c0:c1][None, :]
    s = view.s[r0:r1][:, None]
    rot = solid.sensor_from_shape[:3, :3]
    o = rot.T @ (view.origin_sensor - solid.sensor_from_shape[:3, 3])  # origin in the shape frame
    # direction in the shape frame: R^T (u, s, 1), broadcast over (h, w)
    dx = rot[0, 0] * u + rot[1, 0] * s + rot[2, 0]
    dy = rot[0, 1] * u + rot[1, 1] * s + rot[2, 1]
    dz = rot[0, 2] * u + rot[1, 2] * s + rot[2, 2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if solid.kind == "box":
            return _box(o, dx, dy, dz, np.asarray(solid.size_m) * 0.5)
        if solid.kind == "sphere":
            return _sphere(o, dx, dy, dz, solid.size_m[0])
        r, length = solid.size_m[0], solid.size_m[1]
        h = 0.5 * length
        if solid.kind == "cylinder":
            return _cylinder(o, dx, dy, dz, r, h)
        t = _side(o, dx, dy, dz, r, h)
        t = np.minimum(t, _sphere(o - np.array([0.0, 0.0, h]), dx, dy, dz, r))
        return np.minimum(t, _sphere(o + np.array([0.0, 0.0, h]), dx, dy, dz, r))


def _sphere(o, dx, dy, dz, r):
    a = dx * dx + dy * dy + dz * dz
    b = o[0] * dx + o[1] * dy + o[2] * dz
    c = float(o @ o) - r * r
    disc = b * b - a * c
    t = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _side(o, dx, dy, dz, r, h):
    a = dx * dx + dy * dy
    b = o[0] * dx + o[1] * dy
    c = o[0] * o[0] + o[1] * o[1] - r * r
    disc = b * b - a * c
    t = (-b - np.sqrt(disc)) / a
    zh = o[2] + t * dz
    return np.where((disc >= 0) & (t > 0) & (np.abs(zh) <= h), t, np.inf)


def _cylinder(o, dx, dy, dz, r, h):
    t = _side(o, dx, dy, dz, r, h)
    for zc in (-h, h):
        tc = (zc - o[2]) / dz
        x = o[0] + tc * dx
        y = o[1] + tc * dy
        t = np.minimum(t, np.where((tc > 0) & (x * x + y * y <= r * r), tc, np.inf))
    return t


def _box(o, dx, dy, dz, e):
    t_lo = np.full(np.broadcast(dx, dy, dz).shape, -np.inf)
    t_hi = np.full_like(t_lo, np.inf)
    for k, d in enumerate((dx, dy, dz)):
        t1 = (-e[k] - o[k]) / d
        t2 = (e[k] - o[k]) / d
        t_lo = np.maximum(t_lo, np.minimum(t1, t2))
        t_hi = np.minimum(t_hi, np.maximum(t1, t2))
    return np.where((t_lo <= t_hi) & (t_lo > 0), t_lo, np.inf)


def cast_plane(view: View, point_sensor: np.ndarray, normal_sensor: np.ndarray) -> np.ndarray:
    """Depth (H, W) of the plane through point with normal, along every ray of the view (inf = miss)."""
    u = view.u[None, :]
    s = view.s[:, None]
    n = normal_sensor
    den = n[0] * u + n[1] * s + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = float(n @ (point_sensor - view.origin_sensor)) / den
    return np.where(np.isfinite(t) & (t > 0), t, np.inf)


def static_solids(static: StaticSection, sensor_from_world: np.ndarray) -> list[Solid]:
    """The configured static boxes (tables) in the sensor frame."""
    return [
        solid_from_world("box", b.world_from_box, b.size_m, b.reflectance, sensor_from_world, owner=f"static:{b.id}")
        for b in static.boxes
    ]


def cast_static(view: View, static: StaticSection, sensor_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) float64 (inf = nothing) and reflectance (H, W) of the configured static scene
    (floor plane and boxes) seen from the view."""
    floor_point = sensor_from_world[:3, :3] @ np.array([0.0, 0.0, static.floor_z_m]) + sensor_from_world[:3, 3]
    floor_normal = sensor_from_world[:3, :3] @ np.array([0.0, 0.0, 1.0])
    depth = cast_plane(view, floor_point, floor_normal)
    refl = np.where(np.isfinite(depth), static.floor_reflectance, 0.0)
    for solid in static_solids(static, sensor_from_world):
        rect = pixel_rect(view, solid)
        if rect is None:
            continue
        r0, r1, c0, c1 = rect
        t = cast_solid(view, solid, rect)
        nearer = t < depth[r0:r1, c0:c1]
        depth[r0:r1, c0:c1] = np.where(nearer, t, depth[r0:r1, c0:c1])
        refl[r0:r1, c0:c1] = np.where(nearer, solid.reflectance, refl[r0:r1, c0:c1])
    return depth, refl
