"""Signed distances from points to solid primitives, and to the simulated world's shapes.

The one home of the analytic signed distances (negative inside) to a sphere, a capsule, a
capped cylinder and a box, each in the primitive's own frame: :func:`distance_to_shape` uses
them for a ``common.messages.Shape`` (evaluation tools attribute a detection's hit points to
the actor that caused them, and time when an actor reaches a fixed curtain), and
``RobotModel.distances_to_primitives`` for a robot's collision geometry. Pure numpy.
"""

from __future__ import annotations

import numpy as np

from common.messages import Shape


def sphere_distance(local: np.ndarray, radius) -> np.ndarray:
    """Signed distance (...) of points (..., 3) in the sphere's frame to a sphere of ``radius``
    about its origin (``radius`` broadcasts against the leading axes)."""
    return np.linalg.norm(local, axis=-1) - radius


def capsule_distance(local: np.ndarray, radius, half_length) -> np.ndarray:
    """Signed distance (...) of points (..., 3) to a capsule along its local z: the segment
    ``z in [-half_length, half_length]`` grown by ``radius``."""
    z = np.clip(local[..., 2], -half_length, half_length)
    return np.linalg.norm(local - np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=-1), axis=-1) - radius


def cylinder_distance(local: np.ndarray, radius, half_length) -> np.ndarray:
    """Signed distance (...) of points (..., 3) to a capped cylinder along its local z, centred,
    ``2 * half_length`` long; exact inside and out."""
    radial = np.hypot(local[..., 0], local[..., 1]) - radius
    axial = np.abs(local[..., 2]) - half_length
    outside = np.hypot(np.maximum(radial, 0.0), np.maximum(axial, 0.0))
    return outside + np.minimum(np.maximum(radial, axial), 0.0)


def box_distance(local: np.ndarray, half_extents) -> np.ndarray:
    """Signed distance (...) of points (..., 3) to a centred box of ``half_extents`` (..., 3)."""
    excess = np.abs(local) - half_extents
    return np.linalg.norm(np.maximum(excess, 0.0), axis=-1) + np.minimum(excess.max(axis=-1), 0.0)


def distance_to_shape(points_world: np.ndarray, shape: Shape) -> np.ndarray:
    """(K, 3) points -> (K,) signed distance to the shape's surface (negative inside), m.

    Capsules and cylinders lie along their local z, centred, with ``size_m = (r, length, 0)``
    (a capsule's length is between its hemisphere centres); spheres have ``size_m[0] = r``;
    boxes ``size_m`` = full extents."""
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    pose = np.asarray(shape.world_from_shape, dtype=np.float64)
    local = (pts - pose[:3, 3]) @ pose[:3, :3]
    r = float(shape.size_m[0])
    if shape.kind == "sphere":
        return sphere_distance(local, r)
    if shape.kind == "capsule":
        return capsule_distance(local, r, float(shape.size_m[1]) / 2.0)
    if shape.kind == "cylinder":
        return cylinder_distance(local, r, float(shape.size_m[1]) / 2.0)
    return box_distance(local, np.asarray(shape.size_m, dtype=np.float64) / 2.0)


def bounding_radius(shape: Shape) -> float:
    """Radius of the smallest sphere around the shape's origin that holds the whole shape, m."""
    r = float(shape.size_m[0])
    if shape.kind == "sphere":
        return r
    if shape.kind == "capsule":
        return r + float(shape.size_m[1]) / 2.0
    if shape.kind == "cylinder":
        return float(np.hypot(r, float(shape.size_m[1]) / 2.0))
    return float(np.linalg.norm(np.asarray(shape.size_m, dtype=np.float64))) / 2.0  # box


def support(shape: Shape, direction: np.ndarray) -> float:
    """max over the shape of ``p . u`` for a unit direction u (3,) in world, m: how far the shape
    reaches along u (its support function). Same conventions as :func:`distance_to_shape`."""
    u = np.asarray(direction, dtype=np.float64)
    pose = np.asarray(shape.world_from_shape, dtype=np.float64)
    centre, rot = pose[:3, 3], pose[:3, :3]
    local_u = rot.T @ u  # u in the shape's frame
    r = float(shape.size_m[0])
    if shape.kind == "sphere":
        return float(centre @ u + r)
    if shape.kind == "capsule":
        return float(centre @ u + abs(local_u[2]) * float(shape.size_m[1]) / 2.0 + r)
    if shape.kind == "cylinder":
        radial = float(np.hypot(local_u[0], local_u[1]))
        return float(centre @ u + abs(local_u[2]) * float(shape.size_m[1]) / 2.0 + r * radial)
    half_e = np.asarray(shape.size_m, dtype=np.float64) / 2.0  # box
    return float(centre @ u + np.abs(local_u) @ half_e)


def nearest_owner(points_world: np.ndarray, shapes: list[Shape]) -> tuple[list[str], np.ndarray]:
    """For each point, the owner of the nearest shape and the distance to it (inf with no shapes)."""
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if not shapes or pts.shape[0] == 0:
        return [""] * pts.shape[0], np.full(pts.shape[0], np.inf)
    d = np.stack([distance_to_shape(pts, s) for s in shapes], axis=1)
    idx = d.argmin(axis=1)
    return [shapes[i].owner for i in idx], d[np.arange(pts.shape[0]), idx]
