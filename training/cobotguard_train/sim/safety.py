"""The deployed safety filter, batched in torch: what the ik service does to every command before the robot
(``cobotguard.control.safety.SafetyFilter``), applied in training so that the policy learns the dynamics of
the arm *behind* the filter.

Per env and tick, from the previous safe command q_prev to the requested one:
- clamp to the joint limits minus the table's margin;
- joint speed: the largest uniform scale s <= 1 with |s dq_i| <= 0.8 qd_lim_i dt (direction kept);
- TCP speed: bisection (``bisection_iters`` halvings, as deployed) on the same scale so that
  ||p(q_prev + s dq) - p(q_prev)|| <= 0.5 m/s * dt. Batched by levels: the ``2^d - 1`` midpoints that the next
  d halvings could visit are computed with the very float operations the bisection does (each node's
  ``0.5 * (lo + hi)``), tested in one forward-kinematics pass, and the d decisions are then replayed on them.
  The result is the deployed bisection's to the bit (even where the test is not monotone in s), with
  ``ceil(iters / d)`` kinematics passes instead of ``iters`` (the simulator is launch-bound on the GPU; on the
  CPU, where flops cost, d = 1: 1024 envs take 35 ms per filter call at d = 1 and 407 ms at d = 5);
- a non-finite request holds q_prev.
``tests/test_train_safety.py`` pins it to the deployed filter. Shapes: E envs, dof = 6.
"""

from __future__ import annotations

import torch
from cobotguard.control.safety import BISECTION_ITERS, SafetyLimits

from .kinematics import TorchKinematics


class BatchedSafetyFilter:
    def __init__(self, kin: TorchKinematics, dt_s: float, bisection_iters: int = BISECTION_ITERS,
                 levels_per_pass: int | None = None):
        lim = SafetyLimits.from_robot(kin.robot, dt_s)
        kw = dict(device=kin.device, dtype=kin.dtype)
        if levels_per_pass is None:  # batched passes pay off where launches cost, not where flops do
            levels_per_pass = 5 if kin.device.type == "cuda" else 1
        if not 1 <= levels_per_pass <= 8:  # 2^d - 1 test points per env and pass
            raise ValueError(f"levels_per_pass must be in 1 .. 8, got {levels_per_pass}")
        self.kin, self.iters, self.levels = kin, bisection_iters, levels_per_pass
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
        left = self.iters
        while left > 0:
            d = min(self.levels, left)
            lo, hi = self._halvings(q_prev, dq, p0, lo, hi, d)
            left -= d
        s = torch.where(tcp_scaled, lo, s)
        q_safe = (q_prev + s.unsqueeze(-1) * dq).clamp(self.lower, self.upper)
        return q_safe, {"rejected": ~finite, "joint_speed_scaled": joint_scaled, "tcp_speed_scaled": tcp_scaled}

    def _halvings(self, q_prev: torch.Tensor, dq: torch.Tensor, p0: torch.Tensor, lo: torch.Tensor,
                  hi: torch.Tensor, d: int) -> tuple[torch.Tensor, torch.Tensor]:
        """d bisection steps on [lo, hi] (E,) at once: the binary tree of the midpoints they could visit, in heap
        order (node i's children 2i, 2i + 1), one kinematics pass over all its 2^d - 1 nodes, then the walk."""
        E = lo.shape[0]
        n = 2**d - 1
        L = [lo]
        H = [hi]
        mids = []
        for i in range(n):  # node i + 1 (heap index); its interval is (L[i], H[i])
            m = 0.5 * (L[i] + H[i])
            mids.append(m)
            if 2 * (i + 1) <= n:  # children: left keeps lo (the test failed), right keeps hi (it passed)
                L += [L[i], m]
                H += [m, H[i]]
        mid = torch.stack(mids, 1)  # (E, n)
        q = q_prev.unsqueeze(1) + mid.unsqueeze(-1) * dq.unsqueeze(1)
        p = self._tcp(q.reshape(E * n, -1)).reshape(E, n, 3)
        good = (p - p0.unsqueeze(1)).norm(dim=-1) <= self.dp_max  # (E, n)
        node = torch.zeros(E, dtype=torch.long, device=lo.device)  # 0-based heap index
        ar = torch.arange(E, device=lo.device)
        for _ in range(d):
            g, m = good[ar, node], mid[ar, node]
            lo, hi = torch.where(g, m, lo), torch.where(g, hi, m)
            node = 2 * node + 1 + g.long()
        return lo, hi
