"""Batched forward kinematics of the robot table in torch, for the runtime's sampling controllers (the MPPI
baseline, :mod:`cobotguard.control.mppi`): link origins and rotations, the tcp pose and the collision spheres
(:mod:`cobotguard.robot.spheres`) of any number of configurations at once.

Derived from :mod:`cobotguard.robot.table` only (the training simulator has its own torch copy, which runtime
code must not import); ``tests/test_mppi.py`` pins it to the Pinocchio kinematics (``ArmKinematics``).

Frames: ``base`` (z up). Poses are kept as rotation (..., 3, 3) and translation (..., 3) rather than 4 x 4
matrices: each joint is a turn about its local z, so ``R_origin Rz(q)`` is two column mixes, not a matmul.
"""

from __future__ import annotations

import numpy as np
import torch

from cobotguard.geometry import rpy_to_matrix
from cobotguard.robot.spheres import link_spheres
from cobotguard.robot.table import INDY7, RobotTable


class TorchArm:
    """Constant tensors of one robot table on one device and dtype, and the batched FK that uses them.

    ``sphere_link[i]`` indexes the moving links ``link1 .. link<dof>`` (0 = link1) in :meth:`links` order."""

    def __init__(self, robot: RobotTable = INDY7, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32):
        self.robot, self.dof = robot, robot.dof
        self.device, self.dtype = torch.device(device), dtype
        kw = dict(device=self.device, dtype=dtype)
        # fixed joint origins in the parent frame: rotations (dof, 3, 3) and offsets (dof, 3)
        self.R_origin = torch.tensor(np.stack([rpy_to_matrix(j.rpy) for j in robot.joints]), **kw)
        self.t_origin = torch.tensor([j.xyz for j in robot.joints], **kw)
        self.t_tcp = torch.tensor(robot.tcp_xyz, **kw)  # in the tcp parent's (the last link's) frame
        if robot.tcp_parent != robot.joints[-1].child:
            raise ValueError(f"the tcp must ride on the last link {robot.joints[-1].child}, not {robot.tcp_parent}")
        link_names = [j.child for j in robot.joints]
        names, centres, radii = link_spheres(robot, tuple(link_names))
        self.sphere_link = torch.tensor([link_names.index(n) for n in names], device=self.device)  # (S,)
        self.sphere_local = torch.tensor(centres, **kw)  # (S, 3), each in its link's frame
        self.sphere_radius = torch.tensor(radii, **kw)  # (S,)
        # spheres come in link order (link_spheres): (link index, their slice) per link that has any
        self._by_link = [(k, slice(names.index(n), len(names) - names[::-1].index(n)))
                         for k, n in enumerate(link_names) if n in names]

    def links(self, q_rad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Joint angles (B, dof) [rad] -> ``R_base_link`` (B, dof, 3, 3) and ``p_base_link`` (B, dof, 3) of
        link1 .. link<dof> (joint i turns link i+1 about its own z)."""
        B = q_rad.shape[0]
        c, s = torch.cos(q_rad), torch.sin(q_rad)
        R = torch.eye(3, device=q_rad.device, dtype=q_rad.dtype).expand(B, 3, 3)
        p = torch.zeros(B, 3, device=q_rad.device, dtype=q_rad.dtype)
        Rs, ps = [], []
        for i in range(self.dof):
            # T_base_child = T_base_parent T_origin Rz(q_i): R_origin Rz(q) = [x c + y s, -x s + y c, z]
            Ro = self.R_origin[i]
            ci, si = c[:, i, None], s[:, i, None]
            local = torch.stack([Ro[:, 0] * ci + Ro[:, 1] * si, Ro[:, 1] * ci - Ro[:, 0] * si,
                                 Ro[:, 2].expand(B, 3)], dim=-1)  # (B, 3, 3), columns
            p = p + R @ self.t_origin[i]
            R = R @ local
            Rs.append(R)
            ps.append(p)
        return torch.stack(Rs, dim=1), torch.stack(ps, dim=1)

    def tcp(self, R_links: torch.Tensor, p_links: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Link poses from :meth:`links` -> ``R_base_tcp`` (B, 3, 3) and ``p_base_tcp`` (B, 3)."""
        R = R_links[:, -1]
        return R, p_links[:, -1] + R @ self.t_tcp

    def spheres(self, R_links: torch.Tensor, p_links: torch.Tensor) -> torch.Tensor:
        """Link poses from :meth:`links` -> collision sphere centres (B, S, 3) in base (radii: ``sphere_radius``)."""
        # per link, one (B, 3, 3) x (3, S_link) product: cheaper than gathering a rotation for every sphere
        return torch.cat([p_links[:, k, None] + self.sphere_local[idx] @ R_links[:, k].transpose(1, 2)
                          for k, idx in self._by_link], dim=1)

    def points_on_tcp(self, R_tcp: torch.Tensor, p_tcp: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
        """Points fixed to the tcp frame (P, 3) -> (B, P, 3) in base (the tool box's control points)."""
        return p_tcp.unsqueeze(1) + local @ R_tcp.transpose(1, 2)
