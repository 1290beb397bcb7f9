"""Robot poses for an eye-on-base calibration: where the flange's tag faces the camera.

Joint vectors are sampled uniformly within the robot's limits (wrist joints 4 and 6 within
±180°, the rest of their travel only repeats a pose); a sample is kept when, seen from the
camera's *nominal* pose (the one typed into the cell file: only the views are planned with
it, the solution never uses it) the tag's whole plate is in the image with a margin, faces
the camera within ``max_angle_deg``, stays clear of the floor and the cell's static boxes and
of every robot (its own included), and no robot stands between it and the camera. From the
kept samples N are chosen by farthest-point selection over tag position and orientation, so
the set spreads over the reachable space: a hand-eye solution is only as good as the spread of
its rotations. Same inputs and seed, same poses.

Pure numpy and the robot model; never imports zenoh, a service or OpenCV.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from common.config import StaticSection
from common.robot import RobotModel

SEGMENT_SAMPLES = 24  # points along each camera-to-plate line checked against the robots
PLATE_CLEARANCE_M = 0.02  # the plate keeps this far from every robot ...
HUB_RADIUS_M = 0.06  # ... but within this of its centre, where it is fixed to the flange's tool stub
STATIC_CLEARANCE_M = 0.05  # ... and this far from the floor and the static boxes


@dataclass(frozen=True, eq=False)
class Obstacle:
    """A robot that stays put during the calibration: model, joints q (n,), world_from_base (4, 4)."""

    model: RobotModel
    q: np.ndarray
    world_from_base: np.ndarray


@dataclass(frozen=True, eq=False)
class ViewPlan:
    """What the planner needs to know about the view: the camera's nominal world_from_camera
    (4, 4), its K (3, 3) and size, and the tag plate (its nominal flange_from_tag (4, 4) and
    half side in m)."""

    world_from_camera: np.ndarray
    K: np.ndarray
    width: int
    height: int
    flange_from_tag: np.ndarray
    plate_half_m: float
    frame: str = "tool0"


def _plate_points(half: float) -> np.ndarray:
    """(25, 3) a 5 x 5 grid over the plate, rim included, in the tag frame: a link that
    passes through the plate between its corners would otherwise go unseen."""
    g = np.linspace(-half, half, 5)
    return np.array([[x, y, 0.0] for x in g for y in g])


def _static_clear(points: np.ndarray, static: StaticSection) -> bool:
    if np.any(points[:, 2] < static.floor_z_m + STATIC_CLEARANCE_M):
        return False
    for box in static.boxes:
        local = (points - box.world_from_box[:3, 3]) @ box.world_from_box[:3, :3]
        if np.any(np.all(np.abs(local) < 0.5 * np.asarray(box.size_m) + STATIC_CLEARANCE_M, axis=1)):
            return False
    return True


def plan_poses(robot: RobotModel, world_from_base: np.ndarray, view: ViewPlan, n: int, *, obstacles: Sequence[Obstacle] = (),
               static: StaticSection | None = None, seed: int = 0, max_angle_deg: float = 50.0, margin_px: float = 8.0,
               candidates: int = 6000) -> np.ndarray:
    """(k, dof) joint vectors, k <= n (fewer when fewer samples qualify), spread over the
    reachable views of the tag; see the module docstring for what qualifies."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    lo = np.maximum(robot.lower_rad, -math.pi)
    hi = np.minimum(robot.upper_rad, math.pi)
    lo[:3], hi[:3] = robot.lower_rad[:3], robot.upper_rad[:3]
    camera_from_world = np.linalg.inv(view.world_from_camera)
    cam_origin = view.world_from_camera[:3, 3]
    cos_max = math.cos(math.radians(max_angle_deg))
    plate = _plate_points(view.plate_half_m)
    clearance = np.where(np.linalg.norm(plate, axis=1) < HUB_RADIUS_M, 0.0, PLATE_CLEARANCE_M)
    corners_h = np.c_[plate, np.ones(len(plate))]
    fractions = np.linspace(0.0, 1.0, SEGMENT_SAMPLES, endpoint=False)
    kept_q, kept_f = [], []
    for _ in range(candidates):
        q = rng.uniform(lo, hi)
        world_from_tag = world_from_base @ robot.frame_in_base(q, view.frame) @ view.flange_from_tag
        centre = world_from_tag[:3, 3]
        to_cam = cam_origin - centre
        if world_from_tag[:3, 2] @ to_cam < cos_max * np.linalg.norm(to_cam):
            continue
        pts_world = (world_from_tag @ corners_h.T).T[:, :3]
        pts_cam = pts_world @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
        if np.any(pts_cam[:, 2] < 0.3):
            continue
        u = view.K[0, 0] * pts_cam[:, 0] / pts_cam[:, 2] + view.K[0, 2]
        v = view.K[1, 1] * pts_cam[:, 1] / pts_cam[:, 2] + view.K[1, 2]
        if np.any((u < margin_px) | (u > view.width - 1 - margin_px) | (v < margin_px) | (v > view.height - 1 - margin_px)):
            continue
        if static is not None and not _static_clear(pts_world, static):
            continue
        # lines of sight: from the camera to 3 cm short of each plate point
        ends = pts_world - 0.03 * (pts_world - cam_origin) / np.linalg.norm(pts_world - cam_origin, axis=1, keepdims=True)
        sight = (cam_origin + fractions[:, None, None] * (ends - cam_origin)[None]).reshape(-1, 3)
        own = robot.distance_to_surface(np.vstack([sight, pts_world]), q, world_from_base)
        if np.any(own[: len(sight)] <= 0.0) or np.any(own[len(sight):] <= clearance):
            continue
        if any(np.any(ob.model.distance_to_surface(np.vstack([sight, pts_world]), ob.q, ob.world_from_base) <= PLATE_CLEARANCE_M)
               for ob in obstacles):
            continue
        kept_q.append(q)
        kept_f.append(np.concatenate([centre / 0.2, world_from_tag[:3, :3].ravel()]))
    if not kept_q:
        return np.zeros((0, len(lo)))
    feats = np.array(kept_f)
    chosen = [int(np.argmin(np.linalg.norm(feats[:, :3] - feats[:, :3].mean(axis=0), axis=1)))]
    dist = np.linalg.norm(feats - feats[chosen[0]], axis=1)
    while len(chosen) < min(n, len(feats)):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(feats - feats[nxt], axis=1))
    return np.array([kept_q[i] for i in chosen])
