"""Sensor-to-sensor registration, and its combination with the registration to the static model.

Where two sensors' swept clouds overlap (the paper registered its sensors' clouds to each
other), ICP of one onto the other gives their relative pose; the static model gives each
sensor's absolute pose (``register.register_to_model``). Both are constraints on the same
unknowns, the world-frame corrections ``X_s`` of the calibrated poses
(``world_from_sensor_refined = X_s · world_from_sensor_calibrated``):

- model, sensor s: ``X_s ≈ M_s`` (its registration to the static model);
- pair (i, j): ``X_i ≈ X_j · C_ij``, where ``C_ij`` moves sensor i's cloud, taken to world
  through its calibrated pose, onto sensor j's, also through its calibrated pose.

Each constraint carries the 6×6 information matrix of its point-to-plane residuals at the
solution, ``Σ J^T J / rmse²`` with ``J = [p × n, n]`` (rotation about the world origin, then
translation), so a constraint weighs what it pins: an overlap of floor and table tops pins
height, roll and pitch and says nothing about x, y, yaw; the model's vertical faces pin
those. :func:`combine` minimises the weighted sum of squared residuals over every sensor at
once (a small pose graph whose one fixed node is the static model), by Gauss-Newton on left
perturbations ``X ← exp(δ) X``, ``δ = (ω, t)``. Pure numpy/Open3D, never imports zenoh.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from common.pose import rotation_angle_deg
from services.reconstructor.core import transform, voxel_downsample

# Correspondence gates (m) of the Gauss-Newton iterations, coarse to fine: the clouds start
# from the relative pose their model registrations give, a few mm off, or from the calibrated
# poses, a few cm.
PAIR_GATES_M: tuple[float, ...] = (0.15, 0.10, 0.06, 0.04, 0.03) + (0.02,) * 6  # from the calibrated poses
PAIR_FINE_GATES_M: tuple[float, ...] = (0.04, 0.03) + (0.02,) * 6  # from the model registrations
PAIR_VOXEL_M = 0.02  # both clouds are thinned to this before registration
# An information eigenvalue below this share of the largest pins nothing. Measured on the 4-PLC
# testbed (plcsafe bench recon --cell testbed-4plc, full resolution, seed 1), whose overlaps
# are floor patches: with no such share the pairs slid 93-307 mm off, at 1e-3 two of three
# 72-106 mm; at 2e-2 each pins height, roll and pitch only, 2.1-12 mm off.
DEGENERATE = 2e-2


def to_vec(correction: np.ndarray) -> np.ndarray:
    """(6,) (rotation vector, translation) of a (4, 4) correction."""
    return np.concatenate([Rotation.from_matrix(correction[:3, :3]).as_rotvec(), correction[:3, 3]])


def from_vec(v: np.ndarray) -> np.ndarray:
    """(4, 4) correction of a (6,) (rotation vector, translation)."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(v[:3]).as_matrix()
    out[:3, 3] = v[3:]
    return out


def information(points: np.ndarray, normals: np.ndarray, residuals: np.ndarray) -> np.ndarray:
    """(6, 6) information of point-to-plane residuals of points (K, 3) on planes with normals
    (K, 3), for a left perturbation (ω, t) about the world origin: Σ J^T J / rmse²."""
    if len(points) == 0:
        return np.zeros((6, 6))
    jac = np.concatenate([np.cross(points, normals), normals], axis=1)
    var = max(float(np.mean(residuals * residuals)), 1e-6**2)
    return jac.T @ jac / var


def model_information(points_world: np.ndarray, model, max_dist_m: float = 0.05, max_points: int = 20000) -> np.ndarray:
    """Information of a registered cloud against the static model (``register.StaticModel``)."""
    if len(points_world) > max_points:
        points_world = points_world[np.random.default_rng(0).choice(len(points_world), max_points, replace=False)]
    d, i = model.tree.query(points_world, distance_upper_bound=max_dist_m)
    ok = np.isfinite(d)
    p, q, n = points_world[ok], model.points[i[ok]], model.normals[i[ok]]
    return information(p, n, np.einsum("ij,ij->i", p - q, n))


