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

        With J_j = (v_j, w_j) joint j's Jacobian column (base frame) and p a sample in base,
        ``v + w x p = A(p) J_j`` with ``A(p) = [I, -[p]x]``, so the squared speed is
        ``J_j^T A(p)^T A(p) J_j``, a quadratic in p: the ten monomials of p (x², y², z², xy,
        xz, yz, x, y, z, 1) times ``C[k, j] = J_j^T G_k J_j``, where the constant 6x6 G_k
        expand ``A^T A``. That is two small products per batch, for every sample and joint."""
        if not self._simple:
            return np.array([self.model.point_velocity_bound_mps(q, qd) for q, qd in zip(qs, qdots)])
        pm, data = self.model.pin_model, self._data
        jac = np.stack([pin.computeJointJacobians(pm, data, q)[:, self._idx_v] for q in qs])  # (R, 6, n) base
        n = jac.shape[2]
        jj = (jac[:, :, None, :] * jac[:, None, :, :]).reshape(len(qs), 36, n)
        coeff = _G_FLAT @ jj  # (R, 10, n)
        p = np.matmul(points_world - world_from_bases[:, None, :3, 3], world_from_bases[:, :3, :3])  # (R, P, 3) base
        mono = np.concatenate([p[..., _QA] * p[..., _QB], p, np.ones(p.shape[:2] + (1,))], axis=2)  # (R, P, 10)
        speed2 = np.matmul(mono, coeff)  # (R, P, n)
        reach = np.sqrt(np.maximum((speed2 * self._moved_f).max(axis=1), 0.0))  # (R, n)
        reach = reach + np.sqrt((jac[:, 3:] ** 2).sum(axis=1)) * self._widen
        return (np.abs(qdots) * reach).sum(axis=1)


_QA = np.array([0, 1, 2, 0, 0, 1])  # monomials p_a p_b: x², y², z², xy, xz, yz; then x, y, z, 1
_QB = np.array([0, 1, 2, 1, 2, 2])


def _monomials(p: np.ndarray) -> np.ndarray:
    return np.concatenate([p[..., _QA] * p[..., _QB], p, np.ones(p.shape[:-1] + (1,))], axis=-1)


def _gram_basis() -> np.ndarray:
    """(10, 36): G_k flattened, with A(p)^T A(p) = sum_k monomial_k(p) G_k (fitted exactly)."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(40, 3))
    skew = np.zeros((40, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = p[:, 2], -p[:, 1], p[:, 0]
    a = np.concatenate([np.broadcast_to(np.eye(3), (40, 3, 3)), -skew], axis=2)  # (40, 3, 6)
    gram = np.matmul(np.swapaxes(a, 1, 2), a).reshape(40, 36)
    basis, *_ = np.linalg.lstsq(_monomials(p), gram, rcond=None)
    return np.round(basis, 12)  # the entries are small integers


_G_FLAT = _gram_basis()
