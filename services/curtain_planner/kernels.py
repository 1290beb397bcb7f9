"""The planner's per-frame hot path, compiled with numba: kinematics, hulls, ray casts, galvo.

Each frame, for each guarded robot, :func:`robot_geometry` runs the kinematic chain (joint
placements and axes read from the robot's Pinocchio model once, by :class:`Chain`), puts
every collision sample in the sensor's x-z plane and bounds the speed of any sample; then
:func:`plan_curtain` takes the convex hull of each robot's extreme samples (Andrew's monotone
chain), casts every camera column's ray against the hulls grown by their margins (exact:
offset edges and vertex arcs), takes the nearest entry and its owner, fills the rest with the
fallback and runs the galvo stage (only ever lowering beam angles). The geometry is the one
``geometry.py`` (numpy, Qhull) and ``naive.py`` (pure Python) implement; the tests hold the
three to each other, and :class:`Chain` checks its kinematics against Pinocchio when built.

Why compiled: the same steps as numpy array code cost ~0.8 ms per frame, nearly all of it
per-call overhead of small arrays (a hull has ~20 vertices, a frame 512 columns); as loops
compiled once (``cache=True``: on disk after the first run) they cost a few tens of µs.

Never imports zenoh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from common.robot import RobotModel

__all__ = ["Chain", "predict_joints", "robot_geometry", "plan_curtain", "hull_ccw", "lower_hull", "cast_hulls", "beam_angles", "feasible_angles", "make_feasible_angles"]

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")

FIXED, REVOLUTE, PRISMATIC = 0, 1, 2
_KINDS = {
    "JointModelRX": (REVOLUTE, (1.0, 0.0, 0.0)),
    "JointModelRY": (REVOLUTE, (0.0, 1.0, 0.0)),
    "JointModelRZ": (REVOLUTE, (0.0, 0.0, 1.0)),
    "JointModelRUBX": (REVOLUTE, (1.0, 0.0, 0.0)),  # continuous: q is the angle itself here
    "JointModelRUBY": (REVOLUTE, (0.0, 1.0, 0.0)),
    "JointModelRUBZ": (REVOLUTE, (0.0, 0.0, 1.0)),
    "JointModelRevoluteUnaligned": (REVOLUTE, None),
    "JointModelRevoluteUnboundedUnaligned": (REVOLUTE, None),
    "JointModelPX": (PRISMATIC, (1.0, 0.0, 0.0)),
    "JointModelPY": (PRISMATIC, (0.0, 1.0, 0.0)),
    "JointModelPZ": (PRISMATIC, (0.0, 0.0, 1.0)),
    "JointModelPrismaticUnaligned": (PRISMATIC, None),
}
_GALVO_SLACK = 1e-3  # fraction of each mirror limit kept in reserve for float32 rounding
_MAX_PARABOLAS = 24  # more valleys in a chain than this: one linear pass instead


# --------------------------------------------------------------------------- inputs

PREDICT_OK, PREDICT_POSITION, PREDICT_VELOCITY = 0, 1, 2


@_jit
def predict_joints(position, velocity, lower, upper, tolerance, dt, out):
    """q at dt seconds after the sample, clipped to the limits, into ``out``; returns
    PREDICT_OK, or PREDICT_POSITION for a position that is not finite or beyond a limit by more
    than ``tolerance``, or PREDICT_VELOCITY for a velocity that is not finite (the caller then
    asks the robot model why, for the message)."""
    for a in range(len(position)):
        q = position[a]
        if not (math.isfinite(q) and lower[a] - tolerance <= q <= upper[a] + tolerance):
            return PREDICT_POSITION
        if not math.isfinite(velocity[a]):
            return PREDICT_VELOCITY
        out[a] = min(max(q + velocity[a] * dt, lower[a]), upper[a])
    return PREDICT_OK


# --------------------------------------------------------------------------- kinematics


@dataclass(frozen=True, eq=False)
class Chain:
    """A robot model's kinematic chain and collision samples as flat arrays for the kernels.

    Built from the Pinocchio model (joint placements, kinds and axes, in Pinocchio's joint
    order, parents first); joint 0 is the robot's base. ``extreme`` are the samples the hull and
    the speed bound need (see ``core.extreme_point_index``). Revolute and prismatic joints, aligned
    or not, bounded or continuous: every joint a URDF arm has. On construction the chain's
    sample positions are compared with :meth:`RobotModel.collision_points_in_world` at a few
    configurations; a disagreement beyond 1e-9 m refuses to build."""

    parent: np.ndarray  # (J,) int64
    placement: np.ndarray  # (J, 4, 4) parent joint -> this joint at q = 0
    axis: np.ndarray  # (J, 3) in the joint frame
    kind: np.ndarray  # (J,) int64: FIXED (the base), REVOLUTE, PRISMATIC
    q_index: np.ndarray  # (J,) int64: index into the model's joint_names, -1 for the base
    points_local: np.ndarray  # (P, 3) each sample in its joint's frame
    point_joint: np.ndarray  # (P,) int64 Pinocchio joint carrying the sample
    extreme: np.ndarray  # (E,) int64
    moved: np.ndarray  # (E, n) bool: actuated joint a moves extreme sample e
    widen: np.ndarray  # (n,) sampling error added to a revolute joint's reach (0 if it moves nothing)
    actuated: np.ndarray  # (n,) int64 Pinocchio joint of each model joint

    @classmethod
    def from_model(cls, model: RobotModel, extreme: np.ndarray) -> "Chain":
        pm = model.pin_model
        n_joints = pm.njoints
        parent = np.array(list(pm.parents), dtype=np.int64)
        placement = np.array([pm.jointPlacements[j].homogeneous for j in range(n_joints)]).reshape(n_joints, 4, 4)
        axis = np.zeros((n_joints, 3))
        kind = np.zeros(n_joints, dtype=np.int64)
        q_index = np.full(n_joints, -1, dtype=np.int64)
        index_of = {name: a for a, name in enumerate(model.joint_names)}
        for j in range(1, n_joints):
            joint = pm.joints[j]
            spec = _KINDS.get(joint.shortname())
            if spec is None:
                raise ValueError(f"robot {model.name!r}: joint {pm.names[j]!r} is a {joint.shortname()}; the planner handles revolute and prismatic joints")
            kind[j], fixed_axis = spec
            axis[j] = fixed_axis if fixed_axis is not None else np.asarray(joint.extract().axis, dtype=np.float64)
            if pm.names[j] not in index_of:
                raise ValueError(f"robot {model.name!r}: Pinocchio joint {pm.names[j]!r} is not one of the model's joints")
            q_index[j] = index_of[pm.names[j]]
        actuated = np.array([pm.getJointId(name) for name in model.joint_names], dtype=np.int64)
        point_joint = np.asarray(model._fk_joints, dtype=np.int64)[model._point_slot]
        extreme = np.asarray(extreme, dtype=np.int64)
        moved = np.ascontiguousarray(model._moved[:, extreme].T)
        widen = model.sampling_error_m * model._moved.any(axis=1)
        chain = cls(parent, placement, axis, kind, q_index, np.ascontiguousarray(model._points_in_joint), point_joint, extreme, moved, widen.astype(np.float64), actuated)
        chain._check(model)
        return chain

    def _check(self, model: RobotModel) -> None:
        rng = np.random.default_rng(0)
        lo = np.where(np.isfinite(model.lower_rad), model.lower_rad, -math.pi)
        hi = np.where(np.isfinite(model.upper_rad), model.upper_rad, math.pi)
        base = np.eye(4)
        xz = np.empty((len(self.points_local), 2))
        picker = np.ascontiguousarray(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).T)  # world x, z as "sensor" x-z
        for _ in range(4):
            q = rng.uniform(lo, hi)
            self.geometry(q, np.zeros_like(q), base, picker, np.zeros(2), xz, np.empty((len(self.extreme), 2)))
            expect = model.collision_points_in_world(q, base)[:, [0, 2]]
            error = float(np.max(np.abs(xz - expect))) if len(xz) else 0.0
            if not error <= 1e-9:
                raise RuntimeError(f"robot {model.name!r}: the planner's kinematic chain disagrees with Pinocchio by {error:.3g} m")

    def geometry(self, q: np.ndarray, qdot: np.ndarray, world_from_base: np.ndarray, rot_xz_t: np.ndarray, trans_xz: np.ndarray, xz_out: np.ndarray, extreme_out: np.ndarray) -> float:
        """Every sample in the sensor x-z plane into ``xz_out`` (P, 2), the extreme ones into
        ``extreme_out`` (E, 2); returns the speed bound (m/s) at (q, qdot)."""
        frames = np.empty((len(self.parent), 4, 4))
        return robot_geometry(q, qdot, world_from_base, self.parent, self.placement, self.axis, self.kind, self.q_index, self.points_local, self.point_joint, self.extreme, self.moved, self.widen, self.actuated, rot_xz_t, trans_xz, frames, xz_out, extreme_out)


@_jit
def _rotation(axis, angle, r):
    """Rotation (3, 3) by ``angle`` about the unit ``axis`` into ``r`` (Rodrigues)."""
    c, s = math.cos(angle), math.sin(angle)
    x, y, z = axis[0], axis[1], axis[2]
    t = 1.0 - c
    r[0, 0], r[0, 1], r[0, 2] = t * x * x + c, t * x * y - s * z, t * x * z + s * y
    r[1, 0], r[1, 1], r[1, 2] = t * x * y + s * z, t * y * y + c, t * y * z - s * x
    r[2, 0], r[2, 1], r[2, 2] = t * x * z - s * y, t * y * z + s * x, t * z * z + c


@_jit
def robot_geometry(q, qdot, world_from_base, parent, placement, axis, kind, q_index, points_local, point_joint, extreme, moved, widen, actuated, rot_xz_t, trans_xz, frames, xz_out, extreme_out):
    """Forward kinematics into ``frames`` (J, 4, 4, world), every sample in x-z into ``xz_out``
    (P, 2), the extreme ones also into ``extreme_out`` (E, 2), and returns the speed bound: sum over joints of |qdot_a| times the fastest an
    extreme sample moves per unit joint rate (|w x (p - o)| revolute, |axis| prismatic), a
    revolute joint's widened by the sampling error. Points within the hull of the extreme
    samples move no faster than the fastest of them (speed is convex in the point)."""
    n_joints = len(parent)
    frames[0] = world_from_base
    rot = np.empty((3, 3))
    for j in range(1, n_joints):
        up, place, f = frames[parent[j]], placement[j], frames[j]
        for r in range(3):
            for c in range(4):
                f[r, c] = up[r, 0] * place[0, c] + up[r, 1] * place[1, c] + up[r, 2] * place[2, c] + (up[r, 3] if c == 3 else 0.0)
        f[3, 0], f[3, 1], f[3, 2], f[3, 3] = 0.0, 0.0, 0.0, 1.0
        value = q[q_index[j]]
        if kind[j] == REVOLUTE:
            _rotation(axis[j], value, rot)
            for r in range(3):
                x, y, z = f[r, 0], f[r, 1], f[r, 2]
                for c in range(3):
                    f[r, c] = x * rot[0, c] + y * rot[1, c] + z * rot[2, c]
        elif kind[j] == PRISMATIC:
            for r in range(3):
                f[r, 3] += value * (f[r, 0] * axis[j, 0] + f[r, 1] * axis[j, 1] + f[r, 2] * axis[j, 2])
    world = np.empty((len(points_local), 3))
    for p in range(len(points_local)):
        f = frames[point_joint[p]]
        lx, ly, lz = points_local[p, 0], points_local[p, 1], points_local[p, 2]
        for r in range(3):
            world[p, r] = f[r, 0] * lx + f[r, 1] * ly + f[r, 2] * lz + f[r, 3]
        for c in range(2):
            xz_out[p, c] = world[p, 0] * rot_xz_t[0, c] + world[p, 1] * rot_xz_t[1, c] + world[p, 2] * rot_xz_t[2, c] + trans_xz[c]
    for e in range(len(extreme)):
        extreme_out[e, 0], extreme_out[e, 1] = xz_out[extreme[e], 0], xz_out[extreme[e], 1]
    speed = 0.0
    for a in range(len(actuated)):
        j = actuated[a]
        f = frames[j]
        wx = f[0, 0] * axis[j, 0] + f[0, 1] * axis[j, 1] + f[0, 2] * axis[j, 2]
        wy = f[1, 0] * axis[j, 0] + f[1, 1] * axis[j, 1] + f[1, 2] * axis[j, 2]
        wz = f[2, 0] * axis[j, 0] + f[2, 1] * axis[j, 1] + f[2, 2] * axis[j, 2]
        reach2 = 0.0
        any_moved = False
        for e in range(len(extreme)):
            if not moved[e, a]:
                continue
            any_moved = True
            if kind[j] == PRISMATIC:
                reach2 = wx * wx + wy * wy + wz * wz
                break
            p = extreme[e]
            dx, dy, dz = world[p, 0] - f[0, 3], world[p, 1] - f[1, 3], world[p, 2] - f[2, 3]
            cx, cy, cz = wy * dz - wz * dy, wz * dx - wx * dz, wx * dy - wy * dx
            s2 = cx * cx + cy * cy + cz * cz
            if s2 > reach2:
                reach2 = s2
        if not any_moved:
            continue
        reach = math.sqrt(reach2)
        if kind[j] == REVOLUTE:
            reach += math.sqrt(wx * wx + wy * wy + wz * wz) * widen[a]
        speed += abs(qdot[a]) * reach
    return speed


# --------------------------------------------------------------------------- hulls


@_jit
def _cross(ox, oy, ax, ay, bx, by):
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


_OCTANTS = np.array([[math.cos(k * math.pi / 4.0), math.sin(k * math.pi / 4.0)] for k in range(8)])


@_jit
def _interior_filter(points):
    """Indices of the points not strictly inside the polygon of the extreme points in eight
    directions (Akl-Toussaint): those can be no hull vertex, and most samples are."""
    n = len(points)
    keep = np.empty(n, dtype=np.int64)
    ext = np.empty((8, 2))
    for d in range(8):
        best = -np.inf
        for p in range(n):
            value = points[p, 0] * _OCTANTS[d, 0] + points[p, 1] * _OCTANTS[d, 1]
            if value > best:
                best = value
                ext[d, 0], ext[d, 1] = points[p, 0], points[p, 1]
    distinct = 0
    for d in range(8):
        e = (d + 1) % 8
        if ext[d, 0] != ext[e, 0] or ext[d, 1] != ext[e, 1]:
            distinct += 1
    k = 0
    for p in range(n):
        inside = distinct >= 3
        if inside:
            for d in range(8):
                e = (d + 1) % 8
                if ext[d, 0] == ext[e, 0] and ext[d, 1] == ext[e, 1]:
                    continue
                if _cross(ext[d, 0], ext[d, 1], ext[e, 0], ext[e, 1], points[p, 0], points[p, 1]) <= 0.0:
                    inside = False
                    break
        if not inside:
            keep[k] = p
            k += 1
    return keep[:k]


@_jit
def hull_ccw(points, out):
    """Convex hull of points (N, 2) into ``out`` (>= N + 1, 2), counter-clockwise from the
    lowest-x point, collinear points dropped (Andrew's monotone chain, after dropping the
    points inside the eight-direction extreme polygon); returns the vertex count (1 for
    coincident points, 2 for collinear ones, 0 for none)."""
    if len(points) == 0:
        return 0
    candidates = _interior_filter(points)
    n = len(candidates)
    order = candidates[np.argsort(points[candidates, 1], kind="mergesort")]
    order = order[np.argsort(points[order, 0], kind="mergesort")]
    k = 0
    for idx in order:  # lower chain
        px, pz = points[idx, 0], points[idx, 1]
        while k >= 2 and _cross(out[k - 2, 0], out[k - 2, 1], out[k - 1, 0], out[k - 1, 1], px, pz) <= 0.0:
            k -= 1
        out[k, 0], out[k, 1] = px, pz
        k += 1
    lower = k + 1
    for i in range(n - 2, -1, -1):  # upper chain
        idx = order[i]
        px, pz = points[idx, 0], points[idx, 1]
        while k >= lower and _cross(out[k - 2, 0], out[k - 2, 1], out[k - 1, 0], out[k - 1, 1], px, pz) <= 0.0:
            k -= 1
        out[k, 0], out[k, 1] = px, pz
        k += 1
    k -= 1  # the first point closes the loop
    if k == 2 and out[0, 0] == out[1, 0] and out[0, 1] == out[1, 1]:
        k = 1
    return max(k, 1)


@_jit
def lower_hull(y):
    """Indices of the lower convex hull of the points (c, y_c), c = 0..n-1, left to right."""
    n = len(y)
    idx = np.empty(n, dtype=np.int64)
    k = 0
    for c in range(n):
        while k >= 2 and _cross(float(idx[k - 2]), y[idx[k - 2]], float(idx[k - 1]), y[idx[k - 1]], float(c), y[c]) <= 0.0:
            k -= 1
        idx[k] = c
        k += 1
    return idx[:k]


# --------------------------------------------------------------------------- ray casts


@_jit
def _origin_within(vertices, count, margin):
    """Whether the sensor origin lies within distance ``margin`` of the ccw polygon (a point
    or a segment when ``count`` < 3: only the distance decides)."""
    inside = count >= 3
    best = np.inf
    for k in range(count):
        ax, az = vertices[k, 0], vertices[k, 1]
        nxt = (k + 1) % count
        ex, ez = vertices[nxt, 0] - ax, vertices[nxt, 1] - az
        length = math.sqrt(ex * ex + ez * ez)
        ux, uz = (ex / length, ez / length) if length > 0.0 else (0.0, 0.0)
        # outward normal (uz, -ux); origin relative to the vertex is (-ax, -az)
        if -ax * uz + az * ux > 0.0:
            inside = False
        s = min(max(-ax * ux - az * uz, 0.0), length)
        fx, fz = ax + ux * s, az + uz * s
        best = min(best, math.sqrt(fx * fx + fz * fz))
    return inside or best <= margin


_SPAN_SLACK = 1e-9  # rad added to each piece's angular span (a superset costs nothing but a test)


@_jit
def _edge_hit(dx, dz, vx, vz, nx, nz, ux, uz, length, h, m):
    """Range at which the ray t·(dx, dz) enters through the edge from v pushed out by m·n
    (facing the origin: h = n.v + m < 0), inf if it passes beside it."""
    nd = nx * dx + nz * dz
    if nd >= 0.0:
        return np.inf
    t = h / nd
    s = t * (ux * dx + uz * dz) - (ux * (vx + m * nx) + uz * (vz + m * nz))
    return t if 0.0 <= s <= length else np.inf


@_jit
def _arc_hit(dx, dz, vx, vz, m):
    """Range at which the ray t·(dx, dz) enters the disc of radius m around v, inf on a miss."""
    b = vx * dx + vz * dz
    if b <= 0.0:
        return np.inf
    disc = b * b - (vx * vx + vz * vz - m * m)
    return b - math.sqrt(disc) if disc >= 0.0 else np.inf


@_jit
def _in_cone(x, z, ax, az, bx, bz):
    """Whether direction (x, z) lies in the cone from (ax, az) counter-clockwise to (bx, bz)."""
    return ax * z - az * x >= 0.0 and x * bz - z * bx >= 0.0


@_jit
def _arc_span(vx, vz, m, ax, az, bx, bz):
    """Angular span (lo, hi), seen from the origin, of the arc v + m·ν for ν in the cone of
    normals from (ax, az) to (bx, bz): its two ends, and a point where a ray from the origin is
    tangent to the circle when the arc contains one (v lies in z > m, so no angle wraps)."""
    a0 = math.atan2(vx + m * ax, vz + m * az)
    a1 = math.atan2(vx + m * bx, vz + m * bz)
    lo, hi = min(a0, a1), max(a0, a1)
    d = math.sqrt(vx * vx + vz * vz)
    beta = math.acos(min(1.0, m / d))  # the tangent points: -v/|v| turned by ±beta
    cos_b, sin_b = math.cos(beta), math.sin(beta)
    ux, uz = -vx / d, -vz / d
    for sign in (-1.0, 1.0):
        tx, tz = ux * cos_b - sign * uz * sin_b, sign * ux * sin_b + uz * cos_b
        if _in_cone(tx, tz, ax, az, bx, bz):
            a = math.atan2(vx + m * tx, vz + m * tz)
            lo, hi = min(lo, a), max(hi, a)
    return lo, hi


@_jit
def cast_hulls(dirs, angles, hulls, counts, margins, entry):
    """Entry ranges into each hull grown by its margin, for every column's ray from the origin.

    ``dirs`` (W, 2) unit rays with increasing ``angles`` (W,) = atan2(x, z); ``hulls`` (R, H, 2)
    ccw vertices, ``counts`` (R,) how many of each row are used (0 = no hull); ``entry`` (R, W)
    is filled with inf on a miss. Returns (R,) bool: the origin itself lies in that grown hull
    (its row then stays inf: no ray can enter it).

    The grown hull's boundary is covered by the edges pushed out by m and the full circles of
    radius m around the vertices; only pieces facing the origin can be entered: offset edges
    with h = n.v + m < 0 and arcs whose lowest support value over their cone of normals is
    negative. Each piece is cast only over the columns whose angle lies within its span."""
    n_hulls, width = entry.shape
    entry[:] = np.inf
    inside = np.zeros(n_hulls, dtype=np.bool_)
    for i in range(n_hulls):
        count = counts[i]
        if count == 0:
            continue
        v = hulls[i]
        m = margins[i]
        nx = np.empty(count)
        nz = np.empty(count)
        ux = np.empty(count)
        uz = np.empty(count)
        length = np.empty(count)
        h = np.empty(count)
        any_face = False
        for k in range(count):
            nxt = (k + 1) % count
            ex, ez = v[nxt, 0] - v[k, 0], v[nxt, 1] - v[k, 1]
            length[k] = math.sqrt(ex * ex + ez * ez)
            scale = 1.0 / max(length[k], 1e-300)
            ux[k], uz[k] = ex * scale, ez * scale
            nx[k], nz[k] = uz[k], -ux[k]  # right of a ccw edge = outside
            h[k] = nx[k] * v[k, 0] + nz[k] * v[k, 1] + m
            # an edge shorter than 1 nm has no direction to trust; the arcs at its ends cover it
            if h[k] < 0.0 and length[k] > 1e-9:
                any_face = True
        if not any_face and _origin_within(v, count, m):
            inside[i] = True
            continue
        # which vertex arcs face the origin: normals from the previous edge's to the next's
        arc = np.zeros(count, dtype=np.bool_)
        all_columns = False
        for k in range(count):
            prv = (k - 1) % count
            vx, vz = v[k, 0], v[k, 1]
            dist = math.sqrt(vx * vx + vz * vz)
            contains = nx[prv] * (-vz) - nz[prv] * (-vx) >= 0.0 and (-vx) * nz[k] - (-vz) * nx[k] >= 0.0
            if contains:
                lowest = -dist + m
            else:
                lowest = min(nx[prv] * vx + nz[prv] * vz, h[k] - m) + m
            arc[k] = lowest < 0.0 and m > 0.0
            if vz <= m:  # a disc reaches z <= 0: angles could wrap, cast every column
                all_columns = True
        if all_columns:  # column by column over every piece
            for c in range(width):
                best = np.inf
                for k in range(count):
                    if h[k] < 0.0 and length[k] > 1e-9:
                        best = min(best, _edge_hit(dirs[c, 0], dirs[c, 1], v[k, 0], v[k, 1], nx[k], nz[k], ux[k], uz[k], length[k], h[k], m))
                    if arc[k]:
                        best = min(best, _arc_hit(dirs[c, 0], dirs[c, 1], v[k, 0], v[k, 1], m))
                entry[i, c] = best
            continue
        # piece by piece over the columns within its angular span (all of it in z > 0): each
        # column meets only the few pieces it can see, not all of them
        for k in range(count):
            if h[k] < 0.0 and length[k] > 1e-9:
                nxt = (k + 1) % count
                a0 = math.atan2(v[k, 0] + m * nx[k], v[k, 1] + m * nz[k])
                a1 = math.atan2(v[nxt, 0] + m * nx[k], v[nxt, 1] + m * nz[k])
                start = np.searchsorted(angles, min(a0, a1) - _SPAN_SLACK, side="left")
                stop = np.searchsorted(angles, max(a0, a1) + _SPAN_SLACK, side="right")
                for c in range(start, stop):
                    t = _edge_hit(dirs[c, 0], dirs[c, 1], v[k, 0], v[k, 1], nx[k], nz[k], ux[k], uz[k], length[k], h[k], m)
                    if t < entry[i, c]:
                        entry[i, c] = t
            if arc[k]:
                prv = (k - 1) % count
                lo, hi = _arc_span(v[k, 0], v[k, 1], m, nx[prv], nz[prv], nx[k], nz[k])
                start = np.searchsorted(angles, lo - _SPAN_SLACK, side="left")
                stop = np.searchsorted(angles, hi + _SPAN_SLACK, side="right")
                for c in range(start, stop):
                    t = _arc_hit(dirs[c, 0], dirs[c, 1], v[k, 0], v[k, 1], m)
                    if t < entry[i, c]:
                        entry[i, c] = t
    return inside


# --------------------------------------------------------------------------- galvo


@_jit
def _lipschitz(theta, v):
    """The greatest minorant with |Δθ| <= v: θ_c <- min_k θ_k + v |c - k| (two passes)."""
    n = len(theta)
    out = theta.copy()
    for c in range(1, n):
        out[c] = min(out[c], out[c - 1] + v)
    for c in range(n - 2, -1, -1):
        out[c] = min(out[c], out[c + 1] + v)
    return out


@_jit
def _valleys(theta, v, a):
    """Remove every Δ²θ > a: at each such column, a parabola of curvature a tangent between the
    two slopes and capped at slope ±v is laid under the curve, which takes the minimum (a
    minimum of sequences with Δ² <= a and |Δ| <= v keeps both). More than a couple of dozen
    valleys: one forward pass capping each step at the previous step + a instead."""
    n = len(theta)
    bad = np.empty(n, dtype=np.int64)
    k_bad = 0
    for c in range(1, n - 1):
        if theta[c + 1] - 2.0 * theta[c] + theta[c - 1] > a:
            bad[k_bad] = c
            k_bad += 1
    if k_bad == 0:
        return theta
    out = theta.copy()
    if k_bad > _MAX_PARABOLAS:
        for c in range(2, n):
            cap = out[c - 1] + min(v, out[c - 1] - out[c - 2] + a)
            if out[c] > cap:
                out[c] = cap
        return out
    for b in range(k_bad):
        c0 = bad[b]
        s0 = 0.5 * (theta[c0] - theta[c0 - 1] + theta[c0 + 1] - theta[c0])
        value = theta[c0]
        for c in range(c0 + 1, n):  # rightwards: the step from c-1 to c
            value += min(max(s0 + a * (c - 1 - c0 + 0.5), -v), v)
            if value < out[c]:
                out[c] = value
        value = theta[c0]
        for c in range(c0 - 1, -1, -1):  # leftwards: minus the step from c to c+1
            value -= min(max(s0 + a * (c - c0 + 0.5), -v), v)
            if value < out[c]:
                out[c] = value
    return out


@_jit
def _peaks(theta, a):
    """The greatest minorant with Δ²θ >= -a: the lower convex envelope of θ + a·c²/2, minus
    a·c²/2. Keeps |Δθ| <= v and adds no valley."""
    n = len(theta)
    if n < 3:
        return theta
    found = False
    for c in range(1, n - 1):
        if theta[c + 1] - 2.0 * theta[c] + theta[c - 1] < -a:
            found = True
            break
    if not found:
        return theta
    centre = 0.5 * (n - 1)
    lift = np.empty(n)
    y = np.empty(n)
    for c in range(n):
        lift[c] = 0.5 * a * (c - centre) ** 2  # centred, for conditioning
        y[c] = theta[c] + lift[c]
    idx = lower_hull(y)
    out = theta.copy()
    for k in range(len(idx) - 1):
        c0, c1 = idx[k], idx[k + 1]
        for c in range(c0 + 1, c1):
            envelope = y[c0] + (y[c1] - y[c0]) * ((c - c0) / (c1 - c0)) - lift[c]
            if envelope < out[c]:
                out[c] = envelope
    return out


@_jit
def feasible_angles(theta, max_step, max_step_change):
    """Lower a chain of beam angles (no NaN) until |Δθ| <= max_step and |Δ²θ| <= max_step_change
    (with a little slack kept for float32 rounding); never raises any angle."""
    v = max_step * (1.0 - _GALVO_SLACK)
    a = max_step_change * (1.0 - _GALVO_SLACK)
    n = len(theta)
    out = theta
    for c in range(1, n):
        if abs(theta[c] - theta[c - 1]) > v:
            out = _lipschitz(theta, v)
            break
    return _peaks(_valleys(out, v, a), a)


@_jit
def _violates(theta, v, a):
    """Any step or change of step beyond the limits (NaN columns break the chain)."""
    n = len(theta)
    for c in range(1, n):
        step = theta[c] - theta[c - 1]
        if abs(step) > v:
            return True
        if c >= 2 and abs(step - (theta[c - 1] - theta[c - 2])) > a:
            return True
    return False


@_jit
def beam_angles(ranges, dirs, baseline, out):
    """The laser's beam angle (W,) for each column's control point (NaN where the range is)."""
    for c in range(len(ranges)):
        out[c] = math.atan2(ranges[c] * dirs[c, 0] - baseline, ranges[c] * dirs[c, 1])


@_jit
def make_feasible_angles(ranges, theta0, dirs, baseline, half_fov, max_step, max_step_change, out):
    """Galvo stage: ``out`` (W,) ranges never further than ``ranges`` (NaN = off) whose beam
    angles (``theta0``, from :func:`beam_angles`) the mirror can follow. A point beyond
    +half-FOV is pulled in to the fan's edge; one beyond -half-FOV cannot be lit by pulling in
    and is switched off, as are points pulled behind the laser. Returns whether the result is
    feasible."""
    width = len(ranges)
    theta = np.empty(width)
    changed = False
    for c in range(width):
        t = theta0[c]
        if t > half_fov:
            t = half_fov
            changed = True
        elif t < -half_fov:
            t = np.nan
            changed = True
        theta[c] = t
    if _violates(theta, max_step, max_step_change):
        changed = True
        start = 0
        while start < width:
            if not math.isfinite(theta[start]):
                start += 1
                continue
            stop = start
            while stop < width and math.isfinite(theta[stop]):
                stop += 1
            if stop - start >= 2:
                theta[start:stop] = feasible_angles(theta[start:stop], max_step, max_step_change)
            start = stop
        for c in range(width):
            if theta[c] < -half_fov:
                theta[c] = np.nan
    for c in range(width):
        if not changed or theta[c] == theta0[c]:  # unmoved: the range it came from, exactly
            out[c] = ranges[c]
            continue
        cos, sin = math.cos(theta[c]), math.sin(theta[c])
        r = baseline * cos / (dirs[c, 0] * cos - dirs[c, 1] * sin)
        if not r > 0.0:
            r = np.nan
        elif r > ranges[c]:  # rounding only: never further out
            r = ranges[c]
        out[c] = r
    return not _violates(theta, max_step * (1.0 + 1e-9), max_step_change * (1.0 + 1e-9))


# --------------------------------------------------------------------------- one frame


@_jit
def plan_curtain(points, counts, margins, dirs, angles, fallback, fallback_theta, max_range, galvo, baseline, half_fov, max_step, max_step_change, hulls, raw, final, owners):
    """One sensor frame from each robot's extreme samples in x-z.

    ``points`` (R, E, 2) with ``counts`` (R,) rows used (0 = no hull for that robot),
    ``margins`` (R,). Fills ``hulls`` (R, E + 1, 2) with each hull's vertices, ``raw`` (W,) the
    nearest entry over the grown hulls (clipped to ``max_range``) or the fallback (whose beam
    angles are ``fallback_theta``), ``owners`` (W,) the index of the hull met first (-1 none)
    and ``final`` (W,) after the galvo stage (or ``raw`` without it). Returns (hull vertex
    counts (R,), origin inside (R,), unlit owned columns per robot (R,), feasible)."""
    n_robots = len(counts)
    hull_counts = np.zeros(n_robots, dtype=np.int64)
    for i in range(n_robots):
        if counts[i] > 0:
            hull_counts[i] = hull_ccw(points[i, : counts[i]], hulls[i])
    width = len(dirs)
    entry = np.empty((n_robots, width))
    inside = cast_hulls(dirs, angles, hulls, hull_counts, margins, entry)
    theta0 = np.empty(width)
    for c in range(width):
        best, owner = np.inf, -1
        for i in range(n_robots):
            if entry[i, c] < best:
                best, owner = entry[i, c], i
        owners[c] = owner
        if owner >= 0:
            raw[c] = min(best, max_range)
            theta0[c] = math.atan2(raw[c] * dirs[c, 0] - baseline, raw[c] * dirs[c, 1])
        else:
            raw[c] = fallback[c]
            theta0[c] = fallback_theta[c]
    unlit = np.zeros(n_robots, dtype=np.int64)
    feasible = True
    if galvo:
        feasible = make_feasible_angles(raw, theta0, dirs, baseline, half_fov, max_step, max_step_change, final)
        for c in range(width):
            if owners[c] >= 0 and not math.isfinite(final[c]):
                unlit[owners[c]] += 1
    else:
        final[:] = raw
    return hull_counts, inside, unlit, feasible