@dataclass(frozen=True)
class PairRegistration:
    """ICP of one sensor's cloud onto another's (both through their calibrated poses)."""

    source: str
    target: str
    correction: np.ndarray  # (4, 4) C: moves the source's calibrated-frame cloud onto the target's
    fitness: float  # share of the source's overlap points whose nearest target plane lies within the finest gate
    rmse_m: float  # point-to-plane inlier RMSE
    overlap: float  # share of the source's points within overlap_m of the target before ICP
    n_points: int  # source points in the overlap
    information: np.ndarray  # (6, 6)
    accepted: bool
    reason: str = ""
    pinned: int = 0  # of the 6 directions (rotation, translation), how many the overlap pins
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) of the overlap, world through the target's calibrated pose

    def disagreement(self, x_source: np.ndarray, x_target: np.ndarray) -> tuple[float, float]:
        """(m, deg): how far the corrections x_source, x_target (4, 4) leave this pair's
        registration, along the directions it pins: the displacement of the overlap's centre
        and the rotation angle of the residual log(X_t C X_s⁻¹) projected on them."""
        e = to_vec(x_target @ self.correction @ np.linalg.inv(x_source))
        e = np.linalg.pinv(self.information, rcond=1e-9) @ self.information @ e
        r = from_vec(e)
        return float(np.linalg.norm(transform(self.centre[None], r)[0] - self.centre)), rotation_angle_deg(r[:3, :3])

    @property
    def translation_m(self) -> float:
        return float(np.linalg.norm(self.correction[:3, 3]))

    @property
    def rotation_deg(self) -> float:
        return rotation_angle_deg(self.correction[:3, :3])

    def summary(self) -> dict:
        return {"source": self.source, "target": self.target, "accepted": self.accepted, "reason": self.reason, "overlap": round(self.overlap, 4),
                "n_points": self.n_points, "fitness": round(self.fitness, 4), "rmse_m": round(self.rmse_m, 5), "directions_pinned": self.pinned}


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def truncated(h: np.ndarray, share: float = DEGENERATE) -> tuple[np.ndarray, np.ndarray]:
    """(H with its eigen-directions below ``share`` of the largest eigenvalue removed, the
    projector onto the directions kept)."""
    w, v = np.linalg.eigh(h)
    keep = w > share * max(float(w.max()), 1e-12)
    vk = v[:, keep]
    return (vk * w[keep]) @ vk.T, vk @ vk.T


