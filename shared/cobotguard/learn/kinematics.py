"""Batched torch forward kinematics of the robot table: link frames, TCP, Jacobian, collision spheres, tool box.

Everything derives from :mod:`cobotguard.robot.table`; tests pin this FK to Pinocchio on the generated URDF,
to the numpy FK and to the published TCP checks. Frames: ``T_base_<link>`` (4, 4) homogeneous, base frame
z up. Batch dimension first: ``E`` environments.
"""

from __future__ import annotations

import numpy as np
import torch

from cobotguard.geometry import make_T, rpy_to_matrix
from cobotguard.robot.spheres import link_spheres
from cobotguard.robot.table import INDY7, RobotTable


class TorchKinematics:
    """Constant tensors of one robot table on one device, and the batched kinematics that use them.

    ``collision_links``: links whose primitives form the body-collision model (the base ``link0`` sits on
    the table and is excluded). ``render_primitives``: per link, the exact primitives the camera sees.
    """

    def __init__(self, robot: RobotTable = INDY7, device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float32, collision_links: tuple[str, ...] | None = None):
        self.robot = robot
        self.device = torch.device(device)
        self.dtype = dtype
        self.dof = robot.dof
        self.link_names = (robot.joints[0].parent,) + tuple(j.child for j in robot.joints)
        kw = dict(device=self.device, dtype=dtype)
        # Fixed joint origins T_parent_joint (dof, 4, 4); the chain is serial in table order.
        self.T_origin = torch.tensor(np.stack([make_T(rpy_to_matrix(j.rpy), j.xyz) for j in robot.joints]), **kw)
        self.tcp_offset = torch.tensor(robot.tcp_xyz, **kw)
        self.q_lower = torch.tensor(robot.lower_rad, **kw)
        self.q_upper = torch.tensor(robot.upper_rad, **kw)
        self.vmax = torch.tensor(robot.vmax_rad_s, **kw)
        self.q_home = torch.tensor(robot.q_home_rad, **kw)
        links = collision_links or self.link_names[1:]
        names, cen, rad = link_spheres(robot, tuple(links))
        idx = [self.link_names.index(n) for n in names]
        self.sphere_link = torch.tensor(idx, device=self.device, dtype=torch.long)  # (S,)
        self.sphere_centre_local = torch.tensor(cen, **kw)  # (S, 3) in its link frame
        self.sphere_radius = torch.tensor(rad, **kw)  # (S,)

    def link_transforms(self, q: torch.Tensor) -> torch.Tensor:
        """Joint angles ``q`` (E, dof) [rad] -> ``T_base_link`` (E, dof + 2, 4, 4): link0..link6, then tcp."""
        E = q.shape[0]
        c, s = torch.cos(q), torch.sin(q)
        Rz = torch.zeros(E, self.dof, 4, 4, device=q.device, dtype=q.dtype)
        Rz[..., 0, 0], Rz[..., 0, 1], Rz[..., 1, 0], Rz[..., 1, 1] = c, -s, s, c
        Rz[..., 2, 2] = 1.0
        Rz[..., 3, 3] = 1.0
        T = torch.eye(4, device=q.device, dtype=q.dtype).expand(E, 4, 4)
        out = [T]
        for i in range(self.dof):
            # T_base_child = T_base_parent @ T_parent_joint(origin) @ Rz(q_i)
            T = T @ self.T_origin[i] @ Rz[:, i]
            out.append(T)
        T_tcp = T.clone()
        T_tcp[:, :3, 3] = T[:, :3, 3] + T[:, :3, :3] @ self.tcp_offset
        out.append(T_tcp)
        return torch.stack(out, dim=1)

    def tcp(self, T_links: torch.Tensor) -> torch.Tensor:
        """Link transforms (E, dof + 2, 4, 4) -> ``T_base_tcp`` (E, 4, 4)."""
        return T_links[:, -1]

    def jacobian(self, T_links: torch.Tensor) -> torch.Tensor:
        """Geometric Jacobian of the TCP in the base frame (E, 6, dof): rows (v_x, v_y, v_z, w_x, w_y, w_z).

        Joint i turns about the z axis of link i+1 (same before and after its own rotation), through that
        link's origin: J_v = z_i x (p_tcp - p_i), J_w = z_i.
        """
        z = T_links[:, 1 : self.dof + 1, :3, 2]  # (E, dof, 3)
        p = T_links[:, 1 : self.dof + 1, :3, 3]
        p_tcp = T_links[:, -1, :3, 3].unsqueeze(1)
        Jv = torch.cross(z, p_tcp - p, dim=-1)
        return torch.cat([Jv, z], dim=-1).transpose(1, 2)

    def spheres(self, T_links: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Link transforms (E, dof + 2, 4, 4) -> collision sphere centres (E, S, 3) in base and radii (S,)."""
        T = T_links[:, self.sphere_link]  # (E, S, 4, 4)
        c = (T[..., :3, :3] @ self.sphere_centre_local.unsqueeze(-1)).squeeze(-1) + T[..., :3, 3]
        return c, self.sphere_radius


# Corner signs of a box, (8, 3), in a fixed order (x fastest).
BOX_CORNER_SIGNS = torch.tensor([[sx, sy, sz] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)],
                                dtype=torch.float32)


def tool_box_pose(T_tcp: torch.Tensor, offset: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """TCP pose (E, 4, 4) and tool offset (E, 3) in the TCP frame -> tool centre (E, 3) and R_base_tool (E, 3, 3)."""
    R = T_tcp[:, :3, :3]
    return T_tcp[:, :3, 3] + (R @ offset.unsqueeze(-1)).squeeze(-1), R


def tool_corners(T_tcp: torch.Tensor, size: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """TCP pose (E, 4, 4), tool full size (E, 3) and offset (E, 3) [TCP frame] -> the 8 corners (E, 8, 3) in base."""
    centre, R = tool_box_pose(T_tcp, offset)
    local = BOX_CORNER_SIGNS.to(size) * (size / 2.0).unsqueeze(1)  # (E, 8, 3)
    return centre.unsqueeze(1) + local @ R.transpose(1, 2)


def rotation_angle(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Rotations (E, 3, 3) x2 -> angle of R_a R_b^T (E,) [rad], i.e. 2 arccos(|w|) of the relative quaternion."""
    tr = (R_a * R_b).sum(dim=(-1, -2))  # trace(R_a R_b^T)
    return torch.arccos(((tr - 1.0) / 2.0).clamp(-1.0, 1.0))


def orientation_error(R_target: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Small-angle orientation error (E, 3) in base taking R to R_target: 0.5 * sum_k (r_k x r_target_k).

    Equals sin(angle) * axis; smooth everywhere except at exactly pi, which suits a DLS controller.
    """
    return 0.5 * torch.cross(R, R_target, dim=-2).sum(dim=-1)


def rpy_to_matrix_t(rpy: torch.Tensor) -> torch.Tensor:
    """Roll-pitch-yaw (..., 3) [rad], URDF convention R = Rz(y) Ry(p) Rx(r) -> rotations (..., 3, 3)."""
    r, p, y = rpy.unbind(-1)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    rows = [
        torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        torch.stack([-sp, cp * sr, cp * cr], -1),
    ]
    return torch.stack(rows, -2)


def axis_angle_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) [rad] -> rotations (..., 3, 3) (Rodrigues)."""
    angle = v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = v / angle
    K = torch.zeros(v.shape[:-1] + (3, 3), device=v.device, dtype=v.dtype)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K = K - K.transpose(-1, -2)
    a = angle.unsqueeze(-1)
    eye = torch.eye(3, device=v.device, dtype=v.dtype)
    return eye + a.sin() * K + (1.0 - a.cos()) * (K @ K)
