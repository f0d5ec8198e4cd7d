"""Decoded bus messages -> what the dashboard's 3D view draws. Pure numpy; frames and units in names.

All outputs are in the robot ``base`` frame (z up, origin at the base on the table top), metres.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cobotguard.geometry import matrix_to_quat, matrix_to_rpy, quat_to_matrix, rpy_to_matrix
from cobotguard.interface import messages as M
from cobotguard.interface.commands import Tool
from cobotguard.robot.kinematics import tcp_pose
from cobotguard.scenario import Obstacle, ScenarioError, parse_obstacles

# One unit cube (edge 1, centred at the origin): the single mesh instanced for every voxel.
CUBE_VERTICES = np.array(
    [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=np.float32
)
CUBE_FACES = np.array(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
    dtype=np.uint32,
)


@dataclass(frozen=True)
class VoxelView:
    """Occupied voxels of a grid, ready for ``add_batched_meshes_simple``.

    ``positions_m`` (N, 3) float32 voxel centres in base; ``values`` (N,) uint8 occupancy; ``voxel_m`` edge;
    ``total`` occupied voxels before the ``max_voxels`` cap (N < total when capped)."""

    positions_m: np.ndarray
    values: np.ndarray
    voxel_m: float
    total: int


def voxel_view(grid, threshold: int = 128, max_voxels: int = 20_000) -> VoxelView:
    """``messages.VoxelGrid`` -> centres of voxels with occupancy >= ``threshold`` (0..255).

    Centre of voxel (i, j, k) = origin_m + (ijk + 0.5) * voxel_m (``origin_m`` is the grid's lower corner).
    Raises :class:`messages.DecodeError` for a malformed grid."""
    occ = M.voxel_array(grid)
    origin = M.finite_vector(grid.origin_m, 3, "VoxelGrid.origin_m")
    voxel_m = float(grid.voxel_m)
    if not np.isfinite(voxel_m) or voxel_m <= 0:
        raise M.DecodeError(f"VoxelGrid.voxel_m must be > 0, got {voxel_m}")
    idx = np.argwhere(occ >= threshold)  # (N, 3) ijk, C order as in the message
    total = len(idx)
    if total > max_voxels:  # keep the view responsive: an evenly spread subset, never a truncated corner
        idx = idx[np.linspace(0, total - 1, max_voxels).astype(np.int64)]
    values = occ[idx[:, 0], idx[:, 1], idx[:, 2]] if len(idx) else np.zeros(0, np.uint8)
    centres = (origin + (idx + 0.5) * voxel_m).astype(np.float32)
    return VoxelView(centres, values, voxel_m, total)


def depth_points(frame, stride: int = 4, max_points: int = 10_000, min_z_m: float | None = None) -> np.ndarray:
    """``messages.DepthFrame`` -> (N, 3) float32 points in base from every ``stride``-th pixel with a return,
    at most ``max_points`` (evenly spread), only those above ``min_z_m`` (base z, e.g. to hide the table top).

    Pinhole with the frame's own intrinsics and pose (so the real camera works the same as the sim's):
    p_cam = z * ((u - cx) / fx, (v - cy) / fy, 1); p_base = R_base_cam p_cam + p_base_cam."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    depth_m = M.depth_image(frame)
    K = M.finite_vector([frame.fx, frame.fy, frame.cx, frame.cy], 4, "DepthFrame intrinsics")
    if K[0] <= 0 or K[1] <= 0:
        raise M.DecodeError(f"DepthFrame: focal lengths must be > 0, got {K[:2].tolist()}")
    p_base_cam = M.finite_vector(frame.p_base_cam_m, 3, "DepthFrame.p_base_cam_m")
    q = M.finite_vector(frame.q_base_cam_wxyz, 4, "DepthFrame.q_base_cam_wxyz")
    if np.linalg.norm(q) < 1e-6:
        raise M.DecodeError("DepthFrame.q_base_cam_wxyz is not a rotation")
    sub = depth_m[::stride, ::stride]
    vs, us = np.nonzero(sub > 0)
    z = sub[vs, us].astype(np.float64)
    u, v = us * stride, vs * stride  # back to full-resolution pixel coordinates
    p_cam = np.stack([(u - K[2]) / K[0] * z, (v - K[3]) / K[1] * z, z], axis=1)
    p_base = p_cam @ quat_to_matrix(q).T + p_base_cam
    if min_z_m is not None:
        p_base = p_base[p_base[:, 2] > min_z_m]
    if len(p_base) > max_points:
        p_base = p_base[np.linspace(0, len(p_base) - 1, max_points).astype(np.int64)]
    return p_base.astype(np.float32)


def height_colors(points_m: np.ndarray, z_lo_m: float = 0.0, z_hi_m: float = 0.8) -> np.ndarray:
    """(N, 3) points -> (N, 3) uint8 colours by height: teal at ``z_lo_m`` (the table) to amber at ``z_hi_m``."""
    t = np.clip((points_m[:, 2] - z_lo_m) / (z_hi_m - z_lo_m), 0.0, 1.0)[:, None]
    lo, hi = np.array([40, 170, 190]), np.array([250, 190, 60])
    return (lo + t * (hi - lo)).astype(np.uint8)


def tool_box_pose(q_rad, tool: Tool) -> tuple[np.ndarray, np.ndarray]:
    """Joint angles (6,) and the tool box (in the TCP frame) -> centre (3,) [m] and orientation wxyz (4,) in base.

    The box's centre is ``T_base_tcp @ offset``; its axes are the TCP frame's."""
    T_base_tcp = tcp_pose(q_rad)
    centre = T_base_tcp[:3, :3] @ np.asarray(tool.offset, dtype=float) + T_base_tcp[:3, 3]
    return centre, matrix_to_quat(T_base_tcp[:3, :3])


def goal_wxyz(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw (3,) [rad] -> quaternion wxyz (4,) (the goal gizmo's orientation)."""
    return matrix_to_quat(rpy_to_matrix(rpy))


def goal_rpy(wxyz) -> np.ndarray:
    """Gizmo quaternion wxyz (4,) -> URDF roll-pitch-yaw (3,) [rad] for ``cmd/goal``."""
    return matrix_to_rpy(quat_to_matrix(wxyz))


def obstacles_from_status(sim_status: dict | None, age_s: float = 0.0,
                          max_age_s: float = float("inf")) -> tuple[Obstacle, ...]:
    """The sim status' ``obstacles`` (positions when it answered) -> validated obstacles moved on by their
    constant velocity for ``age_s`` (the answer's age), so moving obstacles are drawn between the status
    polls where the sim has them now; () if absent or malformed, or if the answer is older than
    ``max_age_s`` (a sim that stopped answering is not guessed at)."""
    if not sim_status or not isinstance(sim_status.get("obstacles"), list) or age_s > max_age_s:
        return ()
    try:
        obs = parse_obstacles(sim_status["obstacles"])
    except ScenarioError:
        return ()
    if age_s <= 0.0:
        return obs
    moved = []
    for ob in obs:
        try:
            moved.append(replace(ob, position=tuple(ob.position_at(age_s).tolist())))
        except ScenarioError:  # moved on out of the range an obstacle may have: far off the cell, not drawn
            continue
    return tuple(moved)