def register_pair(
    source: str,
    target: str,
    source_world: np.ndarray,
    target_world: np.ndarray,
    *,
    init: np.ndarray | None = None,
    overlap_m: float = 0.10,
    min_overlap: float = 0.05,
    min_points: int = 300,
    min_fitness: float = 0.5,
    max_translation_m: float = 0.3,
    max_rotation_deg: float = 10.0,
    gates_m: tuple[float, ...] | None = None,
    voxel_m: float = PAIR_VOXEL_M,
    max_points: int = 15000,
) -> PairRegistration:
    """Register the source cloud (N, 3) onto the target (M, 3), both in world through their
    calibrated poses, starting from ``init`` (default identity).

    Gate: before ICP, at least ``min_points`` and ``min_overlap`` of the source's points lie
    within ``overlap_m`` of the target (after ``init``); only the source points near the target
    take part. Point-to-plane Gauss-Newton (target normals estimated by Open3D from the target
    cloud, Tukey weights, a shrinking correspondence gate) that moves only along the
    directions the overlap pins: an overlap of floor and table tops says nothing about x, y
    and yaw, and an unconstrained ICP slides there (0.09-0.39 m on the 4-PLC testbed: ``DEGENERATE``),
    so directions whose information is below ``DEGENERATE`` of the largest stay at ``init``
    and carry no information into :func:`combine`. Accepted with a fitness (within the finest
    gate) of at least ``min_fitness`` and a plausible change from ``init``."""
    if gates_m is None:
        gates_m = PAIR_GATES_M if init is None else PAIR_FINE_GATES_M
    init = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
    none = np.zeros((6, 6))

    def rejected(reason: str, corr: np.ndarray = init, fitness: float = 0.0, rmse: float = 0.0, overlap: float = 0.0, n: int = 0) -> PairRegistration:
        return PairRegistration(source, target, corr, fitness, rmse, overlap, n, none, False, reason, 0, np.zeros(3))

    if len(source_world) < min_points or len(target_world) < min_points:
        return rejected("too few points")
    src, _, _ = voxel_downsample(transform(source_world, init), voxel_m)
    tgt, _, _ = voxel_downsample(np.asarray(target_world, dtype=np.float64), voxel_m)
    tree = cKDTree(tgt)
    d, _ = tree.query(src, distance_upper_bound=overlap_m)
    overlap = float(np.isfinite(d).mean()) if len(src) else 0.0
    d, _ = tree.query(src, distance_upper_bound=max(gates_m[0], overlap_m))
    src = src[np.isfinite(d)]  # the source's part near the target (in init's alignment)
    if len(src) < min_points or overlap < min_overlap:
        return rejected(f"overlap {overlap:.1%} of the source within {overlap_m} m of the target, {len(src)} points (need {min_overlap:.0%}, {min_points})", overlap=overlap, n=len(src))
    if len(src) > max_points:
        src = src[np.random.default_rng(0).choice(len(src), max_points, replace=False)]
    d, _ = cKDTree(src).query(tgt, distance_upper_bound=max(gates_m[0], overlap_m) + 3 * voxel_m)
    tgt = tgt[np.isfinite(d)]  # and the target's part near it (its normals are all the ICP needs)
    tree = cKDTree(tgt)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel_m, max_nn=30))
    normals = np.asarray(pc.normals)
    centre = src.mean(axis=0)
    delta = np.eye(4)  # the change from init, applied to the init-aligned source
    for gate in gates_m:
        for _ in range(3):
            p = transform(src, delta)
            d, i = tree.query(p, distance_upper_bound=gate)
            ok = np.isfinite(d)
            if ok.sum() < min_points / 2:
                break
            pp, n = p[ok], normals[i[ok]]
            r = np.einsum("ij,ij->i", pp - tgt[i[ok]], n)
            w = np.clip(1.0 - (r / gate) ** 2, 0.0, None) ** 2  # Tukey
            c_now = delta[:3, :3] @ centre + delta[:3, 3]
            jac = np.concatenate([np.cross(pp - c_now, n), n], axis=1)  # (ω, t) about the centre
            h = (jac * w[:, None]).T @ jac
            h_kept, proj = truncated(h)
            step = -np.linalg.pinv(h_kept) @ (jac.T @ (w * r))
            step = proj @ step
            rot = from_vec(np.concatenate([step[:3], np.zeros(3)]))
            move = np.eye(4)
            move[:3, :3] = rot[:3, :3]
            move[:3, 3] = c_now - rot[:3, :3] @ c_now + step[3:]
            delta = move @ delta
            if np.abs(step).max() < 1e-7:
                break
    # fitness, rmse and information: inliers are the source points with a target point within
    # 3 voxels whose plane lies within the finest gate (a neighbour-distance gate alone would
    # count the target's point spacing: ~4 cm at 5 m from a 1/4-resolution camera)
    p = transform(src, delta)
    d, i = tree.query(p, distance_upper_bound=max(gates_m[-1], 3 * voxel_m))
    near = np.isfinite(d)
    r_all = np.einsum("ij,ij->i", p[near] - tgt[i[near]], normals[i[near]])
    inlier = np.abs(r_all) <= gates_m[-1]
    fitness = float(inlier.sum() / len(p))
    pp, n, r = p[near][inlier], normals[i[near][inlier]], r_all[inlier]
    rmse = float(np.sqrt(np.mean(r * r))) if len(r) else 0.0
    current = delta @ init
    c_now = delta[:3, :3] @ centre + delta[:3, 3]
    shift = float(np.linalg.norm(c_now - centre))
    rot_deg = rotation_angle_deg(delta[:3, :3])
    if fitness < min_fitness:
        return rejected(f"fitness {fitness:.3f} < {min_fitness}", current, fitness, rmse, overlap, len(src))
    if shift > max_translation_m or rot_deg > max_rotation_deg:
        return rejected(f"change from the start {shift:.3f} m / {rot_deg:.2f} deg beyond the plausible {max_translation_m} m / {max_rotation_deg} deg", current, fitness, rmse, overlap, len(src))
    # information about the centre, degenerate directions removed, then about the world origin
    jac = np.concatenate([np.cross(pp - c_now, n), n], axis=1)
    h_c, proj = truncated(jac.T @ jac / max(rmse * rmse, 1e-12))
    a = np.eye(6)
    a[3:, :3] = -_skew(c_now)  # (ω, t about the centre) = A (ω, t about the origin)
    return PairRegistration(source, target, current, fitness, rmse, overlap, len(src), a.T @ h_c @ a, True, "", int(round(np.trace(proj))), centre)


