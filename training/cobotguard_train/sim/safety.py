"""The deployed safety filter, batched in torch: what the ik service does to every command before the robot
(``cobotguard.control.safety.SafetyFilter``), applied in training so that the policy learns the dynamics of
the arm *behind* the filter.

Per env and tick, from the previous safe command q_prev to the requested one:
- clamp to the joint limits minus the table's margin;
- joint speed: the largest uniform scale s <= 1 with |s dq_i| <= 0.8 qd_lim_i dt (direction kept);
- TCP speed: bisection (``bisection_iters`` halvings, as deployed) on the same scale so that
  ||p(q_prev + s dq) - p(q_prev)|| <= 0.5 m/s * dt;
- a non-finite request holds q_prev.
``tests/test_train_safety.py`` pins it to the deployed filter. Shapes: E envs, dof = 6.
"""

from __future__ import annotations

import torch
from cobotguard.control.safety import BISECTION_ITERS, SafetyLimits

from .kinematics import TorchKinematics


class BatchedSafetyFilter:
    def __init__(self, kin: TorchKinematics, dt_s: float, bisection_iters: int = BISECTION_ITERS):
        lim = SafetyLimits.from_robot(kin.robot, dt_s)
        kw = dict(device=kin.device, dtype=kin.dtype)
        self.kin, self.iters = kin, bisection_iters
        self.lower = torch.tensor(lim.lower_rad, **kw)
        self.upper = torch.tensor(lim.upper_rad, **kw)
        self.step_max = torch.tensor(lim.joint_speed_max_rad_s * lim.dt_s, **kw)
        self.dp_max = lim.tcp_speed_max_m_s * lim.dt_s

    def _tcp(self, q: torch.Tensor) -> torch.Tensor:
        return self.kin.link_transforms(q)[:, -1, :3, 3]

    def __call__(self, q_prev: torch.Tensor, q_req: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(E, dof) previous safe command and request -> (E, dof) safe command and what was limited, each (E,)
        bool: ``rejected``, ``joint_speed_scaled``, ``tcp_speed_scaled``."""
        finite = torch.isfinite(q_req).all(-1)
        q = torch.where(finite.unsqueeze(-1), q_req, q_prev).clamp(self.lower, self.upper)
        dq = q - q_prev
        # |dq| > 0 only: a joint that does not move sets no bound
        ratio = torch.where(dq.abs() > 0, self.step_max / dq.abs().clamp_min(1e-30), torch.full_like(dq, torch.inf))
        s = ratio.amin(-1).clamp(max=1.0)
        joint_scaled = s < 1.0
        p0 = self._tcp(q_prev)

        def ok(scale: torch.Tensor) -> torch.Tensor:
            return (self._tcp(q_prev + scale.unsqueeze(-1) * dq) - p0).norm(dim=-1) <= self.dp_max

        tcp_scaled = ~ok(s)
        lo, hi = torch.zeros_like(s), s.clone()
        for _ in range(self.iters):
            mid = 0.5 * (lo + hi)
            good = ok(mid)
            lo, hi = torch.where(good, mid, lo), torch.where(good, hi, mid)
        s = torch.where(tcp_scaled, lo, s)
        q_safe = (q_prev + s.unsqueeze(-1) * dq).clamp(self.lower, self.upper)
        return q_safe, {"rejected": ~finite, "joint_speed_scaled": joint_scaled, "tcp_speed_scaled": tcp_scaled}
