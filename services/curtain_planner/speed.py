"""The robot-point speed bound v_r of the margin, computed from points the planner already has.

The same bound as ``RobotModel.point_velocity_bound_mps`` (and tested equal to it): the speed
of a point p of the collision geometry is ``|sum_j qdot_j (w_j x (p - o_j))|`` for revolute
joints (axis w_j through o_j) plus ``qdot_j a_j`` for prismatic ones, so it is at most
``sum_j |qdot_j| max_p |w_j x (p - o_j)|`` over the samples joint j moves, widened by the
sampling error. The library version recomputes the sample points and a Jacobian per call;
this one takes the world-frame samples the planner has just computed, one Jacobian pass, and
evaluates ``|v + w x p|^2 = |v|^2 + |w|^2 |p|^2 - (w.p)^2 + 2 p.(v x w)`` for every joint and
sample as two small matrix products, which keeps it inside the per-frame budget.

Built once per robot model; per call it allocates only small temporaries. Never imports zenoh.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from common.robot import RobotModel

__all__ = ["SpeedBound"]


class SpeedBound:
    """Per-model precomputation for :meth:`bound_mps`. Not shared between threads (own pin.Data)."""

    def __init__(self, model: RobotModel, point_index: np.ndarray | None = None):
        """``point_index``: the samples :meth:`bound_mps` will be given (default: all of them);
        a subset that contains every sample that can be extreme gives the same bound."""
        self.model = model
        pm = model.pin_model
        self._data = pm.createData()
        self._simple = pm.nq == pm.nv == len(model.joint_names)
        joint_ids = [pm.getJointId(name) for name in model.joint_names]
        self._joint_ids = joint_ids
        # Which sample points each actuated joint moves: those on links in its subtree.
        point_joint = np.array(
            [pm.frames[pm.getFrameId(model.primitives[k].link)].parentJoint for k in model.point_primitive_index],
            dtype=np.int64,
        )
        moved = np.array([np.isin(point_joint, list(pm.subtrees[jid])) for jid in joint_ids]).reshape(len(joint_ids), -1)
        if point_index is not None:
            moved = moved[:, point_index]
        self._moved_t = np.ascontiguousarray(moved.T)  # (P, n)
        self._moved_f = self._moved_t.astype(np.float64)
        self._widen = model.sampling_error_m * moved.any(axis=1)
        self._idx_v = np.array([pm.joints[jid].idx_v for jid in joint_ids], dtype=np.intp)

    def bound_mps(self, q: np.ndarray, qdot: np.ndarray, points_world: np.ndarray, world_from_base: np.ndarray) -> float:
        """Upper bound (m/s) on the speed of any collision point at q (n,), qdot (n,), given the
        samples at q in world (P, 3) (those of ``point_index``) for the robot at world_from_base (4, 4)."""
        if not self._simple:  # continuous joints (cos/sin in Pinocchio's q): use the library
            return self.model.point_velocity_bound_mps(q, qdot)
        pm = self.model.pin_model
        jac = pin.computeJointJacobians(pm, self._data, q)[:, self._idx_v]  # (6, n), base frame
        v, w = jac[:3].T, jac[3:].T  # (n, 3): point speed = v + w x p, p in base
        points = (points_world - world_from_base[:3, 3]) @ world_from_base[:3, :3]  # (P, 3) base
        # |v + w x p|^2 = |v|^2 + |w|^2 |p|^2 - (w.p)^2 + 2 p.(v x w), for all joints at once
        wp = points @ w.T  # (P, n)
        vxw = v[:, [1, 2, 0]] * w[:, [2, 0, 1]] - v[:, [2, 0, 1]] * w[:, [1, 2, 0]]
        speed2 = (v * v).sum(axis=1) + (w * w).sum(axis=1) * (points * points).sum(axis=1)[:, None] - wp * wp + 2.0 * (points @ vxw.T)
        reach = np.sqrt(np.maximum(np.where(self._moved_t, speed2, 0.0).max(axis=0, initial=0.0), 0.0))
        reach = reach + np.sqrt((w * w).sum(axis=1)) * self._widen
        return float(np.abs(qdot) @ reach)

    def bound_many_mps(self, qs: np.ndarray, qdots: np.ndarray, points_world: np.ndarray, world_from_bases: np.ndarray) -> np.ndarray:
        """:meth:`bound_mps` for R robots of this model at once: qs, qdots (R, n), points (R, P, 3),
        poses (R, 4, 4) -> (R,) m/s.

        One Jacobian pass per robot; the Jacobian is moved to world (v' = R v - w' x t,
        w' = R w) rather than the points to base, and ``|v' + w' x p|^2`` is a quadratic in p:
        the monomials of every point (x², y², z², xy, xz, yz, x, y, z, 1) times a (10, n)
        coefficient matrix gives it for every point and joint in one product."""
        if not self._simple:
            return np.array([self.model.point_velocity_bound_mps(q, qd) for q, qd in zip(qs, qdots)])
        pm, data = self.model.pin_model, self._data
        jac = np.stack([pin.computeJointJacobians(pm, data, q)[:, self._idx_v] for q in qs])  # (R, 6, n) base
        rot, trans = world_from_bases[:, :3, :3], world_from_bases[:, :3, 3]
        w = np.swapaxes(np.matmul(rot, jac[:, 3:]), 1, 2)  # (R, n, 3) world
        v = np.swapaxes(np.matmul(rot, jac[:, :3]), 1, 2)
        t = np.broadcast_to(trans[:, None, :], w.shape)
        v = v - (w[..., _I1] * t[..., _I2] - w[..., _I2] * t[..., _I1])  # v - w x t
        vxw = v[..., _I1] * w[..., _I2] - v[..., _I2] * w[..., _I1]
        ww = (w * w).sum(axis=2)  # (R, n)
        coeff = np.concatenate(
            [ww[..., None] - w * w, -2.0 * w[..., _QA[3:]] * w[..., _QB[3:]], 2.0 * vxw, (v * v).sum(axis=2)[..., None]], axis=2
        )  # (R, n, 10)
        p = points_world
        mono = np.concatenate([p[..., _QA] * p[..., _QB], p, np.ones(p.shape[:2] + (1,))], axis=2)  # (R, P, 10)
        speed2 = np.matmul(mono, np.swapaxes(coeff, 1, 2))  # (R, P, n)
        reach = np.sqrt(np.maximum((speed2 * self._moved_f).max(axis=1), 0.0))  # (R, n)
        reach = reach + np.sqrt(ww) * self._widen
        return (np.abs(qdots) * reach).sum(axis=1)


_I1 = np.array([1, 2, 0])
_I2 = np.array([2, 0, 1])
_QA = np.array([0, 1, 2, 0, 0, 1])  # monomials p_a p_b: x², y², z², xy, xz, yz
_QB = np.array([0, 1, 2, 1, 2, 2])
