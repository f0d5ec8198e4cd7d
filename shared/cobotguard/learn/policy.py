"""The collision-avoidance policy of the paper (Sections III-C-2 and III-D-3): a Gaussian MLP actor over the
frozen perception encoder's latent and proprioception, giving joint-position residuals at 50 Hz.

Action (Section III-C-2): ``q_des = q + a`` with ``a = action_scale_rad * clip(u, -action_clip, action_clip)``,
u the actor's output (Gaussian in training; its mean when deployed).

Observation, one vector per robot (:func:`policy_observation`, ``OBS_DIM`` values), in this order:
- the measured joint positions of the last ``JOINT_HISTORY`` ticks, newest first [rad];
- the previous action u (the actor's own last output, before clipping and scaling);
- the perception latent (``latent_dim`` values);
- the target TCP pose in the base frame: position [m] and orientation as the first two columns of its
  rotation matrix (continuous, unlike the paper's Euler angles, which wrap at roll = pi where half of the
  targets lie);
- the TCP pose from forward kinematics of the newest joint positions, in the same form (a function of the
  joint history, computed once here instead of learnt);
- the mode (1 = Protective, 0 = Engage) and the tool box, size and offset [m, TCP frame].
The actor normalizes the vector with running statistics frozen at the end of training (stored in the model
file), so the deployed policy sees its inputs exactly as trained.

A policy with ``clearance_input`` > 0 (:class:`ClearanceFront`) takes the same observation, latent included, but
its MLP reads, in the latent's place, the clearance features that a frozen copy of the perception model's
clearance head predicts from that latent and the proprioception: an estimate of the privileged teacher's own
input (docs/policy.md, "The student on predicted clearances"), so that the teacher's weights apply to it as
they are and distillation starts from the teacher instead of from nothing.

Imports torch: import this module lazily (the policy service and training do; router, sim and ik never).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from cobotguard.learn.clearance import OCCUPANCY_CUBE_HALF_M
from cobotguard.learn.perception import PROPRIO_DIM, rotation_6d

JOINT_HISTORY = 3
DOF = 6
TOOL_DIM = 6  # size (3) + offset (3)


def obs_dim(latent_dim: int) -> int:
    return DOF * JOINT_HISTORY + DOF + latent_dim + 9 + 9 + 1 + TOOL_DIM


@dataclass(frozen=True)
class PolicyConfig:
    latent_dim: int = 128
    hidden: tuple[int, ...] = (256, 128, 64)
    action_scale_rad: float = 0.05
    action_clip: float = 2.0
    init_std: float = 0.2  # exploration noise 0.01 rad: at 0.5 the noise alone trips the EE-speed cost (docs/policy.md)
    clearance_input: int = 0
    """0: the MLP reads the latent. N > 0: it reads, in the latent's place, the N features that a frozen copy of
    the perception model's clearance head predicts from the latent and the proprioception (:class:`ClearanceFront`)."""
    clearance_hidden: int = 256
    """hidden width of that head (the perception model's ``critic_hidden``)"""
    occupancy_input: bool = False
    """True: the latent's slot holds, instead of a latent, the clearance features that
    :class:`cobotguard.learn.clearance.OccupancyFeatures` computes from the perception model's decoded occupancy
    grid and the joints (``latent_dim`` = their number): the privileged teacher's input from what the robot sees
    (``cobotguard train distill --student-input occupancy``); the policy service then reads
    ``perception/occupancy``, not ``perception/latent``"""
    occupancy_cube_half_m: float = OCCUPANCY_CUBE_HALF_M
    """an occupancy policy's occupied cell as a cube of this half side (``learn.clearance.OccupancySDF``)"""
    occupancy_threshold: float = 0.5
    """an occupancy policy's cell counts as occupied where the decoded probability is at least this (0.5: the
    bus grids' own reading, ``perception.grid``); the perception model's weighted loss dilates obstacles by about
    a cell on both sims' frames (docs/perception.md, ``bench/perception_dilation.py``), which a higher threshold
    undoes"""
    occupancy_change_ticks: int = 1
    """an occupancy policy's change feature: each clearance's change per tick over this many ticks
    (``learn.clearance.ClearanceWindow``). 1 is the one-tick change, which jumps on the tick a depth frame lands;
    the camera's period (3) reads an obstacle's speed at every tick"""

    def __post_init__(self) -> None:
        if self.latent_dim < 0 or not self.hidden or min(self.hidden) < 1:
            raise ValueError("latent_dim >= 0 and hidden layers of >= 1 unit")
        if self.action_scale_rad <= 0 or self.action_clip <= 0 or self.init_std <= 0:
            raise ValueError("action_scale_rad, action_clip and init_std must be positive")
        if self.clearance_input < 0 or self.clearance_hidden < 1:
            raise ValueError("clearance_input >= 0 and clearance_hidden >= 1")
        if self.clearance_input and self.latent_dim == 0:
            raise ValueError("a clearance front reads a latent: latent_dim must be > 0")
        if not 0.0 <= self.occupancy_cube_half_m <= 0.025:
            raise ValueError(f"occupancy_cube_half_m in [0, 0.025] (half a voxel), got {self.occupancy_cube_half_m}")
        if int(self.occupancy_change_ticks) != self.occupancy_change_ticks or self.occupancy_change_ticks < 1:
            raise ValueError(f"occupancy_change_ticks >= 1 whole ticks, got {self.occupancy_change_ticks}")
        if not 0.0 < self.occupancy_threshold < 1.0:
            raise ValueError(f"occupancy_threshold in (0, 1), got {self.occupancy_threshold}")
        if self.occupancy_input and self.clearance_input:
            raise ValueError("occupancy_input and clearance_input exclude each other (one input in the latent's slot)")

    @property
    def obs_dim(self) -> int:
        """the observation's size (:func:`policy_observation`), latent included"""
        return obs_dim(self.latent_dim)

    @property
    def mlp_input_dim(self) -> int:
        """what the normalizer and the MLP read: the observation, with the clearance features in the latent's
        place when ``clearance_input``"""
        return obs_dim(self.clearance_input or self.latent_dim)

    def to_dict(self) -> dict:
        return asdict(self)


