"""Table I of the paper: the cost indicators and the reward terms (returned unscaled, as dicts).

Costs are indicator functions (float 0/1, shape (E,)); the reward terms are the expressions of Table I
without their scale factors, which live in :class:`~cobotguard_train.sim.config.RewardScales`. The cost
thresholds are the robot table's (``joint_speed_fraction``, ``tcp_speed_max_m_s``, ``tool_margin_m``), the same
numbers the MuJoCo sim's ground truth and the deployed safety filter use.
"""

from __future__ import annotations

import torch
from cobotguard.robot.table import INDY7, RobotTable

from .config import RewardScales
from .kinematics import rotation_angle


def cost_indicators(sphere_clearance: torch.Tensor, corner_esdf: torch.Tensor, protective: torch.Tensor,
                    ee_speed: torch.Tensor, qdot: torch.Tensor, vmax: torch.Tensor,
                    robot: RobotTable = INDY7) -> dict[str, torch.Tensor]:
    """Table I costs, each (E,) float in {0, 1}, with the thresholds of ``robot``.

    sphere_clearance (E, S): scene SDF at each body collision sphere minus its radius [m] (< 0: contact);
    corner_esdf (E, 8): scene ESDF at the tool box corners [m]; protective (E,) bool; ee_speed (E,) [m/s];
    qdot (E, dof) [rad/s]; vmax (dof,) [rad/s].
    """
    return {
        "collision": (sphere_clearance.min(dim=-1).values < 0).float(),
        "tool_violation": (protective & (corner_esdf.min(dim=-1).values < robot.tool_margin_m)).float(),
        "ee_speed": (ee_speed > robot.tcp_speed_max_m_s).float(),
        "joint_speed": (qdot.abs() > robot.joint_speed_fraction * vmax).any(dim=-1).float(),
    }


def reward_terms(p: torch.Tensor, p_target: torch.Tensor, R: torch.Tensor, R_target: torch.Tensor,
                 q_des: torch.Tensor, q_des_1: torch.Tensor, q_des_2: torch.Tensor) -> dict[str, torch.Tensor]:
    """Table I reward terms, unscaled, each (E,).

    p, p_target (E, 3) TCP and target position [m]; R, R_target (E, 3, 3); q_des, q_des_1, q_des_2 (E, dof):
    the joint targets at t, t-1, t-2 [rad].
    """
    return {
        # 1.0 - clip(|p_target - p|^2, 0, 1)
        "position_tracking": 1.0 - ((p_target - p) ** 2).sum(-1).clamp(0.0, 1.0),
        # 1.0 - 2 arccos(|(q q_target^-1)_w|): 2 arccos(|w|) is the angle of the relative rotation.
        "orientation_tracking": 1.0 - rotation_angle(R, R_target),
        "smoothness_1": ((q_des - q_des_1) ** 2).sum(-1),
        "smoothness_2": ((q_des - 2.0 * q_des_1 + q_des_2) ** 2).sum(-1),
    }


def total_reward(terms: dict[str, torch.Tensor], scales: RewardScales) -> torch.Tensor:
    """Scaled sum of the reward terms (E,)."""
    return sum(getattr(scales, k) * v for k, v in terms.items())  # type: ignore[return-value]
