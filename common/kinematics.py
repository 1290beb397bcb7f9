"""A robot's kinematic chain compiled (numba): forward kinematics to the collision samples and
the bound on their speed, in a few µs instead of the ~35 µs of a Python round trip through
Pinocchio per configuration.

:class:`Chain` reads the chain from the robot's Pinocchio model once (joint placements, kinds and
axes, parents first) and checks itself against :meth:`RobotModel.collision_points_in_world`
when built; :func:`robot_geometry` evaluates it. The curtain planner runs it every frame for
every robot, the stop arbiter on every joint state it maps hits against. ``cache=True``: the
compiled code is kept on disk (next to this file, or under ``NUMBA_CACHE_DIR``) after the
first run. Never imports zenoh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from common.robot import RobotModel

__all__ = ["Chain", "robot_geometry", "extreme_point_index"]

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



def extreme_point_index(model: RobotModel) -> np.ndarray:
    """Indices of the collision samples that can be extreme: every sample of a sphere, the end
    rings of a cylinder (its middle rings are convex combinations of them), a box's corners.

    Every other sample is a convex combination of these (a middle-ring sample lies between the
    two end-ring samples at its angle), so the convex hull of this subset, in 3D or projected, is
    the hull of all samples, and a convex function of the point (such as a point's speed) has its
    maximum over the samples here. Qhull and the speed bound get this subset only."""
    q0 = model.zero_q()
    points = model.collision_points_in_world(q0, np.eye(4))
    keep = []
    for k, (prim, world_from_prim) in enumerate(model.primitive_poses_in_world(q0, np.eye(4))):
        idx = np.flatnonzero(model.point_primitive_index == k)
        local = (points[idx] - world_from_prim[:3, 3]) @ world_from_prim[:3, :3]
        if prim.kind == "cylinder":
            idx = idx[np.abs(np.abs(local[:, 2]) - 0.5 * prim.length_m) < 1e-9]
        elif prim.kind == "box":
            idx = idx[np.all(np.abs(np.abs(local) - 0.5 * np.asarray(prim.size_m)) < 1e-9, axis=1)]
        keep.append(idx)
    return np.sort(np.concatenate(keep)) if keep else np.zeros(0, dtype=np.intp)


@dataclass(frozen=True, eq=False)
class Chain:
    """A robot model's kinematic chain and collision samples as flat arrays, evaluated compiled.

    Built from the Pinocchio model (joint placements, kinds and axes, in Pinocchio's joint
    order, parents first); joint 0 is the robot's base. ``extreme`` are the samples the hull and
    the speed bound need (see :func:`extreme_point_index`). Revolute and prismatic joints, aligned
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
    def from_model(cls, model: RobotModel, extreme: np.ndarray | None = None) -> "Chain":
        """The chain of ``model``; ``extreme`` defaults to :func:`extreme_point_index`."""
        if extreme is None:
            extreme = extreme_point_index(model)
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
        points = np.empty((len(self.points_local), 3))
        for _ in range(4):
            q = rng.uniform(lo, hi)
            self.geometry(q, np.zeros_like(q), base, np.eye(3), np.zeros(3), points, np.empty((len(self.extreme), 3)))
            expect = model.collision_points_in_world(q, base)
            error = float(np.max(np.abs(points - expect))) if len(points) else 0.0
            if not error <= 1e-9:
                raise RuntimeError(f"robot {model.name!r}: the planner's kinematic chain disagrees with Pinocchio by {error:.3g} m")

    def geometry(self, q: np.ndarray, qdot: np.ndarray, world_from_base: np.ndarray, rot_t: np.ndarray, trans: np.ndarray, out: np.ndarray, extreme_out: np.ndarray) -> float:
        """Every sample p (in world) as ``p @ rot_t + trans`` into ``out`` (P, k), the extreme
        ones also into ``extreme_out`` (E, k) — e.g. ``rot_t`` (3, 2) the sensor's x and z rows
        transposed: the sensor x-z plane; returns the speed bound (m/s) at (q, qdot)."""
        frames = np.empty((len(self.parent), 4, 4))
        return robot_geometry(q, qdot, world_from_base, self.parent, self.placement, self.axis, self.kind, self.q_index, self.points_local, self.point_joint, self.extreme, self.moved, self.widen, self.actuated, rot_t, trans, frames, out, extreme_out)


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
def robot_geometry(q, qdot, world_from_base, parent, placement, axis, kind, q_index, points_local, point_joint, extreme, moved, widen, actuated, rot_t, trans, frames, out, extreme_out):
    """Forward kinematics into ``frames`` (J, 4, 4, world), every sample p as p @ rot_t + trans
    into ``out`` (P, k), the extreme ones also into ``extreme_out`` (E, k), and returns the speed bound: sum over joints of |qdot_a| times the fastest an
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
        for c in range(out.shape[1]):
            out[p, c] = world[p, 0] * rot_t[0, c] + world[p, 1] * rot_t[1, c] + world[p, 2] * rot_t[2, c] + trans[c]
    for e in range(len(extreme)):
        for c in range(out.shape[1]):
            extreme_out[e, c] = out[extreme[e], c]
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


