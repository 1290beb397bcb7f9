"""The straightforward reference: the same curtain geometry in plain Python loops, per ray, per
edge, the way the paper's planner was written (its ray-hull step took 130 ms on a Pi 4B).

Used by ``plcsafe bench planner`` as the baseline that the vectorised core is timed against
and checked with (same hull points, same margin, same grown-hull entry ranges to ~1e-6 m),
and by the tests as an independent implementation. Not for production: it is slow on purpose.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from scipy.spatial import ConvexHull

__all__ = ["project_xz", "hull_ccw", "entry_range", "plan_ranges", "naive_plan"]


def project_xz(points_world: Sequence[Sequence[float]], sensor_from_world: np.ndarray) -> list[tuple[float, float]]:
    """World points -> (x, z) in the sensor frame, one point at a time."""
    r = sensor_from_world.tolist()
    out = []
    for px, py, pz in points_world:
        x = r[0][0] * px + r[0][1] * py + r[0][2] * pz + r[0][3]
        z = r[2][0] * px + r[2][1] * py + r[2][2] * pz + r[2][3]
        out.append((x, z))
    return out


def hull_ccw(points_xz: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Counter-clockwise hull vertices (Qhull, as the paper)."""
    hull = ConvexHull(np.array(points_xz))
    return [points_xz[i] for i in hull.vertices]


def entry_range(dx: float, dz: float, hull: list[tuple[float, float]], margin: float) -> float:
    """Nearest entry of the ray t·(dx, dz) into the hull grown by margin, inf on a miss."""
    best = math.inf
    n = len(hull)
    for i in range(n):
        ax, az = hull[i]
        bx, bz = hull[(i + 1) % n]
        ex, ez = bx - ax, bz - az
        length = math.hypot(ex, ez)
        ux, uz = ex / length, ez / length
        nx, nz = uz, -ux  # outward normal of a ccw edge
        # offset edge: the points a + m·n + s·u, 0 <= s <= length
        sx, sz = ax + margin * nx, az + margin * nz
        nd = nx * dx + nz * dz
        h = nx * sx + nz * sz
        if nd < 0.0 and h < 0.0:
            t = h / nd
            s = ux * (t * dx - sx) + uz * (t * dz - sz)
            if 0.0 <= s <= length and t < best:
                best = t
        # circle of radius m around vertex a
        if margin > 0.0:
            b = dx * ax + dz * az
            disc = b * b - (ax * ax + az * az - margin * margin)
            if disc >= 0.0 and b > 0.0:
                t = b - math.sqrt(disc)
                if t < best:
                    best = t
    return best


def plan_ranges(
    dirs_xz: Sequence[Sequence[float]],
    hulls: Sequence[list[tuple[float, float]] | None],
    margins: Sequence[float],
    fallback: Sequence[float],
    max_range_m: float,
) -> tuple[list[float], list[int]]:
    """Ranges and owners per column: the nearest entry over all hulls, else the fallback."""
    ranges, owners = [], []
    for c, (dx, dz) in enumerate(dirs_xz):
        best, owner = math.inf, -1
        for i, hull in enumerate(hulls):
            if hull is None:
                continue
            t = entry_range(dx, dz, hull, margins[i])
            if t < best:
                best, owner = t, i
        ranges.append(min(best, max_range_m) if owner >= 0 else float(fallback[c]))
        owners.append(owner)
    return ranges, owners


def naive_plan(planner, joints, now_ns: int, target_capture_ns: int) -> tuple[list[float], list[int], list[float]]:
    """The whole pipeline the straightforward way, for the same planner and inputs:
    (raw ranges before the galvo stage, owners, margins). Kinematics, the speed bound and the
    hull are the same library calls as the core; projection, prediction and the ray cast are
    Python loops. Joints must be valid and fresh (the bench feeds only such)."""
    from common.safety import protective_margin

    opts = planner.options
    sfw = planner.sensor.sensor_from_world
    hulls: list[list[tuple[float, float]] | None] = []
    margins: list[float] = []
    for robot in planner.robots:
        sample = joints[robot.robot_id]
        model = robot.model
        q = model.check_joints(sample.names, sample.position_rad)
        dt_s = (target_capture_ns - sample.stamp_ns) * 1e-9
        q_pred = [
            min(max(qi + vi * dt_s, lo), hi)
            for qi, vi, lo, hi in zip(q.tolist(), list(sample.velocity_rad_s), model.lower_rad.tolist(), model.upper_rad.tolist())
        ]
        points = model.collision_points_in_world(np.array(q_pred), robot.world_from_base).tolist()
        xz = project_xz(points, sfw)
        hulls.append(hull_ccw(xz))
        speed = 0.0 if opts.fixed_margin_m is not None else model.point_velocity_bound_mps(np.array(q_pred), np.asarray(sample.velocity_rad_s))
        margins.append(
            protective_margin(
                robot.times,
                human_speed_mps=opts.human_speed_mps,
                robot_speed_mps=speed,
                intrusion_allowance_m=opts.intrusion_allowance_m,
                position_uncertainty_m=opts.position_uncertainty_m,
                sampling_error_m=model.sampling_error_m,
                fixed_margin_m=opts.fixed_margin_m,
            ).total_m
        )
    ranges, owners = plan_ranges(planner.sensor.column_dirs_xz.tolist(), hulls, margins, planner.fallback_ranges_m.tolist(), planner.sensor.max_range_m)
    return ranges, owners, margins
