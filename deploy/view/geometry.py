"""What the view draws, as arrays: robots' collision primitives at their joints, a curtain as the
surface it lights, hits mapped to robots, colours by robot and by stop state.

Pure numpy over ``common`` models (frames and units in names: world is the cell frame, z up;
sensor is the PLC's frame, z along the optical axis, y down the image columns). Used by the
Rerun view (``deploy.view.log``) and by the report's stop pictures; never imports rerun or zenoh.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from common.robot import RobotModel
from common.sensor import SensorModel

# One colour per robot (in cell order), RGB 0-255: Okabe-Ito's colour-blind-safe set without its
# red-like vermilion, orange and pink, so that nothing but a stopped robot looks red.
ROBOT_RGB = ((0, 114, 178), (0, 158, 115), (86, 180, 233), (240, 228, 66), (120, 94, 240), (60, 60, 60))
STOPPED_RGB = (220, 20, 20)
UNOWNED_RGB = (150, 150, 150)  # a curtain column no robot owns (fallback), a hit no robot is near

# Arbiter states as a level for the time series (higher = more stopped).
STATE_LEVEL = {"RUNNING": 0.0, "STOPPING": 1.0, "STOPPED": 2.0}


def robot_rgb(index: int) -> tuple[int, int, int]:
    """The colour of the robot at this index of the cell's robots (cycling)."""
    return ROBOT_RGB[index % len(ROBOT_RGB)]


def state_rgb(base_rgb: tuple[int, int, int], state: str | None) -> tuple[int, int, int]:
    """A robot's colour as drawn: red once the arbiter has withdrawn its permit (STOPPING or
    STOPPED), its own otherwise."""
    return STOPPED_RGB if state in ("STOPPING", "STOPPED") else base_rgb


# --------------------------------------------------------------------------- robots


@dataclass(frozen=True)
class RobotPrimitives:
    """A robot's collision primitives in world at one joint state, by kind.

    cylinder_*: (C,) radii and full lengths along local z, centres (C, 3), rotations (C, 4)
    quaternions xyzw; sphere_*: (S,) radii, centres (S, 3); box_*: half sizes (B, 3), centres
    (B, 3), rotations (B, 4) xyzw. Metres."""

    cylinder_radii_m: np.ndarray
    cylinder_lengths_m: np.ndarray
    cylinder_centers_world: np.ndarray
    cylinder_quats_xyzw: np.ndarray
    cylinder_world_from_prim: np.ndarray  # (C, 4, 4), for renderers that want the axes
    sphere_radii_m: np.ndarray
    sphere_centers_world: np.ndarray
    box_half_sizes_m: np.ndarray
    box_centers_world: np.ndarray
    box_quats_xyzw: np.ndarray
    box_world_from_prim: np.ndarray  # (B, 4, 4)


