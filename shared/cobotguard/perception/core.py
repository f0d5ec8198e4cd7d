"""The perception service's core: depth frames, joint state and the accepted command -> the measured grid, the
predicted occupancy, the latent and the safety critic, once per control tick. Pure and synchronous like
``IkCore``: time comes in the inputs, events go out as data, no bus; ``services/perception/main.py`` is its shell.

Per tick (:meth:`PerceptionCore.step`, 50 Hz):

1. **Depth.** A frame the core has not seen yet (by its origin stamp) is accepted if it is newer than the last
   accepted one and younger than ``max_frame_age_periods`` camera periods by the wall clock; otherwise it is
   rejected with an ``error`` event ``stale_depth`` (malformed frames never get here: the shell's decoder rejects
   them as ``bad_depth``). An accepted frame is strided for the model's training camera (:func:`deploy_stride` of
   the model file's ``camera_stride``) and voxelized; the model input is ``grid.occupied(cells)``, the training
   sim's 0/1 ``voxels``.
2. **Proprioception** (:func:`cobotguard.learn.perception.proprio_vector`): the last 3 measured joint vectors
   (one per tick, newest first; the first one repeated at start, as an episode starts in training), the goal
   (the accepted goal; without one, or stopped, the current TCP pose, where the nominal controller holds), mode
   and tool box.
3. **Model.** ``recurrence`` says when the model's memory (its previous occupancy prediction, zeros at start)
   advances:
   - ``"tick"``: the whole network every tick on the last frame's grid, the previous tick's prediction fed
     back. This is what ``training/cobotguard_train/perception/train.py`` does today (the camera every 3rd
     tick, the prediction fed back every tick), so it is the parity choice.
   - ``"frame"``: the encoder runs on a new frame only, on its grid and the latest prediction; between frames
     its features are reused and only the head (proprioception -> latent, decoder, critic) runs.
   - ``"auto"`` (default): the model file's ``train_info["recurrence"]``, else ``"tick"``.
4. **Unknown.** With no accepted frame for more than ``unknown_after_periods`` camera periods, or no joint state
   for ``joint_timeout_s``, the critic is *unknown*: reported as V_body = V_tool = 1.0 with ``unknown`` set, and
   nothing else is published (a grid, prediction or latent would present the past as now); the model does not
   run and its memory is kept for when depth comes back. ``critic_unknown`` (warn) / ``critic_known`` (info)
   events mark the transitions. What the ik does with it: docs/control.md (the arbiter counts it as V = 1.0).

Imports torch (through the model): import this module lazily (the perception service does).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from cobotguard.control.observation import CommandState, Stamped
from cobotguard.geometry import rpy_to_matrix
from cobotguard.interface.keys import RATE_DEPTH_HZ
from cobotguard.learn.perception import JOINT_HISTORY, PerceptionNet, proprio_vector
from cobotguard.perception import grid
from cobotguard.perception.frame import CameraFrame
from cobotguard.robot.kinematics import tcp_pose

RECURRENCE = ("auto", "tick", "frame")
UNKNOWN_CRITIC = (1.0, 1.0)  # what an unknown critic reports: the most dangerous value (docs/control.md)
Event = tuple[str, str, str]  # (level, kind, message), as the control pipeline's


@dataclass(frozen=True)
class PerceptionCoreConfig:
    """When depth and joint state count as stale, the model's stride and recurrence."""

    camera_hz: float = RATE_DEPTH_HZ
    """Nominal depth frame rate [Hz]: the period the two depth limits below are counted in."""
    unknown_after_periods: float = 2.0
    """No accepted depth frame for more than this many camera periods: the critic is reported unknown."""
    max_frame_age_periods: float = 2.0
    """A frame whose stamp is older than this many camera periods when it is first seen is rejected as stale
    (wall clock: the camera's stamp and this host's clock must agree, as for every latency of the bus)."""
    joint_timeout_s: float = 0.1
    """No joint state for longer than this [s]: the critic is unknown too (the proprioception is stale)."""
    camera_stride: int = 0
    """Pixel stride of the voxelized frame; 0 = the model file's ``camera_stride`` (1 if it names none)."""
    recurrence: Literal["auto", "tick", "frame"] = "auto"
    """``tick``, ``frame`` or ``auto`` (the model file's ``recurrence``, else ``tick``): module docstring."""

    def __post_init__(self) -> None:
        if not (self.camera_hz > 0 and self.unknown_after_periods > 0 and self.max_frame_age_periods > 0
                and self.joint_timeout_s > 0):
            raise ValueError("camera_hz, unknown_after_periods, max_frame_age_periods and joint_timeout_s must "
                             "be > 0")
        if self.camera_stride < 0:
            raise ValueError(f"camera_stride must be >= 0 (0 = the model's), got {self.camera_stride}")
        if self.recurrence not in RECURRENCE:
            raise ValueError(f"recurrence must be one of {list(RECURRENCE)}, got {self.recurrence!r}")

    @property
    def unknown_after_s(self) -> float:
        return self.unknown_after_periods / self.camera_hz

    @property
    def max_frame_age_s(self) -> float:
        return self.max_frame_age_periods / self.camera_hz


