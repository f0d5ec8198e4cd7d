"""The nominal controller of Section III-D-3: batched damped-least-squares differential IK toward the target.

It runs in the data-collection rollouts (the safety critic estimates *its* future violations, Eq. 1) and
knows nothing about obstacles. It commands the residual joint target the env expects (``q_des = q + a``),
pre-compensating the first-order joint lag so that the joints move at the velocity it asks for, and keeps
that velocity inside the Table I speed limits (a margin below 0.8 x the joint limits and 0.5 m/s at the TCP).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .env import BatchedSim, State
from .kinematics import orientation_error


@dataclass(frozen=True)
class NominalConfig:
    """Gains [1/s], DLS damping (dimensionless, on a Jacobian in m and rad) and speed caps."""

    gain_pos: float = 3.0
    gain_rot: float = 2.0
    damping: float = 0.05
    joint_speed_fraction: float = 0.7
    tcp_speed_max_m_s: float = 0.4

    def __post_init__(self) -> None:
        if min(self.gain_pos, self.gain_rot, self.damping, self.tcp_speed_max_m_s) <= 0:
            raise ValueError("nominal: gains, damping and speed cap must be positive")
        if not 0 < self.joint_speed_fraction <= 1:
            raise ValueError("nominal: joint_speed_fraction must be in (0, 1]")


def nominal_action(sim: BatchedSim, state: State, cfg: NominalConfig = NominalConfig()) -> torch.Tensor:
    """State of E envs -> residual joint targets (E, dof) [rad] driving the TCP toward its target pose."""
    kin, dt = sim.kin, sim.cfg.control_dt_s
    T = kin.link_transforms(state.q)
    J = kin.jacobian(T)  # (E, 6, dof)
    # Desired TCP twist (E, 6): proportional to the pose error.
    err = torch.cat([cfg.gain_pos * (state.target_pos - T[:, -1, :3, 3]),
                     cfg.gain_rot * orientation_error(state.target_R, T[:, -1, :3, :3])], -1)
    v = err[:, :3]
    v = v * (cfg.tcp_speed_max_m_s / v.norm(dim=-1, keepdim=True).clamp_min(cfg.tcp_speed_max_m_s))
    err = torch.cat([v, err[:, 3:]], -1)
    # DLS: qdot = J^T (J J^T + lambda^2 I)^-1 twist
    A = J @ J.transpose(1, 2) + cfg.damping**2 * torch.eye(6, device=J.device)
    qdot = (J.transpose(1, 2) @ torch.linalg.solve(A, err.unsqueeze(-1))).squeeze(-1)
    # Uniform scaling keeps the direction while meeting both speed caps.
    vmax = cfg.joint_speed_fraction * kin.vmax
    s_joint = (qdot.abs() / vmax).max(dim=-1).values
    s_tcp = (J[:, :3] @ qdot.unsqueeze(-1)).squeeze(-1).norm(dim=-1) / cfg.tcp_speed_max_m_s
    qdot = qdot / torch.maximum(torch.maximum(s_joint, s_tcp), torch.ones_like(s_joint)).unsqueeze(-1)
    # The joints close (1 - exp(-dt / tau)) of the gap per step: command gap = wanted step / that fraction.
    alpha = 1.0 - math.exp(-dt / sim.cfg.joint_tau_s)
    return qdot * dt / alpha