def policy_observation(q_hist: torch.Tensor, prev_action: torch.Tensor, latent: torch.Tensor,
                       goal_pos: torch.Tensor, goal_R: torch.Tensor, tcp_pos: torch.Tensor, tcp_R: torch.Tensor,
                       protective: torch.Tensor, tool_size: torch.Tensor, tool_offset: torch.Tensor) -> torch.Tensor:
    """q_hist (B, JOINT_HISTORY, 6) newest first [rad]; prev_action (B, 6); latent (B, L); goal and TCP pose
    (B, 3) [m] and (B, 3, 3), base frame; protective (B,) bool; tool size and offset (B, 3) -> (B, obs_dim(L))."""
    B = q_hist.shape[0]
    dt = q_hist.dtype
    return torch.cat([q_hist[:, :JOINT_HISTORY].reshape(B, -1), prev_action.to(dt), latent.to(dt), goal_pos.to(dt),
                      rotation_6d(goal_R).to(dt), tcp_pos.to(dt), rotation_6d(tcp_R).to(dt),
                      protective.to(dt)[:, None], tool_size.to(dt), tool_offset.to(dt)], -1)


def with_latent(obs: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
    """An observation (B, obs_dim(L)) with its latent slot replaced by ``latent`` (B, L) (differentiably)."""
    a = _LATENT_AT
    return torch.cat([obs[:, :a], latent.to(obs.dtype), obs[:, a + latent.shape[1]:]], -1)


class RunningNorm(nn.Module):
    """Running mean and variance of the observation (parallel-batch update); frozen when not training."""

    def __init__(self, dim: int, eps: float = 1e-2, clip: float = 5.0):
        super().__init__()
        self.eps, self.clip = eps, clip
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros(()))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        n = x.shape[0]
        m, v = x.mean(0), x.var(0, unbiased=False)
        tot = self.count + n
        delta = m - self.mean
        self.mean += delta * n / tot
        self.var = (self.var * self.count + v * n + delta**2 * self.count * n / tot) / tot
        self.count = tot

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / torch.sqrt(self.var + self.eps)).clamp(-self.clip, self.clip)


