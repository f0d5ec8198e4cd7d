"""The MPPI baseline's cost terms (:mod:`cobotguard.control.mppi`), in the form of STORM's (Bhardwaj et al. 2022,
NVlabs/storm, its ``franka_reacher`` configuration), each *unscaled* and per sample and horizon step (N, H); the
config's weights scale them (``MppiConfig.weights``), and the discounted cost-to-go and the softmax weights
follow at the end of this module. Pure torch functions: tested on hand-built cases in ``tests/test_mppi.py``.
"""

from __future__ import annotations

import torch


def goal_position(p_tcp: torch.Tensor, p_goal: torch.Tensor) -> torch.Tensor:
    """TCP positions (N, H, 3) and the goal (3,) [m] -> distance ``||p - p_goal||`` (N, H) [m]."""
    return (p_tcp - p_goal).norm(dim=-1)


def goal_orientation(R_tcp: torch.Tensor, R_goal: torch.Tensor) -> torch.Tensor:
    """TCP rotations (N, H, 3, 3) and the goal's (3, 3) -> STORM's rotation error: the sum of the row norms of
    ``I - R_goal^T R`` (N, H) (0 at the goal; 2 sqrt(2) sin(theta / 2) per row turned by theta)."""
    E = torch.eye(3, device=R_tcp.device, dtype=R_tcp.dtype) - R_goal.transpose(0, 1) @ R_tcp
    return E.norm(dim=-1).sum(dim=-1)


def collision(clearance_m: torch.Tensor, threshold_m: float) -> torch.Tensor:
    """Clearances (N, H, P) [m] of the control spheres (scene distance minus radius; < 0 in contact) -> STORM's
    primitive-collision term (N, H): ``sum_p clamp(threshold - clearance_p, 0, 0.2) / 0.25``. Zero while every
    sphere keeps ``threshold`` clear; saturates 0.15 m inside (so one deep sphere does not swamp the rest)."""
    return ((threshold_m - clearance_m).clamp(0.0, 0.2) / 0.25).sum(dim=-1)


def joint_bounds(q_rad: torch.Tensor, qd_rad_s: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                 vmax: torch.Tensor, band: float) -> torch.Tensor:
    """Joint angles and speeds (N, H, dof), limits (dof,) -> STORM's bound term (N, H): the Euclidean norm of how
    far each angle and speed is outside its range shrunk by ``band`` of its half-width on each side (speeds in
    ``[-vmax, vmax]``). Zero inside the shrunk ranges."""
    mid, half = (upper + lower) / 2.0, (upper - lower) / 2.0 * (1.0 - band)
    over_q = ((q_rad - mid).abs() - half).clamp(min=0.0)
    over_v = (qd_rad_s.abs() - vmax * (1.0 - band)).clamp(min=0.0)
    return (over_q.square().sum(dim=-1) + over_v.square().sum(dim=-1)).sqrt()


def stop_speeds(dt_s: torch.Tensor, decel_rad_s2: float) -> torch.Tensor:
    """Step durations (H,) -> the speed (H,) from which a joint can still stop by the horizon's end at
    ``decel_rad_s2``: ``decel * sum_{k >= t} dt_k`` (STORM's stop cost, ``max_nlimit``)."""
    return decel_rad_s2 * dt_s.flip(0).cumsum(0).flip(0)


def stop(qd_rad_s: torch.Tensor, v_stop: torch.Tensor) -> torch.Tensor:
    """Joint speeds (N, H, dof), stoppable speeds (H,) -> ``sum_j relu(|qd_j| - v_stop)^2`` (N, H): a plan must
    be able to come to rest inside the horizon."""
    return (qd_rad_s.abs() - v_stop[:, None]).clamp(min=0.0).square().sum(dim=-1)


def discounted_cost_to_go(cost: torch.Tensor, gamma: float) -> torch.Tensor:
    """Per-step costs (N, H) -> discounted cost-to-go (N, H): ``C_t = sum_{k >= t} gamma^(k - t) c_k``."""
    g = gamma ** torch.arange(cost.shape[1], device=cost.device, dtype=cost.dtype)  # (H,)
    # C_t = gamma^-t sum_{k >= t} gamma^k c_k
    return (cost * g).flip(1).cumsum(1).flip(1) / g


def softmax_weights(total_cost: torch.Tensor, beta: float) -> torch.Tensor:
    """Sample costs (N,) -> MPPI weights (N,) ``w_i = exp(-C_i / beta) / sum_j exp(-C_j / beta)`` (shifted by the
    minimum inside softmax, so large costs do not underflow to a 0 / 0)."""
    return torch.softmax(-total_cost / beta, dim=0)