def quats_xyzw(rotations: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) quaternions x, y, z, w (Rerun's order)."""
    return Rotation.from_matrix(rotations).as_quat() if len(rotations) else np.zeros((0, 4))


def robot_primitives(model: RobotModel, q_rad: np.ndarray, world_from_base: np.ndarray) -> RobotPrimitives:
    """The model's collision primitives in world at joints q_rad (n,) rad, base pose (4, 4)."""
    posed = model.primitive_poses_in_world(q_rad, world_from_base)
    cyl = [(p, T) for p, T in posed if p.kind == "cylinder"]
    sph = [(p, T) for p, T in posed if p.kind == "sphere"]
    box = [(p, T) for p, T in posed if p.kind == "box"]
    cyl_T = np.array([T for _, T in cyl]).reshape(-1, 4, 4)
    box_T = np.array([T for _, T in box]).reshape(-1, 4, 4)
    return RobotPrimitives(
        cylinder_radii_m=np.array([p.radius_m for p, _ in cyl], dtype=np.float64),
        cylinder_lengths_m=np.array([p.length_m for p, _ in cyl], dtype=np.float64),
        cylinder_centers_world=cyl_T[:, :3, 3].copy(),
        cylinder_quats_xyzw=quats_xyzw(cyl_T[:, :3, :3]),
        cylinder_world_from_prim=cyl_T,
        sphere_radii_m=np.array([p.radius_m for p, _ in sph], dtype=np.float64),
        sphere_centers_world=np.array([T[:3, 3] for _, T in sph]).reshape(-1, 3),
        box_half_sizes_m=np.array([np.asarray(p.size_m) / 2.0 for p, _ in box]).reshape(-1, 3),
        box_centers_world=box_T[:, :3, 3].copy(),
        box_quats_xyzw=quats_xyzw(box_T[:, :3, :3]),
        box_world_from_prim=box_T,
    )


# --------------------------------------------------------------------------- curtains


@dataclass(frozen=True)
class CurtainSurface:
    """The surface a curtain lights, as a triangle mesh in the sensor frame: per drawn column,
    the ruled segment from the top to the bottom imaged row (two vertices, top first), and two
    triangles between neighbouring drawn columns that are both lit and have the same owner.

    vertices_sensor (2M, 3) m; triangles (T, 3) vertex indices; columns (M,) the camera column of
    each pair; owners (M,) index into the curtain's robots, -1 none."""

    vertices_sensor: np.ndarray
    triangles: np.ndarray
    columns: np.ndarray
    owners: np.ndarray

    @property
    def vertex_owners(self) -> np.ndarray:
        """(2M,) the owner of each vertex."""
        return np.repeat(self.owners, 2)


def curtain_surface(sensor: SensorModel, ranges_m: np.ndarray, owners: np.ndarray, *, column_step: int = 4,
                    floor_z_m: float | None = None) -> CurtainSurface:
    """The lit surface of a curtain with per-column ranges_m (W,) (NaN = laser off) and owners
    (W,) int, drawn every column_step columns (and the last one). With floor_z_m, each segment
    ends where it meets the floor (world z = floor_z_m): below it the camera sees the floor, and
    the sheet lights nothing (a column wholly below is not drawn)."""
    ranges = np.asarray(ranges_m, dtype=np.float64)
    own = np.asarray(owners)
    if ranges.shape != (sensor.width,) or own.shape != (sensor.width,):
        raise ValueError(f"curtain_surface needs ranges_m and owners of shape ({sensor.width},), got {ranges.shape} and {own.shape}")
    if column_step < 1:
        raise ValueError(f"column_step must be >= 1, got {column_step}")
    cols = np.unique(np.r_[np.arange(0, sensor.width, column_step), sensor.width - 1])
    drawn = cols[np.isfinite(ranges[cols]) & (ranges[cols] > 0)]
    rows = np.tile([0, sensor.height - 1], len(drawn))
    vertices = sensor.pixel_points_sensor(rows, np.repeat(drawn, 2), ranges)
    if floor_z_m is not None:
        # height above the floor of each vertex: world z = row 2 of world_from_sensor applied
        wfs = sensor.world_from_sensor
        above = (vertices @ wfs[2, :3] + wfs[2, 3] - floor_z_m).reshape(-1, 2)
        keep = (above > 0).any(axis=1)
        drawn, vertices, above = drawn[keep], vertices.reshape(-1, 2, 3)[keep], above[keep]
        for end in (0, 1):  # move an end below the floor to where the segment meets it
            low = above[:, end] < 0
            f = above[low, end] / (above[low, end] - above[low, 1 - end])
            vertices[low, end] += f[:, None] * (vertices[low, 1 - end] - vertices[low, end])
        vertices = vertices.reshape(-1, 3)
    m = len(drawn)
    # neighbours are joined only when no lit column lies unlit between them and they share an owner:
    # an owner change is a jump from one robot's hull to another's (or to the fallback)
    k = np.arange(m - 1)
    gap_ok = (drawn[1:] - drawn[:-1]) <= column_step
    same = own[drawn[1:]] == own[drawn[:-1]]
    join = k[gap_ok & same]
    a, b = 2 * join, 2 * join + 2  # top vertices of the left and right column
    tris = np.concatenate([np.stack([a, a + 1, b], axis=1), np.stack([b, a + 1, b + 1], axis=1)]) if len(join) else np.zeros((0, 3), dtype=np.int64)
    return CurtainSurface(vertices, tris.astype(np.int64), drawn, own[drawn].astype(np.int64))


def curtain_vertex_colors(surface: CurtainSurface, curtain_robots: list[str], robot_index: dict[str, int],
                          states: dict[str, str]) -> np.ndarray:
    """(2M, 3) uint8: each vertex in its owner's colour, red while that robot is stopping or
    stopped, grey where no robot owns the column."""
    palette = np.array([state_rgb(robot_rgb(robot_index.get(r, i)), states.get(r)) for i, r in enumerate(curtain_robots)]
                       + [UNOWNED_RGB], dtype=np.uint8).reshape(-1, 3)
    idx = np.where(surface.vertex_owners >= 0, surface.vertex_owners, len(curtain_robots))
    return palette[idx]


def frustum_corners_sensor(sensor: SensorModel, depth_m: float) -> np.ndarray:
    """(4, 3) the image corners at depth_m in the sensor frame (top-left, top-right, bottom-right,
    bottom-left), for drawing the camera's field of view."""
    x0, x1 = (0 - sensor.cx) / sensor.fx, (sensor.width - 1 - sensor.cx) / sensor.fx
    y0, y1 = (0 - sensor.cy) / sensor.fy, (sensor.height - 1 - sensor.cy) / sensor.fy
    return depth_m * np.array([[x0, y0, 1.0], [x1, y0, 1.0], [x1, y1, 1.0], [x0, y1, 1.0]])


# --------------------------------------------------------------------------- hits


def map_hits(points_world: np.ndarray, models: dict[str, RobotModel], joints: dict[str, np.ndarray],
             bases: dict[str, np.ndarray], reach_m: float) -> np.ndarray:
    """(K,) index into ``list(models)`` of the robot each hit (K, 3) is mapped to: the robot
    whose collision geometry (at its latest joints) is nearest, when within reach_m; -1 when
    none is (or no robot's joints are known). The arbiter maps hits by a prism around each
    robot's hull (``services.stop_arbiter.core.Arbiter.threatened``), which the wire does not
    carry: this is the view's 3D reading of the same question."""
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    out = np.full(len(pts), -1, dtype=np.int64)
    if not len(pts):
        return out
    best = np.full(len(pts), math.inf)
    for i, (rid, model) in enumerate(models.items()):
        q = joints.get(rid)
        if q is None:
            continue
        d = model.distance_to_surface(pts, q, bases[rid])
        closer = (d < best) & (d <= reach_m)
        out[closer] = i
        best = np.where(closer, d, best)
    return out


# --------------------------------------------------------------------------- rates


class SeqRate:
    """Messages per second from (stamp, seq) pairs over a sliding window: counts what the
    publisher sent (its seq advanced), so a subscriber that decimates or drops still measures
    the publisher's rate."""

    def __init__(self, window_s: float = 1.0):
        self.window_ns = int(window_s * 1e9)
        self._seen: deque[tuple[int, int]] = deque()

    def add(self, stamp_ns: int, seq: int) -> float | None:
        """Take one message; returns the rate over the window (Hz), None until two are seen."""
        if self._seen and (seq < self._seen[-1][1] or stamp_ns < self._seen[-1][0]):
            self._seen.clear()  # the publisher restarted
        self._seen.append((stamp_ns, seq))
        while len(self._seen) > 2 and stamp_ns - self._seen[1][0] >= self.window_ns:
            self._seen.popleft()
        (t0, s0), (t1, s1) = self._seen[0], self._seen[-1]
        return (s1 - s0) / ((t1 - t0) / 1e9) if t1 > t0 else None
