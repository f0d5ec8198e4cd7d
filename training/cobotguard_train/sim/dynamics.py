"""Joint dynamics of the training simulator: the MuJoCo sim's physics, batched in torch.

MuJoCo (the deployed sim) drives each arm joint with a position actuator, force = kp (ctrl - q) - kv qd,
plus passive damping, rotor armature and the links' inertia, gravity compensated, integrated at 500 Hz with
the damping implicit (``implicitfast``); the command path adds a velocity feed-forward from consecutive
targets, ctrl = q_des + kv/kp (q_des - q_des_prev) / dt (``SimWorld.apply_command``). Here the same:

    (M(q) + h D) qd' = M(q) qd + h kp (u - q),   q' = q + h qd',   D = kv + damping,

with M(q) the joint-space inertia built from the very rigid bodies the MJCF is generated from
(``cobotguard.robot.gen.arm_inertials``) plus the armature, held over the ``substeps`` of one control tick.
Coriolis forces are left out (small at <= 0.8 x the joint speed limits). ``tests/test_train_dynamics.py``
pins M(q) to MuJoCo's and compares tracking-error trajectories of the two sims; training randomizes the
masses, the gains and an action delay of 0..``max_delay_ticks`` ticks per episode (``sample_params``).
Shapes: E envs, dof = 6.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from cobotguard.robot import gen

from .kinematics import TorchKinematics


@dataclass(frozen=True)
class JointDynamicsConfig:
    substeps: int = 10  # 500 Hz at 50 Hz control: MuJoCo's physics rate
    mass_scale: tuple[float, float] = (0.8, 1.25)  # per episode, all bodies together, uniform
    gain_scale: tuple[float, float] = (0.8, 1.25)  # per episode, kp and kv of each joint separately
    max_delay_ticks: int = 2  # per episode, uniform in {0, .., max}

    def __post_init__(self) -> None:
        if self.substeps < 1 or self.max_delay_ticks < 0:
            raise ValueError("dynamics: substeps >= 1 and max_delay_ticks >= 0")
        for lo, hi in (self.mass_scale, self.gain_scale):
            if not 0 < lo <= hi:
                raise ValueError("dynamics: scale ranges must be 0 < lo <= hi")


class DynamicsParams(NamedTuple):
    """Per-env physical parameters of one episode: mass scale (E,), kp and kv (E, dof), delay (E,) ticks."""

    mass_scale: torch.Tensor
    kp: torch.Tensor
    kv: torch.Tensor
    delay: torch.Tensor


class ArmDynamics:
    def __init__(self, kin: TorchKinematics, cfg: JointDynamicsConfig | None = None):
        self.kin, self.cfg = kin, cfg or JointDynamicsConfig()
        kw = dict(device=kin.device, dtype=kin.dtype)
        bodies = gen.arm_inertials(kin.robot)
        self.frame = torch.tensor([b[0] for b in bodies], device=kin.device)  # (N,)
        self.mass = torch.tensor([b[1] for b in bodies], **kw)  # (N,)
        self.com = torch.tensor(np.stack([b[2] for b in bodies]), **kw)  # (N, 3) in its frame
        self.inertia = torch.tensor(np.stack([b[3] for b in bodies]), **kw)  # (N, 3) diagonal, its frame
        self.kp = torch.tensor(gen.KP, **kw)
        self.kv = torch.tensor(gen.KV, **kw)
        self.ff_gain = self.kv / self.kp  # the command side's feed-forward gain (the nominal gains)
        self.damping = torch.full((kin.dof,), gen.JOINT_DAMPING, **kw)
        self.armature = torch.full((kin.dof,), gen.ARMATURE, **kw)
        dof = kin.dof
        # moves[n, j]: joint j moves body n (joint j turns frame j + 1 and everything after it)
        self.moves = (torch.arange(dof, device=kin.device)[None] < self.frame[:, None]).to(kin.dtype)

    def mass_matrix(self, T_links: torch.Tensor) -> torch.Tensor:
        """Link transforms (E, dof + 2, 4, 4) -> joint-space inertia (E, dof, dof), armature included."""
        dof = self.kin.dof
        T = T_links[:, self.frame]  # (E, N, 4, 4)
        R = T[..., :3, :3]
        p = T[..., :3, 3] + (R @ self.com.unsqueeze(-1)).squeeze(-1)  # CoM in base (E, N, 3)
        z = T_links[:, 1 : dof + 1, :3, 2]  # joint axes (E, dof, 3)
        o = T_links[:, 1 : dof + 1, :3, 3]
        Jv = torch.cross(z[:, None], p[:, :, None] - o[:, None], dim=-1) * self.moves[None, :, :, None]  # (E,N,dof,3)
        Jw = z[:, None] * self.moves[None, :, :, None]
        I_world = R @ torch.diag_embed(self.inertia) @ R.transpose(-1, -2)  # (E, N, 3, 3)
        M = torch.einsum("n,enja,enka->ejk", self.mass, Jv, Jv)
        M = M + torch.einsum("enja,enab,enkb->ejk", Jw, I_world, Jw)
        return M + torch.diag_embed(self.armature).expand_as(M)

    def nominal_params(self, E: int) -> DynamicsParams:
        ones = torch.ones(E, device=self.kin.device, dtype=self.kin.dtype)
        return DynamicsParams(ones, self.kp.expand(E, -1).clone(), self.kv.expand(E, -1).clone(),
                              torch.zeros(E, device=self.kin.device, dtype=torch.long))

    def sample_params(self, E: int, gen_: torch.Generator | None = None) -> DynamicsParams:
        """One episode's randomized parameters for E envs."""
        c, dev, dt = self.cfg, self.kin.device, self.kin.dtype

        def u(lo, hi, *shape):
            return lo + (hi - lo) * torch.rand(*shape, device=dev, dtype=dt, generator=gen_)

        dof = self.kin.dof
        delay = torch.randint(0, c.max_delay_ticks + 1, (E,), device=dev, generator=gen_)
        return DynamicsParams(u(*c.mass_scale, E), self.kp * u(*c.gain_scale, E, dof),
                              self.kv * u(*c.gain_scale, E, dof), delay)

    def step(self, q: torch.Tensor, qd: torch.Tensor, q_des: torch.Tensor, q_des_prev: torch.Tensor,
             params: DynamicsParams, dt_s: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Advance one control tick: q, qd (E, dof) with the target q_des (the previous one q_des_prev, for the
        feed-forward) -> q, qd after ``dt_s``."""
        n = self.cfg.substeps
        h = dt_s / n
        u = q_des + self.ff_gain * (q_des - q_des_prev) / dt_s
        M = self.mass_matrix(self.kin.link_transforms(q)) * params.mass_scale[:, None, None]
        M = M + torch.diag_embed(self.armature * (1.0 - params.mass_scale[:, None]))  # armature is not scaled
        A = M + h * torch.diag_embed(params.kv + self.damping)
        LU, piv = torch.linalg.lu_factor(A)
        for _ in range(n):
            rhs = (M @ qd.unsqueeze(-1)).squeeze(-1) + h * params.kp * (u - q)
            qd = torch.linalg.lu_solve(LU, piv, rhs.unsqueeze(-1)).squeeze(-1)
            q = q + h * qd
        return q, qd