@dataclass(frozen=True)
class PerceptionInputs:
    """One tick's inputs. ``now_s``: monotonic [s] (the receive stamps' clock); ``wall_ns``: ``time.time_ns()``
    (the frames' stamps' clock); ``depth``: the latest valid frame (value: CameraFrame, stamp_s: its arrival);
    ``joints``: the latest joint state (value: (6,) q_rad); ``command``: the accepted command (state/command)."""

    now_s: float
    wall_ns: int
    depth: Stamped | None = None
    joints: Stamped | None = None
    command: CommandState = field(default_factory=CommandState)


@dataclass(frozen=True)
class PerceptionOutput:
    """One tick's outputs. ``critic`` (V_body, V_tool) in [0, 1], ``UNKNOWN_CRITIC`` when ``unknown`` (then
    ``reason`` says why and the three arrays are None). ``voxels`` (X, Y, Z) uint8 cell states of the last
    accepted frame, ``occupancy`` (X, Y, Z) float32 probabilities, ``latent`` (latent_dim,) float32.
    ``origin_stamp_ns``: that frame's stamp (0 before the first). ``new_frame``: a frame was accepted this tick.
    ``voxelize_ms`` / ``model_ms``: this tick's compute."""

    critic: tuple[float, float]
    unknown: bool
    origin_stamp_ns: int
    reason: str = ""
    voxels: np.ndarray | None = None
    occupancy: np.ndarray | None = None
    latent: np.ndarray | None = None
    new_frame: bool = False
    events: tuple[Event, ...] = ()
    voxelize_ms: float = 0.0
    model_ms: float = 0.0


def deploy_stride(camera_stride) -> int:
    """The model file's ``camera_stride`` (pixels per ray of the training camera) -> the stride of
    ``CameraFrame.strided`` here: an integer stride is taken as it is (``strided`` picks the same rays, or half a
    pixel off for an even one: docs/perception.md); a fractional one (the trainer's 1.5 today) is no pixel
    subset, and the training camera was tuned to match full frames at it (voxel IoU >= 0.9,
    docs/training_sim.md), so every pixel: 1. None (an older file): 1."""
    s = float(camera_stride or 1)
    if not (math.isfinite(s) and s >= 1):
        raise ValueError(f"model file's camera_stride must be >= 1, got {camera_stride!r}")
    return int(s) if s.is_integer() else 1


