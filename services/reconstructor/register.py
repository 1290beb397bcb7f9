"""Registration of each sensor's cloud to the known static scene, and cloud filtering.

Why against the static model first: a sensor-to-sensor ICP gives only the relative pose of
two sensors, and only where their sweeps overlap (the testbed's two PLCs watch different
workstations: under 1 % of one's sweep lies near the other's), while each sensor's own
calibration error is what the drivers need corrected. So each sensor's cloud is registered to
a point model of the static scene: the floor, the cell's boxes (tables) with their side faces,
and the robots' bases (the primitives no joint moves). The result is an absolute correction
per sensor, ``world_from_sensor_refined = correction @ world_from_sensor``. Where sweeps do
overlap, ``pairwise.py`` registers them to each other too and combines both kinds.

Two methods, picked per sensor by ``auto_method`` from its mount:

- ``open3d`` (oblique mounts): Open3D's point-to-plane ``registration_icp``, coarse to fine
  (a 3° tilt moves points ~17 cm at 3.35 m) with a Tukey kernel, so the arms and people the
  model does not explain are down-weighted. The vertical faces such a view contains pin x, y
  and yaw; the floor and table tops pin height, roll and pitch.
- ``constrained`` (straight down): a view of horizontal planes only, along which x, y and yaw
  slide for free, and a 6-DoF ICP let the moving arms drag the pose far off. So height, roll
  and pitch come from a restricted point-to-plane Gauss-Newton (``align_surfaces``), and x, y,
  yaw from the table tops' outlines against the tables' edges (``align_edges_2d``).

Pure computation, never imports zenoh.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from common.config import Cell
from common.pose import rotation_angle_deg
from services.reconstructor.core import transform, voxel_downsample

log = logging.getLogger("plcsafe.reconstructor")

# (voxel_m, max correspondence distance m, iterations), coarse to fine.
DEFAULT_SCHEDULE: tuple[tuple[float, float, int], ...] = (
    (0.10, 0.40, 15),
    (0.05, 0.15, 15),
    (0.03, 0.05, 15),
)


@dataclass(frozen=True)
class Registration:
    """The ICP result of one sensor's cloud against the static model."""

    sensor: str
    correction: np.ndarray  # (4, 4) world_refined_from_world_initial
    world_from_sensor: np.ndarray  # (4, 4) refined pose
    fitness: float  # share of source points with a correspondence within the final distance
    rmse_m: float  # inlier RMSE at the final distance
    n_points: int  # source points used at the finest level
    accepted: bool
    reason: str = ""
    initial: np.ndarray = field(default_factory=lambda: np.eye(4))  # (4, 4) the pose ICP started from

    @property
    def translation_m(self) -> float:
        """How far the refinement moves the sensor's origin, m."""
        moved = self.correction[:3, :3] @ self.initial[:3, 3] + self.correction[:3, 3]
        return float(np.linalg.norm(moved - self.initial[:3, 3]))

    @property
    def rotation_deg(self) -> float:
        return rotation_angle_deg(self.correction[:3, :3])

    def summary(self) -> dict:
        """JSON-friendly report of this registration."""
        return {
            "sensor": self.sensor,
            "fitness": round(self.fitness, 4),
            "rmse_m": round(self.rmse_m, 5),
            "refinement_translation_m": round(self.translation_m, 5),
            "refinement_rotation_deg": round(self.rotation_deg, 4),
            "refinement": np.round(self.correction, 6).tolist(),
            "n_points": self.n_points,
            "accepted": self.accepted,
            "reason": self.reason,
        }


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of truth⁻¹·estimate."""
    d = np.linalg.inv(truth) @ estimate
    return float(np.linalg.norm(d[:3, 3])), rotation_angle_deg(d[:3, :3])


# --------------------------------------------------------------------------- static model


def _grid(u: float, v: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    nu, nv = max(2, int(math.ceil(u / spacing)) + 1), max(2, int(math.ceil(v / spacing)) + 1)
    a, b = np.meshgrid(np.linspace(-u / 2, u / 2, nu), np.linspace(-v / 2, v / 2, nv), indexing="ij")
    return a.ravel(), b.ravel()


def _box_surface(size: tuple[float, float, float], world_from_box: np.ndarray, spacing: float, *, bottom: bool = False) -> tuple[np.ndarray, np.ndarray]:
    sx, sy, sz = size
    pts, nrm = [], []
    for axis, (u, v), (iu, iv) in ((2, (sx, sy), (0, 1)), (0, (sy, sz), (1, 2)), (1, (sx, sz), (0, 2))):
        half = size[axis] / 2
        for sign in (1.0, -1.0):
            if axis == 2 and sign < 0 and not bottom:
                continue
            a, b = _grid(u, v, spacing)
            p = np.zeros((len(a), 3))
            p[:, iu], p[:, iv], p[:, axis] = a, b, sign * half
            n = np.zeros_like(p)
            n[:, axis] = sign
            pts.append(p)
            nrm.append(n)
    p, n = np.concatenate(pts), np.concatenate(nrm)
    return p @ world_from_box[:3, :3].T + world_from_box[:3, 3], n @ world_from_box[:3, :3].T


def _cylinder_surface(radius: float, length: float, world_from_cyl: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    n_around = max(12, int(math.ceil(2 * math.pi * radius / spacing)))
    n_along = max(2, int(math.ceil(length / spacing)) + 1)
    th, z = np.meshgrid(np.linspace(0, 2 * math.pi, n_around, endpoint=False), np.linspace(-length / 2, length / 2, n_along), indexing="ij")
    th, z = th.ravel(), z.ravel()
    side = np.stack([radius * np.cos(th), radius * np.sin(th), z], axis=1)
    side_n = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], axis=1)
    rr, tt = np.meshgrid(np.arange(spacing / 2, radius, spacing), np.linspace(0, 2 * math.pi, n_around, endpoint=False), indexing="ij")
    caps, caps_n = [], []
    for sign in (1.0, -1.0):
        c = np.stack([(rr * np.cos(tt)).ravel(), (rr * np.sin(tt)).ravel(), np.full(rr.size, sign * length / 2)], axis=1)
        caps.append(c)
        caps_n.append(np.tile([0.0, 0.0, sign], (len(c), 1)))
    p = np.concatenate([side, *caps])
    n = np.concatenate([side_n, *caps_n])
    return p @ world_from_cyl[:3, :3].T + world_from_cyl[:3, 3], n @ world_from_cyl[:3, :3].T


def static_primitives(cell: Cell) -> list[tuple[str, object, np.ndarray]]:
    """Robot primitives that no joint moves (their world pose is the same at any joint
    state): ``(robot id, Primitive, world_from_prim)``."""
    out = []
    rng = np.random.default_rng(0)
    for r in cell.robots:
        model = cell.robot_models[r.id]
        lo, hi = np.asarray(model.lower_rad, dtype=float), np.asarray(model.upper_rad, dtype=float)
        qs = [np.clip(rng.uniform(np.maximum(lo, -3), np.minimum(hi, 3)), lo, hi) for _ in range(2)]
        a = model.primitive_poses_in_world(qs[0], r.world_from_base)
        b = model.primitive_poses_in_world(qs[1], r.world_from_base)
        for (prim, pa), (_, pb) in zip(a, b):
            if np.allclose(pa, pb, atol=1e-9):
                out.append((r.id, prim, pa))
    return out


def static_model(cell: Cell, *, spacing_m: float = 0.01, floor_spacing_m: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) and outward normals (N, 3) sampled on the known static scene: the floor
    (over the cell, coarser: a plane needs few samples for point-to-plane), the boxes (top and
    sides) and the robots' unmoving base primitives."""
    sx, sy = cell.doc.cell.size_m
    a, b = _grid(sx, sy, floor_spacing_m)
    pts = [np.stack([a + sx / 2, b + sy / 2, np.full(a.shape, cell.static.floor_z_m)], axis=1)]
    nrm = [np.tile([0.0, 0.0, 1.0], (len(a), 1))]
    for box in cell.static.boxes:
        p, n = _box_surface(box.size_m, box.world_from_box, spacing_m)
        pts.append(p)
        nrm.append(n)
    for _rid, prim, world_from_prim in static_primitives(cell):
        if prim.kind == "cylinder":
            p, n = _cylinder_surface(prim.radius_m, prim.length_m, world_from_prim, spacing_m)
        elif prim.kind == "box":
            p, n = _box_surface(prim.size_m, world_from_prim, spacing_m, bottom=True)
        else:
            k = max(50, int(4 * math.pi * prim.radius_m**2 / spacing_m**2))
            g = np.arange(k) + 0.5
            phi, th = np.arccos(1 - 2 * g / k), math.pi * (1 + 5**0.5) * g
            n = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=1)
            p = world_from_prim[:3, 3] + prim.radius_m * n
        pts.append(p)
        nrm.append(n)
    return np.concatenate(pts), np.concatenate(nrm)