def mlp(sizes: list[int], out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ELU()]
    layers.append(nn.Linear(sizes[-1], out))
    return nn.Sequential(*layers)


_LATENT_AT = DOF * JOINT_HISTORY + DOF  # where the latent starts in the observation
_GOAL_DIM = 3 + 6  # goal position and rotation (6-D), right after the latent
_TCP_DIM = 3 + 6


class ClearanceFront(nn.Module):
    """A frozen copy of a perception model's clearance head (``PerceptionNet.clearance_head``: latent and
    proprioception -> ``n`` scaled clearance features) and the scale that turns its output into the features'
    units (``scale``: per feature, metres for clearances). Its weights are set from the perception model when a
    policy is built on it (training) and are part of the policy file; they are never trained here."""

    def __init__(self, latent_dim: int, hidden: int, n: int):
        super().__init__()
        self.latent_dim = latent_dim
        self.head = nn.Sequential(nn.Linear(latent_dim + PROPRIO_DIM, hidden), nn.ELU(), nn.Linear(hidden, n))
        self.register_buffer("scale", torch.ones(n))
        self.requires_grad_(False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, obs_dim(latent_dim)) -> the observation with the predicted features in the latent's place. The
        head's proprioception (``perception.proprio_vector``'s layout) is taken from the observation itself."""
        a, b = _LATENT_AT, _LATENT_AT + self.latent_dim
        latent, rest = obs[:, a:b], obs[:, b:]
        proprio = torch.cat([obs[:, :DOF * JOINT_HISTORY], rest[:, :_GOAL_DIM], rest[:, _GOAL_DIM + _TCP_DIM:]], -1)
        feats = self.head(torch.cat([latent, proprio], -1)) * self.scale
        return torch.cat([obs[:, :a], feats, rest], -1)


class Actor(nn.Module):
    """[Clearance front +] normalizer + MLP -> the Gaussian's mean (B, 6); a state-independent learnable log std."""

    def __init__(self, cfg: PolicyConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or PolicyConfig()
        self.front = (ClearanceFront(cfg.latent_dim, cfg.clearance_hidden, cfg.clearance_input)
                      if cfg.clearance_input else None)
        self.norm = RunningNorm(cfg.mlp_input_dim)
        self.net = mlp([cfg.mlp_input_dim, *cfg.hidden], DOF)
        self.log_std = nn.Parameter(torch.full((DOF,), float(torch.log(torch.tensor(cfg.init_std)))))
        with torch.no_grad():  # start near a = 0 (hold still), as rsl_rl-style actors do with a small last layer
            self.net[-1].weight.mul_(0.01)
            self.net[-1].bias.zero_()

    def mlp_input(self, obs: torch.Tensor) -> torch.Tensor:
        """The observation as the normalizer sees it (through the clearance front, if any)."""
        return obs if self.front is None else self.front(obs)

    def update_norm(self, obs: torch.Tensor) -> None:
        self.norm.update(self.mlp_input(obs))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(self.norm(self.mlp_input(obs)))

    def residual(self, u: torch.Tensor) -> torch.Tensor:
        return residual(self.cfg, u)


PREVIOUS_ACTIONS = ("measured", "own", "commanded")
"""What a deployed policy's observation takes as its previous action (``PolicyCoreConfig.previous_action``):
``measured``, :func:`measured_action`; ``own``, the policy's own last output; ``commanded``,
:func:`actor_units` of the residual of the last joint command the arm was sent, whichever controller
computed it. In training the policy drives every tick, so its executed action is all three's meaning there;
``commanded`` is the one whose deployed value is the training value where the policy drives (``measured`` is
the joint step, which lags the command through the arm's dynamics: docs/policy.md, "The previous action")."""


AUTO = "auto"
"""A deployed previous action chosen by the model file (:func:`previous_action_for`)."""


def check_previous_action(kind: str, allow_auto: bool = False) -> str:
    """``kind`` if it is one of :data:`PREVIOUS_ACTIONS` (or :data:`AUTO`, where allowed), else ValueError naming
    them."""
    known = (*PREVIOUS_ACTIONS, AUTO) if allow_auto else PREVIOUS_ACTIONS
    if kind not in known:
        raise ValueError(f"previous_action must be one of {known}, got {kind!r}")
    return kind


def previous_action_for(kind: str, info: dict) -> str:
    """The deployed previous action: ``kind`` itself, or for :data:`AUTO` the one the model was trained on (its
    train info's ``previous_action``) where that is ``measured`` or ``commanded``, else ``measured``. A student
    trained on its executed action (``own``, or a file that records none: the shipped ``policy-dagger-it188``)
    deploys on ``measured``, which beat ``own`` on MuJoCo (docs/policy.md, "The previous action")."""
    if check_previous_action(kind, allow_auto=True) != AUTO:
        return kind
    trained = info.get("previous_action")
    return trained if trained in ("measured", "commanded") else "measured"


def actor_units(cfg: PolicyConfig, dq: torch.Tensor) -> torch.Tensor:
    """A joint step ``dq`` (..., 6) [rad] in actor units: over the action scale, clipped to the action range (the
    inverse of :func:`residual` within the clip). ``commanded``'s previous action is this of the last command's
    residual: where the policy drove, its own clipped output, the training value."""
    return (dq / cfg.action_scale_rad).clamp(-cfg.action_clip, cfg.action_clip)


def measured_action(cfg: PolicyConfig, q_newest: torch.Tensor, q_before: torch.Tensor) -> torch.Tensor:
    """The action the arm carried out, in actor units: the last joint step (..., 6) [rad] over the action scale,
    clipped to the action range (zeros for a history that repeats one state). The policy service and the batched
    evaluator both take it for the previous action."""
    return actor_units(cfg, q_newest - q_before)


def residual(cfg: PolicyConfig, u: torch.Tensor) -> torch.Tensor:
    """Actor output u -> joint residual a [rad] (clipped, then scaled): q_des = q + a."""
    return cfg.action_scale_rad * u.clamp(-cfg.action_clip, cfg.action_clip)


# ----------------------------------------------------------------------------------------- model files
# A policy file (``models/policy.pt``) holds {"format", "actor": state_dict, "policy_config", "train": how it was
# trained, including "perception_sha256": the perception model file whose latent it was trained on}.
MODEL_FORMAT = "cobotguard-policy-model-v1"


def save_policy(path, actor: Actor, train_info: dict | None = None) -> None:
    from cobotguard.learn.checkpoint import save_checkpoint

    save_checkpoint(path, {"format": MODEL_FORMAT, "actor": actor.state_dict(), "policy_config": actor.cfg.to_dict(),
                           "train": train_info or {}})


def load_policy(path, device="cpu", allow_privileged: bool = False) -> tuple[Actor, dict]:
    """A policy file -> (actor in eval mode on ``device``, its train info). A missing, corrupt or mismatched
    file raises :class:`cobotguard.learn.checkpoint.CheckpointError` naming the file, and so does a privileged
    training teacher (``train["privileged"]``: it reads ground-truth clearances that no robot has) unless
    ``allow_privileged`` (distillation, the batched evaluator). A student whose output is a correction on the
    nominal law's step (``train["nominal_prior"]``, ``train distill --on-nominal``) loads: the policy core then
    publishes the correction and the ik composes it (``control.observation.NominalCorrection``)."""
    from cobotguard.learn.checkpoint import CheckpointError, config_from_dict, load_model_file

    def build(obj: dict) -> Actor:
        actor = Actor(config_from_dict(PolicyConfig, obj["policy_config"]))
        actor.load_state_dict(obj["actor"])
        return actor

    actor, info = load_model_file(path, MODEL_FORMAT, "policy", build)
    if info.get("privileged") and not allow_privileged:
        raise CheckpointError(f"{path}: a privileged training teacher (its input is ground-truth clearance, "
                              "not the perception latent); deploy the student distilled from it")
    return actor.to(device).eval(), info
