"""Pinocchio kinematics of the arm (the generated URDF, finger joints locked) and the iterative IK solver.

The solver is damped least squares (Levenberg-Marquardt style) on the 6-D pose error expressed in the
base frame; it is the paper's "iterative IK method for high precision" (Section I-B): seeded by the
current command for the nominal controller, and by the RL policy's joint target when the critic says safe.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cobotguard.robot import gen
from cobotguard.robot.table import INDY7, RobotTable


@dataclass(frozen=True)
class IkResult:
    q_rad: np.ndarray  # (6,)
    position_error_m: float
    rotation_error_rad: float
    iterations: int

    def converged(self, pos_tol_m: float, rot_tol_rad: float) -> bool:
        return self.position_error_m <= pos_tol_m and self.rotation_error_rad <= rot_tol_rad


class ArmKinematics:
    """FK, Jacobian and DLS IK of the 6 arm joints (Pinocchio model reduced from the generated URDF)."""

    def __init__(self, urdf_path=gen.URDF_PATH, robot: RobotTable = INDY7):
        full = pin.buildModelFromUrdf(str(urdf_path))
        locked = [full.getJointId(n) for n in full.names if n.startswith("finger_")]
        self.model = pin.buildReducedModel(full, locked, pin.neutral(full)) if locked else full
        if self.model.nq != robot.dof:
            raise ValueError(f"URDF has {self.model.nq} arm joints, robot table has {robot.dof}")
        self.data = self.model.createData()
        self.tcp = self.model.getFrameId("tcp", pin.FrameType.BODY)
        self.lower = robot.lower_rad + robot.joint_limit_margin_rad
        self.upper = robot.upper_rad - robot.joint_limit_margin_rad
        self._wrappable = (self.upper - self.lower) > 2 * np.pi  # joint5 spans +-215 deg
        # joint i turns link i+1 (the URDF's child link frame is the joint frame)
        self.link_names = tuple(j.child for j in robot.joints)
        self._joint_ids = [self.model.getJointId(j.name) for j in robot.joints]

    def limit(self, q: np.ndarray, wrap: bool = False) -> np.ndarray:
        """Clip to the joint limits; with ``wrap``, first bring joints whose range exceeds a turn back
        by 2 pi when that lands inside the limits (same pose, other branch)."""
        if wrap:
            q = q.copy()
            over = self._wrappable & (q > self.upper) & (q - 2 * np.pi >= self.lower)
            under = self._wrappable & (q < self.lower) & (q + 2 * np.pi <= self.upper)
            q[over] -= 2 * np.pi
            q[under] += 2 * np.pi
        return np.clip(q, self.lower, self.upper)

    def fk(self, q_rad: np.ndarray) -> np.ndarray:
        """(6,) -> (4, 4) T_base_tcp."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q_rad, dtype=float))
        return self.data.oMf[self.tcp].homogeneous.copy()

    def tcp_position(self, q_rad: np.ndarray) -> np.ndarray:
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q_rad, dtype=float))
        return self.data.oMf[self.tcp].translation.copy()

    def pose_error(self, q_rad: np.ndarray, T_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """6-D error [p_goal - p; log3(R_goal R^T)] in the base frame, and the (6, 6) Jacobian of the tcp
        frame in LOCAL_WORLD_ALIGNED (same frame as the error)."""
        q = np.asarray(q_rad, dtype=float)
        pin.framesForwardKinematics(self.model, self.data, q)
        M = self.data.oMf[self.tcp]
        e = np.empty(6)
        e[:3] = T_goal[:3, 3] - M.translation
        e[3:] = pin.log3(T_goal[:3, :3] @ M.rotation.T)
        J = pin.computeFrameJacobian(self.model, self.data, q, self.tcp, pin.LOCAL_WORLD_ALIGNED)
        return e, J

    def link_jacobians(self, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(6,) -> ``T_base_link`` (6, 4, 4) of link1..link6 (:attr:`link_names`), their Jacobians at the link
        origin (6, 6, 6): rows (v, w), LOCAL_WORLD_ALIGNED, ``T_base_tcp`` (4, 4) and the tcp's Jacobian (6, 6).

        A point ``p`` fixed to link k moves with ``J_v + J_w x (p - o_k)`` (column-wise): see
        :func:`cobotguard.control.apf.point_jacobians`."""
        q = np.asarray(q_rad, dtype=float)
        pin.computeJointJacobians(self.model, self.data, q)  # also the forward kinematics (oMi)
        pin.updateFramePlacements(self.model, self.data)
        T = np.stack([self.data.oMi[j].homogeneous for j in self._joint_ids])
        J = np.stack([pin.getJointJacobian(self.model, self.data, j, pin.LOCAL_WORLD_ALIGNED)
                      for j in self._joint_ids])
        J_tcp = pin.getFrameJacobian(self.model, self.data, self.tcp, pin.LOCAL_WORLD_ALIGNED)
        return T, J, self.data.oMf[self.tcp].homogeneous.copy(), J_tcp

    def solve(
        self,
        seed_rad: np.ndarray,
        T_goal: np.ndarray,
        max_iters: int = 50,
        pos_tol_m: float = 1e-5,
        rot_tol_rad: float = 1e-4,
        damping: float = 1e-3,
        max_step_rad: float = 0.2,
        wrap: bool = False,
    ) -> IkResult:
        """Iterate DLS steps ``dq = J^T (J J^T + lambda^2 I)^-1 e`` from ``seed`` toward ``T_goal``.

        The damping grows with the error (lambda^2 = damping + ||e||^2 * 1e-2) so that far targets take
        cautious steps and near ones converge quadratically; joint limits are enforced every iteration
        (``wrap``: see :meth:`limit`; the controller never wraps, so its commands stay continuous).
        """
        q = self.limit(np.asarray(seed_rad, dtype=float).copy())
        e, J = self.pose_error(q, T_goal)
        it = 0
        for it in range(1, max_iters + 1):
            if np.linalg.norm(e[:3]) <= pos_tol_m and np.linalg.norm(e[3:]) <= rot_tol_rad:
                it -= 1
                break
            lam2 = damping + 1e-2 * float(e @ e)
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
            n = np.abs(dq).max()
            if n > max_step_rad:
                dq *= max_step_rad / n
            q = self.limit(q + dq, wrap)
            e, J = self.pose_error(q, T_goal)
        return IkResult(q, float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:])), it)

    def solve_global(self, seeds: list[np.ndarray], T_goal: np.ndarray, **kw) -> IkResult:
        """Best of :meth:`solve` over several seeds (used to decide whether a goal is reachable at all)."""
        best = None
        pos_tol, rot_tol = kw.get("pos_tol_m", 1e-5), kw.get("rot_tol_rad", 1e-4)
        for s in seeds:
            r = self.solve(s, T_goal, **kw)
            if r.converged(pos_tol, rot_tol):
                return r
            if best is None or (r.position_error_m + 0.1 * r.rotation_error_rad) < (
                best.position_error_m + 0.1 * best.rotation_error_rad
            ):
                best = r
        assert best is not None
        return best
