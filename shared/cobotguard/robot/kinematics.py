"""Forward kinematics straight from the robot table (numpy), for checks and light-weight consumers.

The runtime IK uses Pinocchio on the generated URDF; the training simulator has a batched torch copy.
Tests pin all three together.
"""

from __future__ import annotations

import numpy as np

from cobotguard.geometry import make_T, rot_z, rpy_to_matrix
from cobotguard.robot.table import INDY7, RobotTable


def link_transforms(q_rad, robot: RobotTable = INDY7) -> dict[str, np.ndarray]:
    """(dof,) joint angles -> {link name: (4, 4) T_base_link}, plus ``tcp``."""
    q = np.asarray(q_rad, dtype=float)
    out = {robot.joints[0].parent: np.eye(4)}
    for i, j in enumerate(robot.joints):
        T_origin = make_T(rpy_to_matrix(j.rpy), j.xyz)
        out[j.child] = out[j.parent] @ T_origin @ make_T(rot_z(q[i]), np.zeros(3))
    out["tcp"] = out[robot.tcp_parent] @ make_T(np.eye(3), robot.tcp_xyz)
    return out


def tcp_pose(q_rad, robot: RobotTable = INDY7) -> np.ndarray:
    """(dof,) joint angles -> (4, 4) T_base_tcp."""
    return link_transforms(q_rad, robot)["tcp"]
