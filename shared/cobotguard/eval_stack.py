"""The deployed stack of ``ours`` in-process, for headless ``cobotguard eval``: camera -> perception -> policy, tick by
tick on the :class:`~cobotguard.sim.world.SimWorld`, with the very cores the services run.

Per control tick at sim time ``t`` (:meth:`DeployedStack.step`), in the order the data flows on the bus:

1. **Camera** (``services/sim``): a depth frame is rendered when one is due, by
   :class:`cobotguard.eval_camera.SimDepthFeed` (the sim service's camera and sensor model, paced at ``depth_hz``
   on sim time, encoded and decoded as on the bus).
2. **Perception** (``services/perception``): :class:`cobotguard.perception.core.PerceptionCore` with the Warp
   voxelizer, every tick on the measured joints and the command; the frame is strided for the model's training
   camera (its ``camera_stride``, ``deploy_stride``); recurrent, advancing each tick; critic unknown without depth.
3. **Policy** (``services/policy``): :class:`cobotguard.policy.core.PolicyCore` on the new latent, the joint history
   (one joint state per tick) and the command; its target ``q_rad`` or nothing.

The three outputs come back stamped at ``t`` (a stream that published nothing this tick keeps its last value and
stamp, as the ik's latest-value slots do), for the ik's observation builder: the pipeline's arbiter then switches
exactly as in the ik. Unlike the bus, nothing is late: the sim waits for the stack each tick (the paper's
protocol); on the bus the ik ticks on joint state and reads the critic and target of the previous tick or so.

Imports torch and Warp (through the cores): import this module lazily (``cobotguard.eval`` does).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from cobotguard.control.observation import CommandState, Stamped
from cobotguard.eval_camera import EPOCH_NS, SimDepthFeed
from cobotguard.interface.keys import RATE_DEPTH_HZ
from cobotguard.learn.checkpoint import file_sha256
from cobotguard.learn.policy import JOINT_HISTORY
from cobotguard.perception.core import PerceptionCore, PerceptionCoreConfig, PerceptionInputs
from cobotguard.perception.grid import occupancy_bytes
from cobotguard.policy.core import PolicyCore, PolicyCoreConfig, PolicyInputs
from cobotguard.sim.camera import DepthNoise
from cobotguard.sim.world import SimWorld


class StackError(RuntimeError):
    """The stack cannot be built: the two model files do not fit together (the policy reads another latent length
    than perception gives), or the device is not there."""


class ModelFileMissing(FileNotFoundError):
    """A model file the stack needs does not exist; the message names it and the option that sets it."""


def require_model_files(perception_model: Path, policy_model: Path) -> None:
    """Raise :class:`ModelFileMissing` for the first of the two model files that is not a file."""
    for option, path in (("--perception-model", perception_model), ("--policy-model", policy_model)):
        if not Path(path).is_file():
            raise ModelFileMissing(f"{option.strip('-').replace('-', ' ')} file {path} not found (set it with "
                                   f"{option})")


@dataclass(frozen=True)
class StackConfig:
    """The deployed stack: its two model files, the camera as the sim service runs it, the cores' settings."""

    perception_model: Path = Path("models/perception.pt")
    policy_model: Path = Path("models/policy.pt")
    device: str = "cpu"
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto``: the networks' and the voxelizer's device (the services' default)."""
    torch_threads: int = 1
    """torch intra-op threads, the services' default. More is slower here: on 2 cores, 2 threads beside MuJoCo and
    Warp made one network pass 20-190 ms instead of 3-5 ms."""
    depth_hz: float = RATE_DEPTH_HZ
    """Depth frame rate [Hz] (``cobotguard sim --depth-hz``)."""
    depth_noise: DepthNoise = field(default_factory=DepthNoise)
    """The sim service's default sensor model."""
    perception: PerceptionCoreConfig = field(default_factory=PerceptionCoreConfig)
    policy: PolicyCoreConfig = field(default_factory=PolicyCoreConfig)

    def __post_init__(self) -> None:
        if not (self.depth_hz > 0 and self.torch_threads >= 1):
            raise ValueError(f"depth_hz must be > 0 and torch_threads >= 1, got {self.depth_hz}, {self.torch_threads}")


@dataclass(frozen=True)
class StackOutput:
    """One tick's inputs for the ik's observation builder: ``latent`` (latent_dim,), ``critic`` (V_body, V_tool,
    unknown), ``policy_target`` (6,) q_rad or a ``NominalCorrection``, each Stamped with the sim time it was produced
    (None before the first); ``new_frame``: a frame was rendered and accepted this tick."""

    latent: Stamped | None
    critic: Stamped | None
    policy_target: Stamped | None
    new_frame: bool = False


class DeployedStack:
    """Camera + perception + policy on one SimWorld (module docstring). Models are loaded once; :meth:`reset` gives
    each trial fresh cores (the recurrent memory and the joint history start empty, as a service started for it)."""

    def __init__(self, cfg: StackConfig, control_dt_s: float):
        from cobotguard.control.kinematics import ArmKinematics
        from cobotguard.learn.device import select_device
        from cobotguard.learn.perception import check_deployable, load_model
        from cobotguard.learn.policy import load_policy
        from cobotguard.perception.voxelize import Voxelizer, VoxelizerConfig

        require_model_files(cfg.perception_model, cfg.policy_model)
        self.cfg, self.dt_s = cfg, control_dt_s
        torch.set_num_threads(cfg.torch_threads)  # for the process, as each service sets it for its own
        try:
            self.device = select_device(cfg.device)
        except ValueError as exc:  # no such device here: said as the services say it
            raise StackError(str(exc)) from None
        self.model, self.perception_info = load_model(cfg.perception_model, self.device)
        try:
            check_deployable(self.model, cfg.perception_model)
        except ValueError as exc:
            raise StackError(str(exc)) from None
        self.actor, self.policy_info = load_policy(cfg.policy_model, self.device)
        if not self.actor.cfg.occupancy_input and self.actor.cfg.latent_dim != self.model.cfg.latent_dim:
            raise StackError(f"policy {cfg.policy_model} takes a latent of {self.actor.cfg.latent_dim}, perception "
                             f"{cfg.perception_model} gives {self.model.cfg.latent_dim}")
        self.voxelizer = Voxelizer(VoxelizerConfig(device=str(self.device) if self.device.type == "cuda" else "cpu"))
        self.fk = ArmKinematics().fk
        self.feed = SimDepthFeed(cfg.depth_hz, cfg.depth_noise)
        self.camera = self.feed.camera
        self.reset(0)
        self.voxelizer.warmup(self.camera.shape)  # Warp's kernels compiled / loaded before the first trial

    def reset(self, seed: int) -> None:
        self.perception = PerceptionCore(self.model, self.voxelizer.voxelize, self.cfg.perception,
                                         self.perception_info, self.device)
        self.policy = PolicyCore(self.actor, self.fk, self.dt_s, self.cfg.policy.for_model(self.policy_info),
                                 self.device, on_nominal=bool(self.policy_info.get("nominal_prior")))
        self.feed.reset(seed)
        self.depth: Stamped | None = None
        self.latent: Stamped | None = None
        self.latent_origin_ns = 0
        self.occupancy: Stamped | None = None  # the perception/occupancy grid's bytes, as the policy shell gets it
        self.target: Stamped | None = None
        self.joints: deque[Stamped] = deque(maxlen=JOINT_HISTORY)  # newest first, as the policy shell keeps them
        self.commanded: Stamped | None = None  # the last joint command's residual, as the policy shell keeps it
        self.unknown_ticks = 0

    def sent(self, q_cmd_rad: np.ndarray, q_then_rad: np.ndarray, t_s: float) -> None:
        """The ik sent ``q_cmd_rad``, computed from the joints ``q_then_rad``, at ``t_s``: the policy's previous
        action ``commanded`` reads it on the next step (the policy shell's ``control/joint_command``)."""
        self.commanded = Stamped(np.asarray(q_cmd_rad, dtype=float) - np.asarray(q_then_rad, dtype=float), t_s)

    @property
    def stride(self) -> int:
        return self.perception.stride

    @property
    def frames(self) -> int:
        return self.feed.frames

    @torch.inference_mode()
    def step(self, world: SimWorld, t_s: float, command: CommandState, frame: Stamped | None = None) -> StackOutput:
        """One tick at sim time ``t_s`` with ``world`` as it is now (before this tick's command). ``frame``: one
        rendered for ``t_s`` already (a benchmark timing the stack without the render); None: the camera renders
        one when it is due."""
        frame = self.feed.frame(world, t_s) if frame is None else frame
        if frame is not None:
            self.depth = frame
        q = Stamped(world.q, t_s)
        wall_ns = EPOCH_NS + int(round(t_s * 1e9))
        p = self.perception.step(PerceptionInputs(t_s, wall_ns, self.depth, q, command))
        critic = Stamped((p.critic[0], p.critic[1], p.unknown), t_s)
        self.unknown_ticks += p.unknown
        if not p.unknown:  # perception publishes no latent with an unknown critic
            self.latent, self.latent_origin_ns = Stamped(p.latent, t_s), p.origin_stamp_ns
            self.occupancy = Stamped(occupancy_bytes(p.occupancy), t_s)
        self.joints.appendleft(q)
        out = self.policy.step(PolicyInputs(t_s, self.latent, self.latent_origin_ns, tuple(self.joints), command,
                                            self.commanded, self.occupancy, self.latent_origin_ns))
        if out.target is not None:  # a joint target, or a correction the ik's pipeline composes
            self.target = Stamped(out.target, t_s)
        return StackOutput(self.latent, critic, self.target, p.new_frame)

    def describe(self) -> dict:
        """For the report: both model files (path, sha256, training), the camera, the perception settings."""
        p_sha = file_sha256(self.cfg.perception_model)
        trained_on = self.policy_info.get("perception_sha256")
        return {
            "perception_model": {"path": str(self.cfg.perception_model), "sha256": p_sha,
                                 **{k: self.perception_info[k] for k in ("iterations", "camera_stride",
                                                                         "camera_period_steps")
                                    if k in self.perception_info}},
            "policy_model": {"path": str(self.cfg.policy_model), "sha256": file_sha256(self.cfg.policy_model),
                             **{k: self.policy_info[k] for k in ("iterations", "env_steps") if k in self.policy_info},
                             "trained_on_perception_sha256": trained_on,
                             "trained_on_this_perception": None if trained_on is None else trained_on == p_sha},
            "camera": {"depth_hz": self.cfg.depth_hz, "width_px": self.camera.camera.width_px,
                       "height_px": self.camera.camera.height_px, "deploy_stride": self.stride,
                       "noise": {"base_m": self.cfg.depth_noise.base_m, "quad_per_m": self.cfg.depth_noise.quad_per_m,
                                 "dropout": self.cfg.depth_noise.dropout}},
            "recurrence": self.perception.recurrence, "device": str(self.device),
            "previous_action": self.policy.cfg.previous_action,
        }
