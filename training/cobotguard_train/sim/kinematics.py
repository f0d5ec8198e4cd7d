"""The training simulator's kinematics: :mod:`cobotguard.learn.kinematics` (in the shared library since the policy
service computes a policy's clearance features from an occupancy grid with it, ``cobotguard.learn.clearance``)."""

from cobotguard.learn.kinematics import (  # noqa: F401  (re-exported: the simulator's kinematics are these)
    BOX_CORNER_SIGNS,
    TorchKinematics,
    axis_angle_to_matrix,
    orientation_error,
    rotation_angle,
    rpy_to_matrix_t,
    tool_box_pose,
    tool_corners,
)