def _pcd(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pc


# --------------------------------------------------------------------------- filtering


def remove_outliers(
    points: np.ndarray,
    intensities: np.ndarray,
    *,
    outlier_voxel_m: float = 0.03,
    nb_neighbors: int = 10,
    std_ratio: float = 3.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Statistical outlier removal (Open3D's: mean distance to ``nb_neighbors`` neighbours
    more than ``std_ratio`` standard deviations above the cloud's mean), run on a coarser copy
    at ``outlier_voxel_m``; the points of the coarse voxels it rejects go. Isolated specks go,
    at a fraction of the cost of testing every point. It also nibbles the rims of surfaces
    (a rim voxel has neighbours on one side only), which is why registration, which needs
    the table edges where they are, runs on the cloud before this step."""
    if nb_neighbors <= 0 or len(points) <= nb_neighbors:
        return points, intensities
    coarse, _, to_coarse = voxel_downsample(points, outlier_voxel_m)
    if len(coarse) <= nb_neighbors:
        return points, intensities
    _, kept = _pcd(coarse).remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    ok = np.zeros(len(coarse), dtype=bool)
    ok[np.asarray(kept, dtype=np.intp)] = True
    keep = ok[to_coarse]
    return points[keep], intensities[keep]


def filter_cloud(
    points: np.ndarray,
    intensities: np.ndarray | None = None,
    *,
    voxel_m: float = 0.01,
    nb_neighbors: int = 10,
    **outlier_kwargs: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Voxel down-sampling (mean point and intensity per voxel), then :func:`remove_outliers`
    (skipped with ``nb_neighbors=0``): (M, 3) points, (M,) intensities."""
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    inten = np.zeros(len(points)) if intensities is None else np.asarray(intensities, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    if voxel_m > 0:
        pts, inten, _ = voxel_downsample(pts, voxel_m, inten)
    return remove_outliers(pts, inten, nb_neighbors=nb_neighbors, **outlier_kwargs)


# --------------------------------------------------------------------------- registration


class StaticModel:
    """The static scene as points with exact normals, plus the boxes' top rectangles for the
    in-plane (x, y, yaw) edge alignment, built once per cell."""

    def __init__(self, cell: Cell, *, spacing_m: float = 0.015, floor_spacing_m: float = 0.03):
        self.points, self.normals = static_model(cell, spacing_m=spacing_m, floor_spacing_m=floor_spacing_m)
        # Top rectangles: (top z, centre xy, half extents, yaw) per box.
        self.tops = [
            (b.center_xyz_m[2] + b.size_m[2] / 2, np.array(b.center_xyz_m[:2]), np.array(b.size_m[:2]) / 2, math.radians(b.yaw_deg))
            for b in cell.static.boxes
        ]

    @property
    def tree(self):
        """A k-d tree over the model's points (built on first use)."""
        if getattr(self, "_tree", None) is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.points)
        return self._tree

    def crop(self, lo: np.ndarray, hi: np.ndarray) -> o3d.geometry.PointCloud:
        """The model inside an axis-aligned box, as an Open3D cloud with normals."""
        m = np.all((self.points >= lo) & (self.points <= hi), axis=1)
        return _pcd(self.points[m], self.normals[m])


def _rect_signed_distance(p_local: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (K,) of 2D points in a rectangle's frame to its boundary (positive
    outside) and the outward normal (K, 2) of the nearest edge."""
    q = np.abs(p_local) - half
    use_x = q[:, 0] > q[:, 1]
    inside = (q[:, 0] <= 0) & (q[:, 1] <= 0)
    sd_in = np.maximum(q[:, 0], q[:, 1])
    outside = np.hypot(np.maximum(q[:, 0], 0), np.maximum(q[:, 1], 0))
    sd = np.where(inside, sd_in, outside)
    n = np.zeros_like(p_local)
    n[use_x, 0] = np.sign(p_local[use_x, 0])
    n[~use_x, 1] = np.sign(p_local[~use_x, 1])
    return sd, n


def _outermost(sd: np.ndarray, along: np.ndarray, edge: np.ndarray, bin_m: float) -> np.ndarray:
    """Indices of the outermost point (largest sd) in each bin of ``bin_m`` along each edge."""
    if len(sd) == 0:
        return np.zeros(0, dtype=np.intp)
    key = edge.astype(np.int64) * 1_000_000 + np.floor(along / bin_m).astype(np.int64)
    order = np.lexsort((-sd, key))
    first = np.ones(len(order), dtype=bool)
    first[1:] = key[order[1:]] != key[order[:-1]]
    return order[first]


def align_edges_2d(
    points_world: np.ndarray,
    model: StaticModel,
    *,
    z_tol_m: float = 0.02,
    reach_m: float = 0.35,
    bin_m: float = 0.02,
    corner_m: float = 0.04,
    gates_m: tuple[float, ...] = (0.30, 0.20, 0.12, 0.08, 0.05, 0.03) + (0.02,) * 8,
    min_points: int = 20,
) -> tuple[np.ndarray, int, str]:
    """In-plane correction (4, 4: x, y, yaw) that puts the outline of the points seen on each
    box top onto the box's edges (point-to-line, Gauss-Newton).

    Per iteration, each top point is assigned to its nearest edge; along each edge, in bins of
    ``bin_m``, the outermost point is the edge's sample (interior outlines, e.g. an arm's
    shadow, are never outermost unless they hide the edge, and then they fail the gate), bins
    within ``corner_m`` of a corner are skipped (ambiguous edge). Needs height, roll and pitch
    already right (the floor fixes them). Returns (correction, edge samples used, note)."""
    groups = []
    for top_z, c, half, yaw in model.tops:
        near = np.abs(points_world[:, 2] - top_z) < z_tol_m
        cy, sy = math.cos(yaw), math.sin(yaw)
        rot = np.array([[cy, -sy], [sy, cy]])
        loc = (points_world[near, :2] - c) @ rot
        inside = np.all(np.abs(loc) <= half + reach_m, axis=1)
        if inside.sum() >= min_points:
            groups.append((points_world[near][inside, :2], c, half, rot))
    if not groups:
        return np.eye(4), 0, "no box top in view: x, y, yaw left to ICP"
    centre = np.concatenate([g[0] for g in groups]).mean(axis=0)
    theta, t = 0.0, np.zeros(2)
    used = 0
    for gate in gates_m:
        rows, res = [], []
        ct, st = math.cos(theta), math.sin(theta)
        r2 = np.array([[ct, -st], [st, ct]])
        for pts, c, half, rot in groups:
            q = (pts - centre) @ r2.T + centre + t
            loc = (q - c) @ rot
            sd, n_loc = _rect_signed_distance(loc, half)
            use_x = n_loc[:, 0] != 0
            edge = np.where(use_x, np.where(n_loc[:, 0] > 0, 0, 1), np.where(n_loc[:, 1] > 0, 2, 3))
            along = np.where(use_x, loc[:, 1], loc[:, 0])
            extent = np.where(use_x, half[1], half[0])
            ok = (np.abs(sd) < gate) & (np.abs(along) < extent - corner_m)
            idx = np.flatnonzero(ok)
            pick = idx[_outermost(sd[idx], along[idx], edge[idx], bin_m)]
            n = n_loc[pick] @ rot.T  # world
            lever = q[pick] - centre - t
            # d sd / d(theta, tx, ty) = n . (perp(lever), 1, 1), perp(v) = (-v_y, v_x)
            rows.append(np.stack([-n[:, 0] * lever[:, 1] + n[:, 1] * lever[:, 0], n[:, 0], n[:, 1]], axis=1))
            res.append(sd[pick])
        a, b = np.concatenate(rows), np.concatenate(res)
        used = len(b)
        if used < min_points:
            return np.eye(4), used, "too few outline points on the box tops"
        w = 1.0 / np.maximum(1.0, np.abs(b) / (gate / 3))  # Huber-like: corners, shadows
        step, *_ = np.linalg.lstsq(a * w[:, None], -b * w, rcond=None)
        theta += float(step[0])
        t = t + step[1:]
    ct, st = math.cos(theta), math.sin(theta)
    out = np.eye(4)
    out[:2, :2] = [[ct, -st], [st, ct]]
    out[:2, 3] = centre + t - out[:2, :2] @ centre
    return out, used, ""


def _rigid(omega: np.ndarray, t: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(4, 4) rotation by the rotation vector omega about centre, then translation t."""
    ang = float(np.linalg.norm(omega))
    rot = np.eye(3)
    if ang > 0:
        k = omega / ang
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rot = np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * kx @ kx
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = centre - rot @ centre + t
    return out


def align_surfaces(
    points_world: np.ndarray,
    model: StaticModel,
    *,
    start: np.ndarray | None = None,
    gates_m: tuple[float, ...] = (0.30, 0.20, 0.12, 0.08, 0.05, 0.03, 0.03, 0.03),
    iterations: int = 3,
) -> np.ndarray:
    """Point-to-plane ICP restricted to height, roll and pitch (4, 4 correction).

    The static scene seen from above is mostly horizontal planes, along which any x, y or yaw
    slides for free: a 6-DoF point-to-plane ICP lets unmodelled points (moving arms) drag those
    directions far (measured: 22° off from a perfect start on a sweep with the arms moving).
    So this stage solves only the three well-observed directions, by Gauss-Newton on the
    nearest model point's plane with Tukey weights, shrinking the correspondence gate; x, y
    and yaw come from :func:`align_edges_2d`."""
    current = np.eye(4) if start is None else start.copy()
    centre = points_world.mean(axis=0)
    for gate in gates_m:
        for _ in range(iterations):
            p = transform(points_world, current)
            d, i = model.tree.query(p, distance_upper_bound=gate, workers=-1)
            ok = np.isfinite(d)
            if ok.sum() < 50:
                return current
            pp, q, n = p[ok], model.points[i[ok]], model.normals[i[ok]]
            r = np.einsum("ij,ij->i", pp - q, n)
            w = np.clip(1.0 - (r / gate) ** 2, 0.0, None) ** 2  # Tukey
            lever = pp - centre
            cross = np.cross(lever, n)  # d r / d omega
            jac = np.stack([cross[:, 0], cross[:, 1], n[:, 2]], axis=1)
            sw = np.sqrt(w)
            step, *_ = np.linalg.lstsq(jac * sw[:, None], -r * sw, rcond=None)
            centre_now = current[:3, :3] @ centre + current[:3, 3]
            current = _rigid(np.array([step[0], step[1], 0.0]), np.array([0.0, 0.0, step[2]]), centre_now) @ current
            if np.abs(step).max() < 1e-6:
                break
    return current


def auto_method(world_from_sensor: np.ndarray, *, straight_down_deg: float = 20.0) -> str:
    """``constrained`` for a sensor looking (nearly) straight down, whose view of the static
    scene is horizontal planes only (x, y, yaw then come from the table edges); ``open3d``
    otherwise, where the vertical faces it sees pin every direction."""
    axis_z = float(world_from_sensor[2, 2])  # world z of the optical axis: -1 = straight down
    off_vertical_deg = math.degrees(math.acos(max(-1.0, min(1.0, -axis_z))))
    return "constrained" if off_vertical_deg <= straight_down_deg else "open3d"


def register_to_model(
    sensor: str,
    points_world: np.ndarray,
    world_from_sensor_initial: np.ndarray,
    model: StaticModel,
    *,
    method: str = "auto",
    schedule: tuple[tuple[float, float, int], ...] = DEFAULT_SCHEDULE,
    min_fitness: float = 0.3,
    max_translation_m: float = 0.5,
    max_rotation_deg: float = 15.0,
    edges: bool | None = None,
    max_points: int = 15000,
    hybrid_gate_m: float = 0.15,
) -> Registration:
    """Register a sensor's world cloud (computed with its initial pose) to the static model.

    ``constrained`` (default): :func:`align_surfaces` (height, roll, pitch) then
    :func:`align_edges_2d` (x, y, yaw on the table edges), then the surfaces once more.
    ``open3d``: Open3D's 6-DoF point-to-plane ``registration_icp`` coarse to fine over
    ``schedule`` with a Tukey kernel, then the edge alignment (kept for comparison: it drifts
    along the floor when unmodelled things move in the cloud).
    The correction is rejected (``accepted`` False, initial pose kept) when too few points
    match or it is implausibly large."""
    identity = np.eye(4)
    if edges is None:
        edges = method == "constrained" or (method == "auto" and auto_method(world_from_sensor_initial) == "constrained")
    if len(points_world) < 100:
        return Registration(sensor, identity, world_from_sensor_initial.copy(), 0.0, 0.0, len(points_world), False, "too few points", world_from_sensor_initial.copy())
    rng = np.random.default_rng(0)
    sub, _, _ = voxel_downsample(points_world, schedule[-1][0])
    if len(sub) > max_points:
        sub = sub[rng.choice(len(sub), max_points, replace=False)]
    note = ""
    if method == "auto":
        method = auto_method(world_from_sensor_initial)
    if method == "constrained":
        current = align_surfaces(sub, model)
        if edges:
            planar, _n_edge, note = align_edges_2d(transform(points_world, current), model)
            current = align_surfaces(sub, model, start=planar @ current, gates_m=(0.03, 0.03))
    elif method in ("open3d", "hybrid"):
        lo = points_world.min(axis=0) - 0.6
        hi = points_world.max(axis=0) + 0.6
        tgt = model.crop(lo, hi)
        current = np.eye(4)
        levels = schedule
        if method == "hybrid":
            current = align_surfaces(sub, model)
            levels = tuple(lv for lv in schedule if lv[1] <= hybrid_gate_m)
        for voxel_m, dist_m, iters in levels:
            level, _, _ = voxel_downsample(points_world, voxel_m)
            if len(level) > max_points:
                level = level[rng.choice(len(level), max_points, replace=False)]
            est = o3d.pipelines.registration.TransformationEstimationPointToPlane(o3d.pipelines.registration.TukeyLoss(k=dist_m / 2))
            result = o3d.pipelines.registration.registration_icp(
                _pcd(level), tgt, dist_m, current, est,
                o3d.pipelines.registration.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iters),
            )
            current = np.asarray(result.transformation).copy()
        if edges:
            planar, _n_edge, note = align_edges_2d(transform(points_world, current), model)
            current = planar @ current
    else:
        raise ValueError(f"method must be constrained, open3d or hybrid, got {method!r}")
    fitness, rmse = _point_to_plane_fit(transform(sub, current), model, schedule[-1][1])
    n_src = len(sub)
    moved = current[:3, :3] @ world_from_sensor_initial[:3, 3] + current[:3, 3]
    t = float(np.linalg.norm(moved - world_from_sensor_initial[:3, 3]))
    rot = rotation_angle_deg(current[:3, :3])
    reason = ""
    if fitness < min_fitness:
        reason = f"fitness {fitness:.3f} < {min_fitness}"
    elif t > max_translation_m or rot > max_rotation_deg:
        reason = f"refinement {t:.3f} m / {rot:.2f} deg beyond the plausible {max_translation_m} m / {max_rotation_deg} deg"
    if not reason and note:
        log.info("%s: %s", sensor, note)
    if reason:
        log.warning("%s: registration rejected: %s", sensor, reason)
        return Registration(sensor, current, world_from_sensor_initial.copy(), fitness, rmse, n_src, False, reason, world_from_sensor_initial.copy())
    return Registration(sensor, current, current @ world_from_sensor_initial, fitness, rmse, n_src, True, "", world_from_sensor_initial.copy())


def _point_to_plane_fit(points: np.ndarray, model: StaticModel, max_dist_m: float, max_points: int = 20000) -> tuple[float, float]:
    """(fitness, point-to-plane inlier RMSE) of points against the model (a seeded subsample
    of at most max_points)."""
    if len(points) == 0:
        return 0.0, 0.0
    if len(points) > max_points:
        points = points[np.random.default_rng(0).choice(len(points), max_points, replace=False)]
    d, i = model.tree.query(points, distance_upper_bound=max_dist_m)
    ok = np.isfinite(d)
    if not ok.any():
        return 0.0, 0.0
    r = np.einsum("ij,ij->i", points[ok] - model.points[i[ok]], model.normals[i[ok]])
    return float(ok.mean()), float(np.sqrt(np.mean(r * r)))


def perturb_pose(world_from_sensor: np.ndarray, rng: np.random.Generator, *, translation_m: float = 0.05, rotation_deg: float = 3.0) -> np.ndarray:
    """The pose rotated by ``rotation_deg`` about a random axis through the sensor's origin
    and moved ``translation_m`` in a random direction (the benchmark's calibration error)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    ang = math.radians(rotation_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + math.sin(ang) * k + (1 - math.cos(ang)) * k @ k
    out = world_from_sensor.copy()
    out[:3, :3] = rot @ world_from_sensor[:3, :3]
    out[:3, 3] = world_from_sensor[:3, 3] + translation_m * direction
    return out
