"""Table I of the paper: the cost indicators and the reward terms (returned unscaled, as dicts).

Costs are indicator functions (float 0/1, shape (E,)); the reward terms are the expressions of Table I
without their scale factors, which live in :class:`~cobotguard_train.sim.config.RewardScales`. The cost
thresholds are the robot table's (``joint_speed_fraction``, ``tcp_speed_max_m_s``, ``tool_margin_m``), the same
numbers the MuJoCo sim's ground truth and the deployed safety filter use.

The collision rule is the MuJoCo sim's (``cobotguard.sim.world``; ``tests/test_train_mujoco.py`` pins the two
on shared configurations): links 1-6 are the *body* (their collision spheres against the scene SDF, any mode);
the gripper (palm and finger boxes) and the tool box are the *tool*: a gripper box penetrating the scene or a
tool-box corner closer than ``tool_margin_m`` is a tool-region violation, counted in Protective mode only.
"""

from __future__ import annotations

import torch
from cobotguard.robot.table import INDY7, RobotTable

from .config import RewardScales
from .kinematics import rotation_angle
from .scene import Scene, scene_sdf


def box_surface_points(centre: torch.Tensor, half: torch.Tensor, n: int = 3) -> torch.Tensor:
    """Boxes (G, 3) centre and half extents in one frame -> points (G * P, 3) of an n x n x n lattice on each
    box's surface (n = 3: the 8 corners, 12 edge midpoints and 6 face centres, P = 26)."""
    ticks = range(n)  # lattice index k -> -1 + 2 k / (n - 1); on the surface: some index at 0 or n - 1
    nodes = [(i, j, k) for i in ticks for j in ticks for k in ticks if {0, n - 1} & {i, j, k}]
    g = torch.tensor(nodes, device=centre.device, dtype=centre.dtype) * (2.0 / (n - 1)) - 1.0
    return (centre[:, None] + g[None] * half[:, None]).reshape(-1, 3)


def gripper_points(T_tcp: torch.Tensor, grip_centre: torch.Tensor, grip_half: torch.Tensor) -> torch.Tensor:
    """Surface points (E, P, 3) in base of the gripper boxes (grip_centre, grip_half (G, 3), TCP frame) at the
    TCP poses T_tcp (E, 4, 4): the points :func:`gripper_clearance` tests."""
    p = box_surface_points(grip_centre, grip_half)  # (P, 3) in the TCP frame
    return T_tcp[:, None, :3, 3] + p @ T_tcp[:, :3, :3].transpose(1, 2)


def gripper_clearance(scene: Scene, T_tcp: torch.Tensor, grip_centre: torch.Tensor,
                      grip_half: torch.Tensor) -> torch.Tensor:
    """Smallest scene SDF (E,) [m] over surface points of the gripper boxes (< 0: a box penetrates an obstacle
    or the table). T_tcp (E, 4, 4); grip_centre, grip_half (G, 3) in the TCP frame (palm and finger pads).

    Sampling the surface rather than the corners only also catches an obstacle edge across a box face; the
    obstacles are at least 4 cm across and the finger pads 1.2-5 cm, so a contact that no lattice point sees
    is a graze of a few mm (the MuJoCo comparison agrees on every sampled configuration)."""
    return scene_sdf(scene, gripper_points(T_tcp, grip_centre, grip_half)).min(dim=-1).values


def cost_indicators(sphere_clearance: torch.Tensor, corner_esdf: torch.Tensor, grip_clearance: torch.Tensor,
                    protective: torch.Tensor, ee_speed: torch.Tensor, qdot: torch.Tensor, vmax: torch.Tensor,
                    robot: RobotTable = INDY7) -> dict[str, torch.Tensor]:
    """Table I costs, each (E,) float in {0, 1}, with the thresholds of ``robot``.

    sphere_clearance (E, S): scene SDF at each body (links 1-6) collision sphere minus its radius [m] (< 0:
    contact); corner_esdf (E, 8): scene ESDF at the tool box corners [m]; grip_clearance (E,): scene SDF of the
    gripper boxes (:func:`gripper_clearance`, < 0: contact); protective (E,) bool; ee_speed (E,) [m/s];
    qdot (E, dof) [rad/s]; vmax (dof,) [rad/s].
    """
    tool = (grip_clearance < 0) | (corner_esdf.min(dim=-1).values < robot.tool_margin_m)
    return {
        "collision": (sphere_clearance.min(dim=-1).values < 0).float(),
        "tool_violation": (protective & tool).float(),
        "ee_speed": (ee_speed > robot.tcp_speed_max_m_s).float(),
        "joint_speed": (qdot.abs() > robot.joint_speed_fraction * vmax).any(dim=-1).float(),
    }


def reward_terms(p: torch.Tensor, p_target: torch.Tensor, R: torch.Tensor, R_target: torch.Tensor,
                 q_des: torch.Tensor, q_des_1: torch.Tensor, q_des_2: torch.Tensor,
                 fine_std_m: float = 0.1) -> dict[str, torch.Tensor]:
    """Table I reward terms, unscaled, each (E,), plus ``position_fine`` (ours, weight 0 unless set).

    p, p_target (E, 3) TCP and target position [m]; R, R_target (E, 3, 3); q_des, q_des_1, q_des_2 (E, dof):
    the joint targets at t, t-1, t-2 [rad]; fine_std_m: the length scale of ``position_fine``.
    """
    d2 = ((p_target - p) ** 2).sum(-1)
    return {
        # 1.0 - clip(|p_target - p|^2, 0, 1)
        "position_tracking": 1.0 - d2.clamp(0.0, 1.0),
        # 1 - tanh(|p_target - p| / std): steep where Table I's term is flat, within a few std of the target
        # (the fine reaching kernel of Isaac Lab's reach task; docs/policy.md, "The reaching teacher")
        "position_fine": 1.0 - torch.tanh(torch.sqrt(d2 + 1e-12) / fine_std_m),
        # 1.0 - 2 arccos(|(q q_target^-1)_w|): 2 arccos(|w|) is the angle of the relative rotation.
        "orientation_tracking": 1.0 - rotation_angle(R, R_target),
        "smoothness_1": ((q_des - q_des_1) ** 2).sum(-1),
        "smoothness_2": ((q_des - 2.0 * q_des_1 + q_des_2) ** 2).sum(-1),
    }


def total_reward(terms: dict[str, torch.Tensor], scales: RewardScales) -> torch.Tensor:
    """Scaled sum of the reward terms (E,)."""
    return sum(getattr(scales, k) * v for k, v in terms.items())  # type: ignore[return-value]
