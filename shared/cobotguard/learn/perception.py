"""The perception model of the paper (Fig. 2 and 3, Sections III-B and III-D): a recurrent 3D-CNN
encoder-decoder over the workspace grid with a safety critic for the body and the tool.

Per step, for B robots:
- ``voxels`` (B, X, Y, Z) in {0, 1}: the measured point cloud on the grid (robot, tool and obstacle points
  alike: the model learns to filter out the robot and the tool, as in Section IV-D-3);
- ``prev_occupancy`` (B, X, Y, Z) in [0, 1]: the model's own previous prediction (its memory of what the
  camera no longer sees; zeros at the start of an episode);
- ``proprio`` (B, P): :func:`proprio_vector` (joint history, goal, mode, tool box).
Three 3D convolutions encode the two grids; the features are concatenated with the proprioception and an
MLP gives the latent (the policy's input). A decoder reconstructs the *collidable* occupancy from the
latent (logits, (B, X, Y, Z)); two heads give the safety critics V_body, V_tool in [0, 1] (Eq. 2).

Imports torch: import this module lazily (services and training do; router, sim and ik never).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from cobotguard.robot.table import INDY7

JOINT_HISTORY = 3  # frames of joint positions in the proprioception (t, t-1, t-2)
PROPRIO_DIM = 6 * JOINT_HISTORY + 3 + 6 + 1 + 6  # joints, goal position, goal rotation (6-D), protective, tool


REPRESENTATIONS = ("collidable", "input", "map")
"""Scene representations of a perception model (Table III's rows): ours, the AE, Mapping + AE."""


@dataclass(frozen=True)
class PerceptionConfig:
    grid_dims: tuple[int, int, int] = INDY7.workspace.dims
    channels: tuple[int, int, int] = (16, 32, 64)
    latent_dim: int = 128
    hidden_dim: int = 512
    critic_hidden: int = 256
    clearance_dim: int = 0
    """outputs of the auxiliary clearance head (0: none). Training fits it to the ground-truth clearances of
    the robot's links and tool corners, so that the latent the policy reads carries them; the services never
    run it. Model files from before the head load with 0."""
    representation: str = "collidable"
    """what the model reads and reconstructs (``REPRESENTATIONS``): ``collidable`` (ours, the only kind the
    services run), ``input`` (the AE ablation) or ``map`` (Mapping + AE); docs/perception.md, "Ablations" """

    def __post_init__(self) -> None:
        if self.representation not in REPRESENTATIONS:
            raise ValueError(f"representation must be one of {REPRESENTATIONS}, got {self.representation!r}")
        if any(d % 4 for d in self.grid_dims):
            raise ValueError(f"grid dims must be multiples of 4 (two stride-2 stages), got {self.grid_dims}")
        if self.clearance_dim < 0:
            raise ValueError(f"clearance_dim must be >= 0, got {self.clearance_dim}")

    def to_dict(self) -> dict:
        return asdict(self)


def rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """Rotations (..., 3, 3) -> the first two columns (..., 6): continuous, unlike Euler angles at roll = pi."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], -1)


def proprio_vector(q_hist: torch.Tensor, goal_pos: torch.Tensor, goal_R: torch.Tensor, protective: torch.Tensor,
                   tool_size: torch.Tensor, tool_offset: torch.Tensor) -> torch.Tensor:
    """q_hist (B, JOINT_HISTORY, 6) [rad], newest first; goal (B, 3) [m] and (B, 3, 3); protective (B,) bool;
    tool size and offset (B, 3) [m, TCP frame] -> (B, PROPRIO_DIM)."""
    B = q_hist.shape[0]
    return torch.cat([q_hist.reshape(B, -1), goal_pos, rotation_6d(goal_R), protective.to(q_hist.dtype)[:, None],
                      tool_size, tool_offset], -1)


class PerceptionNet(nn.Module):
    def __init__(self, cfg: PerceptionConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or PerceptionConfig()
        c1, c2, c3 = cfg.channels
        X, Y, Z = cfg.grid_dims
        self.low = (X // 4, Y // 4, Z // 4)
        flat = c3 * self.low[0] * self.low[1] * self.low[2]
        self.encoder = nn.Sequential(
            nn.Conv3d(2, c1, 3, padding=1), nn.ELU(),
            nn.Conv3d(c1, c2, 3, stride=2, padding=1), nn.ELU(),
            nn.Conv3d(c2, c3, 3, stride=2, padding=1), nn.ELU(),
            nn.Flatten(),
        )
        self.proprio = nn.Sequential(nn.Linear(PROPRIO_DIM, 64), nn.ELU())
        self.to_latent = nn.Sequential(nn.Linear(flat + 64, cfg.hidden_dim), nn.ELU(),
                                       nn.Linear(cfg.hidden_dim, cfg.latent_dim))
        self.from_latent = nn.Sequential(nn.Linear(cfg.latent_dim, flat), nn.ELU())
        self.decoder = nn.Sequential(
            nn.ConvTranspose3d(c3, c2, 4, stride=2, padding=1), nn.ELU(),
            nn.ConvTranspose3d(c2, c1, 4, stride=2, padding=1), nn.ELU(),
            nn.Conv3d(c1, 1, 1),  # pointwise: the transposed convolutions already mix space (a 3^3 kernel here
            # cost half the CPU time of the whole model at batch 1)
        )
        self.critic = nn.Sequential(nn.Linear(cfg.latent_dim + PROPRIO_DIM, cfg.critic_hidden), nn.ELU(),
                                    nn.Linear(cfg.critic_hidden, cfg.critic_hidden), nn.ELU(),
                                    nn.Linear(cfg.critic_hidden, 2))
        self.clearance_head = (nn.Sequential(nn.Linear(cfg.latent_dim + PROPRIO_DIM, cfg.critic_hidden), nn.ELU(),
                                             nn.Linear(cfg.critic_hidden, cfg.clearance_dim))
                               if cfg.clearance_dim else None)

    def forward(self, voxels: torch.Tensor, prev_occupancy: torch.Tensor, proprio: torch.Tensor):
        """-> latent (B, latent_dim), occupancy logits (B, X, Y, Z), critic (B, 2) = (V_body, V_tool) in [0, 1]."""
        return self.head(self.encode(voxels, prev_occupancy, proprio.dtype), proprio)

    def encode(self, voxels: torch.Tensor, prev_occupancy: torch.Tensor, dtype: torch.dtype = torch.float32):
        """The two grids (B, X, Y, Z) -> encoder features (B, C3 * X/4 * Y/4 * Z/4). Split from :meth:`head` so
        that a service can encode once per camera frame and run only the head at the control rate."""
        return self.encoder(torch.stack([voxels.to(dtype), prev_occupancy.to(dtype)], 1))

    def head(self, features: torch.Tensor, proprio: torch.Tensor):
        """Encoder features (B, F) and proprioception (B, P) -> latent, occupancy logits, critic (as forward)."""
        latent = self.to_latent(torch.cat([features, self.proprio(proprio)], -1))
        h = self.from_latent(latent).view(-1, self.cfg.channels[2], *self.low)
        logits = self.decoder(h).squeeze(1)
        critic = torch.sigmoid(self.critic(torch.cat([latent, proprio], -1)))
        return latent, logits, critic

    def clearance(self, latent: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """The auxiliary head: latent (B, L) and proprioception (B, P) -> (B, clearance_dim), the training's
        scaled clearance features (``cobotguard_train.sim.clearance``)."""
        if self.clearance_head is None:
            raise ValueError("this perception model has no clearance head (clearance_dim = 0)")
        return self.clearance_head(torch.cat([latent, proprio], -1))


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# ----------------------------------------------------------------------------------------- model files
# A model file (``models/perception.pt``, or ``perception.pt`` of a training run) holds {"model": state_dict,
# "model_config": PerceptionConfig fields, "train": how it was trained (free-form)}. ``camera_stride`` in it
# says at which pixel stride the training camera saw the scene: the deploy voxelizer strides the frame alike.
MODEL_FORMAT = "cobotguard-perception-model-v1"


def save_model(path, model: PerceptionNet, train_info: dict | None = None, half: bool = True) -> None:
    """Write a model file (weights in float16 when ``half``: half the size, exact enough for inference)."""
    from cobotguard.learn.checkpoint import save_checkpoint

    sd = {k: (v.half() if half and v.is_floating_point() else v) for k, v in model.state_dict().items()}
    save_checkpoint(path, {"format": MODEL_FORMAT, "model": sd, "model_config": model.cfg.to_dict(),
                           "train": train_info or {}})


def load_model(path, device="cpu") -> tuple[PerceptionNet, dict]:
    """A model file -> (model in eval mode, float32, on ``device``; its train info). A missing, corrupt or
    mismatched file raises :class:`cobotguard.learn.checkpoint.CheckpointError` naming the file."""
    from cobotguard.learn.checkpoint import config_from_dict, load_model_file

    def build(obj: dict) -> PerceptionNet:
        model = PerceptionNet(config_from_dict(PerceptionConfig, obj["model_config"]))
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in obj["model"].items()})
        return model

    model, info = load_model_file(path, MODEL_FORMAT, "perception", build)
    return model.to(device).eval(), info


def check_deployable(model: PerceptionNet, path) -> None:
    """Refuse (ValueError naming the file) a model the services cannot run: an ablation of Table III reads a
    representation (the raw grid, a filtered map) that only the training simulator builds."""
    kind = model.cfg.representation
    if kind != "collidable":
        raise ValueError(f"{path}: a {kind!r} perception model (a Table III ablation, training and evaluation "
                         f"only); the services run 'collidable' models")