class PerceptionCore:
    """One camera's perception. ``model``: a :class:`PerceptionNet` in eval mode on ``device`` (``load_model``);
    ``train_info``: the model file's; ``voxelize``: CameraFrame -> (X, Y, Z) uint8 cell states (a
    ``Voxelizer``'s bound method, or ``reference.voxelize``). Not thread-safe: one thread steps it."""

    def __init__(self, model: PerceptionNet, voxelize, cfg: PerceptionCoreConfig = PerceptionCoreConfig(),
                 train_info: dict | None = None, device: torch.device | str = "cpu"):
        info = train_info or {}
        self.cfg, self.model, self.voxelize = cfg, model, voxelize
        self.device = torch.device(device)
        self.stride = cfg.camera_stride or deploy_stride(info.get("camera_stride"))
        self.recurrence = cfg.recurrence if cfg.recurrence != "auto" else str(info.get("recurrence", "tick"))
        if self.recurrence not in ("tick", "frame"):
            raise ValueError(f"model file names recurrence {self.recurrence!r}; expected 'tick' or 'frame'")
        dims = model.cfg.grid_dims
        self._prev = torch.zeros((1, *dims), device=self.device)  # the memory: the last prediction
        self._vox: torch.Tensor | None = None  # (1, X, Y, Z) 0/1 grid of the last accepted frame
        self._cells: np.ndarray | None = None
        self._features: torch.Tensor | None = None  # encoder features of the last frame ("frame" recurrence)
        self._origin_ns = 0  # the last accepted frame's stamp
        self._seen_ns = 0  # the last frame looked at (accepted or rejected): each is judged once
        self._frame_s: float | None = None  # arrival of the last accepted frame
        self._q_hist: list[np.ndarray] = []  # newest first
        self._joint_s: float | None = None
        self._unknown_reason: str | None = "no depth frame yet"
        self.frames = self.rejected = self.steps = 0

    # ------------------------------------------------------------------------------------------ inputs
    def _accept(self, depth: Stamped | None, wall_ns: int, events: list[Event]) -> bool:
        """Judge a frame not seen before; True if it was accepted (and voxelized)."""
        if depth is None:
            return False
        frame: CameraFrame = depth.value
        stamp = int(frame.origin_stamp_ns)
        if stamp == self._seen_ns:
            return False
        self._seen_ns = stamp
        age_s = (wall_ns - stamp) * 1e-9
        if stamp <= self._origin_ns:
            why = f"its stamp {stamp} is not after the last frame's {self._origin_ns}"
        elif age_s > self.cfg.max_frame_age_s:
            why = (f"it is {1e3 * age_s:.0f} ms old (max_frame_age_periods {self.cfg.max_frame_age_periods:g} x "
                   f"{1e3 / self.cfg.camera_hz:.1f} ms)")
        else:
            self._cells = np.asarray(self.voxelize(frame.strided(self.stride)), dtype=np.uint8)
            self._vox = torch.from_numpy(grid.occupied(self._cells)).to(self.device, torch.float32)[None]
            self._origin_ns, self._frame_s = stamp, depth.stamp_s
            self.frames += 1
            return True
        self.rejected += 1
        events.append(("error", "stale_depth", f"depth frame rejected: {why}"))
        return False

    def _joints(self, joints: Stamped | None) -> None:
        if joints is None or joints.stamp_s == self._joint_s:
            return
        q = np.asarray(joints.value, dtype=np.float64).reshape(6)
        self._q_hist = [q] + (self._q_hist or [q] * JOINT_HISTORY)[:JOINT_HISTORY - 1]
        self._joint_s = joints.stamp_s

    def proprio(self, command: CommandState) -> torch.Tensor:
        """(1, PROPRIO_DIM) for the joint history held and ``command`` (the goal: module docstring)."""
        q = self._q_hist[0]
        if command.goal is None or command.stopped:
            T = tcp_pose(q)
            goal_p, goal_R = T[:3, 3], T[:3, :3]
        else:
            goal_p, goal_R = np.asarray(command.goal.position), rpy_to_matrix(command.goal.rpy)

        def t(a) -> torch.Tensor:
            return torch.as_tensor(np.asarray(a, dtype=np.float32), device=self.device)[None]

        return proprio_vector(t(np.stack(self._q_hist)), t(goal_p), t(goal_R),
                              torch.tensor([command.mode == "protective"], device=self.device),
                              t(command.tool.size), t(command.tool.offset))

    def _why_unknown(self, now_s: float) -> str | None:
        if self._frame_s is None:
            return "no depth frame yet"
        if now_s - self._frame_s > self.cfg.unknown_after_s:
            return (f"no depth frame for {1e3 * (now_s - self._frame_s):.0f} ms (unknown_after_periods "
                    f"{self.cfg.unknown_after_periods:g} x {1e3 / self.cfg.camera_hz:.1f} ms)")
        if self._joint_s is None:
            return "no joint state yet"
        if now_s - self._joint_s > self.cfg.joint_timeout_s:
            return f"no joint state for {1e3 * (now_s - self._joint_s):.0f} ms"
        return None

    # ------------------------------------------------------------------------------------------ the tick
    @torch.inference_mode()
    def step(self, inp: PerceptionInputs) -> PerceptionOutput:
        events: list[Event] = []
        t0 = time.perf_counter()
        new = self._accept(inp.depth, inp.wall_ns, events)
        t1 = time.perf_counter()
        self._joints(inp.joints)
        reason = self._why_unknown(inp.now_s)
        self._transition(reason, events)
        if reason is not None:
            return PerceptionOutput(UNKNOWN_CRITIC, True, self._origin_ns, reason, new_frame=new,
                                    events=tuple(events), voxelize_ms=1e3 * (t1 - t0))
        prop = self.proprio(inp.command)
        if self.recurrence == "tick":
            latent, logits, critic = self.model(self._vox, self._prev, prop)
        else:
            if new or self._features is None:
                self._features = self.model.encode(self._vox, self._prev)
            latent, logits, critic = self.model.head(self._features, prop)
        occ = torch.sigmoid(logits)
        self._prev = occ  # fed back: every tick ("tick"), read by the next frame's encoder ("frame")
        c = critic[0].float().cpu().numpy()
        body, tool = (float(np.clip(c[0], 0.0, 1.0)), float(np.clip(c[1], 0.0, 1.0)))
        if not (math.isfinite(body) and math.isfinite(tool)):  # a broken model: unknown, never "safe"
            return self._nonfinite(events, new, t0, t1)
        self.steps += 1
        return PerceptionOutput((body, tool), False, self._origin_ns, voxels=self._cells,
                                occupancy=occ[0].float().cpu().numpy(), latent=latent[0].float().cpu().numpy(),
                                new_frame=new, events=tuple(events), voxelize_ms=1e3 * (t1 - t0),
                                model_ms=1e3 * (time.perf_counter() - t1))

    def _nonfinite(self, events: list[Event], new: bool, t0: float, t1: float) -> PerceptionOutput:
        events.append(("error", "bad_model_output", "the model gave a non-finite critic: reported unknown"))
        self._prev = torch.zeros_like(self._prev)
        self._features = None
        return PerceptionOutput(UNKNOWN_CRITIC, True, self._origin_ns, "non-finite model output", new_frame=new,
                                events=tuple(events), voxelize_ms=1e3 * (t1 - t0))

    def _transition(self, reason: str | None, events: list[Event]) -> None:
        was = self._unknown_reason
        if reason is not None and was is None:
            events.append(("warn", "critic_unknown", f"critic unknown: {reason}"))
        elif reason is None and was is not None:
            events.append(("info", "critic_known", f"critic known (was unknown: {was})"))
        self._unknown_reason = reason
