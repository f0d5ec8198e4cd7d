"""The deployed nominal controller, batched in torch: the same law as ``cobotguard.control.nominal`` (the ik
service's), so that the safety critic learns the future violations of the controller that is deployed (Eq. 1)
and the batched evaluator refines policy targets exactly as the ik service does.

Per env and tick: the pose one step along the straight Cartesian line from FK(q_ref) to the target
(``cartesian_speed_m_s``; ``angular_speed_rad_s`` along the rotation geodesic), solved by iterative
damped-least-squares IK from a seed (lambda^2 = damping + 1e-2 ||e||^2, steps capped at ``dls_max_step_rad``,
joint limits minus the table's margin after every iteration, an env stops iterating once within the
tolerances). The numbers come from the one :class:`cobotguard.control.nominal.NominalConfig`.
``tests/test_train_nominal.py`` pins this to the Pinocchio implementation (1e-4 rad).
Shapes: E envs, dof = 6.
"""

from __future__ import annotations

import math

import torch
from cobotguard.control.nominal import NominalConfig

from .kinematics import TorchKinematics, axis_angle_to_matrix


def log3(R: torch.Tensor) -> torch.Tensor:
    """Rotations (..., 3, 3) -> rotation vectors (..., 3) [rad] (the matrix logarithm, any angle in [0, pi])."""
    tr = R.diagonal(dim1=-2, dim2=-1).sum(-1)
    angle = torch.arccos(((tr - 1.0) / 2.0).clamp(-1.0, 1.0))
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sin(angle)
    # angle / (2 sin angle) -> 1/2 as angle -> 0 (series beyond a tiny angle, where the division is exact enough)
    small = angle < 1e-4
    scale = torch.where(small, 0.5 + angle**2 / 12.0, angle / (2.0 * torch.where(small, torch.ones_like(sin), sin)))
    w = v * scale.unsqueeze(-1)
    # Near pi, v vanishes: the axis is the dominant column of (R + I) / 2, signed by v.
    A = (R + torch.eye(3, dtype=R.dtype, device=R.device)) / 2.0
    col = A.diagonal(dim1=-2, dim2=-1).argmax(-1)
    axis = torch.gather(A, -1, col[..., None, None].expand(*A.shape[:-1], 1)).squeeze(-1)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    sign = torch.where((axis * v).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(R.dtype)
    near_pi = (math.pi - angle) < 1e-3
    return torch.where(near_pi.unsqueeze(-1), sign * axis * angle.unsqueeze(-1), w)


class BatchedNominal:
    """The nominal law on E envs at once (constant tensors only; no state)."""

    def __init__(self, kin: TorchKinematics, cfg: NominalConfig | None = None, dt_s: float = 0.02,
                 compiled: bool = False, backend: str = "inductor"):
        """``compiled``: one DLS iteration (:meth:`_iteration`, about 150 small operators) through
        ``torch.compile``, fused into a few kernels: a tick is up to ``solve_iters`` of them, launch-bound on a
        GPU (``bench/nominal_solve.py`` measures it; off by default until it has)."""
        self.kin, self.cfg, self.dt_s = kin, cfg or NominalConfig(), dt_s
        margin = kin.robot.joint_limit_margin_rad
        self.lower = kin.q_lower + margin
        self.upper = kin.q_upper - margin
        self._eye = torch.eye(6, dtype=self.lower.dtype, device=self.lower.device)
        self._step = torch.compile(self._iteration, dynamic=False, backend=backend) if compiled else self._iteration

    def intermediate_target(self, q_ref: torch.Tensor, p_goal: torch.Tensor, R_goal: torch.Tensor):
        """(E, dof) previous command, goal (E, 3) and (E, 3, 3) -> this tick's pose: (E, 3), (E, 3, 3)."""
        T = self.kin.tcp(self.kin.link_transforms(q_ref))
        p, R = T[:, :3, 3], T[:, :3, :3]
        dp = p_goal - p
        n = dp.norm(dim=-1, keepdim=True)
        step = self.cfg.cartesian_speed_m_s * self.dt_s
        p_step = torch.where(n <= step, p_goal, p + dp * (step / n.clamp_min(1e-12)))
        w = log3(R_goal @ R.transpose(-1, -2))
        a = w.norm(dim=-1, keepdim=True)
        a_step = self.cfg.angular_speed_rad_s * self.dt_s
        R_partial = axis_angle_to_matrix(w * (a_step / a.clamp_min(1e-12))) @ R
        R_step = torch.where((a <= a_step).unsqueeze(-1), R_goal, R_partial)
        return p_step, R_step

    def solve(self, seed: torch.Tensor, p_step: torch.Tensor, R_step: torch.Tensor,
              iters: int | None = None) -> torch.Tensor:
        """Iterative DLS from ``seed`` (E, dof) to the poses (E, 3), (E, 3, 3) -> joints (E, dof)."""
        c = self.cfg
        q = seed.clamp(self.lower, self.upper)
        for _ in range(c.solve_iters if iters is None else iters):
            q = self._step(q, p_step, R_step)
        return q

    def _iteration(self, q: torch.Tensor, p_step: torch.Tensor, R_step: torch.Tensor) -> torch.Tensor:
        """One DLS step toward the poses, only in the envs not yet within the tolerances."""
        c, kin = self.cfg, self.kin
        T = kin.link_transforms(q)
        T_tcp = T[:, -1]
        e = torch.cat([p_step - T_tcp[:, :3, 3], log3(R_step @ T_tcp[:, :3, :3].transpose(-1, -2))], -1)
        active = (e[:, :3].norm(dim=-1) > c.solve_tol_m) | (e[:, 3:].norm(dim=-1) > c.solve_tol_rad)
        J = kin.jacobian(T)
        lam2 = c.dls_damping + 1e-2 * (e * e).sum(-1)
        A = J @ J.transpose(1, 2) + lam2[:, None, None] * self._eye
        dq = (J.transpose(1, 2) @ torch.linalg.solve(A, e.unsqueeze(-1))).squeeze(-1)
        big = dq.abs().amax(-1, keepdim=True)
        dq = dq * torch.where(big > c.dls_max_step_rad, c.dls_max_step_rad / big.clamp_min(1e-12), 1.0)
        return torch.where(active.unsqueeze(-1), (q + dq).clamp(self.lower, self.upper), q)

    def __call__(self, q_ref: torch.Tensor, p_goal: torch.Tensor, R_goal: torch.Tensor,
                 seed: torch.Tensor | None = None, iters: int | None = None) -> torch.Tensor:
        """Absolute joint targets (E, dof) of this tick; ``seed`` defaults to ``q_ref`` (the nominal law),
        a policy target makes it the arbiter's refinement."""
        p_step, R_step = self.intermediate_target(q_ref, p_goal, R_goal)
        return self.solve(q_ref if seed is None else seed, p_step, R_step, iters)


def nominal_action(sim, state, nominal: BatchedNominal | None = None) -> torch.Tensor:
    """The env's residual action (E, dof) [rad] that makes ``q_des`` the nominal law's target.

    The law starts from the previous joint target (``state.q_des_1``: what the arm tracks, as the ik
    service starts from its previous safe command)."""
    nominal = nominal or BatchedNominal(sim.kin, dt_s=sim.cfg.control_dt_s)
    q_target = nominal(state.q_des_1, state.target_pos, state.target_R)
    return q_target - state.q