@dataclass(frozen=True)
class ModelConstraint:
    """A sensor's registration to the static model as a constraint: X_s ≈ correction."""

    correction: np.ndarray  # (4, 4) M_s, relative to the calibrated pose
    information: np.ndarray  # (6, 6)
    fitness: float


def combine(
    sensors: list[str],
    model: dict[str, ModelConstraint],
    pairs: list[PairRegistration],
    *,
    iterations: int = 10,
    prior: float = 1e-9,
    consistency_m: float = 0.01,
    consistency_deg: float = 0.2,
) -> tuple[dict[str, np.ndarray], dict[tuple[str, str], str]]:
    """The corrections X_s (4, 4) minimising Σ_s |log(M_s X_s⁻¹)|²_{H_s} + Σ_ij |log(X_j C_ij X_i⁻¹)|²_{H_ij}
    over the sensors that some constraint reaches (see the module docstring), and the accepted
    pairs left out, with why.

    A pair whose two sensors both have a model registration must agree with them: where the
    two model registrations leave it more than ``consistency_m`` (at the overlap's centre) or
    ``consistency_deg`` off along the directions it pins, it is left out (the static model is
    exact, a pair's overlap is a patch of floor and table seen from two sides, and the
    information matrices of both are optimistic: a disagreeing pair would pull a good
    registration off). A weak prior (``prior`` × the largest information's trace) keeps
    directions no constraint pins at the calibrated pose. Starts from the model corrections
    (identity where none)."""
    used, excluded = [], {}
    for p in pairs:
        if not p.accepted:
            continue
        if p.source in model and p.target in model:
            dm, dd = p.disagreement(model[p.source].correction, model[p.target].correction)
            if dm > consistency_m or dd > consistency_deg:
                excluded[(p.source, p.target)] = f"disagrees with the model registrations by {dm * 1e3:.1f} mm / {dd:.3f} deg (> {consistency_m * 1e3:.0f} mm / {consistency_deg} deg)"
                continue
        used.append(p)
    reached = set(model) | {p.source for p in used} | {p.target for p in used}
    ids = [s for s in sensors if s in reached]
    if not ids:
        return {}, excluded
    index = {s: k for k, s in enumerate(ids)}
    scale = max([np.trace(c.information) for c in model.values()] + [np.trace(p.information) for p in used] + [1.0])
    x = {s: model[s].correction.copy() if s in model else np.eye(4) for s in ids}
    n = 6 * len(ids)
    for _ in range(iterations):
        h = np.eye(n) * prior * scale
        g = np.zeros(n)
        for s in ids:  # the prior: δ ≈ -log(X_s) (stay at the calibrated pose where nothing pins)
            k = 6 * index[s]
            g[k:k + 6] += prior * scale * -to_vec(x[s])
        for s, c in model.items():
            if s not in index:
                continue
            k = 6 * index[s]
            e = to_vec(c.correction @ np.linalg.inv(x[s]))  # residual after δ: e - δ
            h[k:k + 6, k:k + 6] += c.information
            g[k:k + 6] += c.information @ e
        for p in used:
            a, b = 6 * index[p.source], 6 * index[p.target]
            e = to_vec(x[p.target] @ p.correction @ np.linalg.inv(x[p.source]))  # after δ: e + δ_j - δ_i
            w = p.information
            h[a:a + 6, a:a + 6] += w
            h[b:b + 6, b:b + 6] += w
            h[a:a + 6, b:b + 6] -= w
            h[b:b + 6, a:a + 6] -= w
            g[a:a + 6] += w @ e
            g[b:b + 6] -= w @ e
        step = np.linalg.solve(h, g)
        for s in ids:
            k = 6 * index[s]
            x[s] = from_vec(step[k:k + 6]) @ x[s]
        if np.abs(step).max() < 1e-9:
            break
    return x, excluded
