"""The sim service's depth camera on sim time, for headless ``cobotguard eval``, and the convex-hull perception on
its frames (the ``hull`` input of the baselines): torch-free, so ``apf`` with hulls needs neither torch nor Warp.

:class:`SimDepthFeed` is the camera half of :class:`cobotguard.eval_stack.DeployedStack` (which uses it): the sim
service's depth loop is a :class:`cobotguard.node.Pacer` at ``depth_hz`` (15 Hz, ``RATE_DEPTH_HZ``); here the same
pacer runs on sim time, so frames come at 0, 1/15, 2/15 ... s, the first tick at or after each (every 3 or 4
ticks at 50 Hz), deterministically. The sim service's camera and sensor model (``DepthCamera``, ``DepthNoise``; its
generator seeded ``[seed, 1]``), encoded to a ``DepthFrame`` message and decoded by ``CameraFrame.from_message`` as
perception's shell decodes it (uint16 millimetres). Its stamp is the sim time (plus ``EPOCH_NS``, so that the
first frame's is not 0, the cores' "none yet").

:class:`HullSource` runs :class:`cobotguard.perception.tracking.HullPerception` on each new frame with the joint
angles the frame was taken at and the command's tool box, and hands the latest tracked hulls to the observation
builder stamped with the frame's time (so a baseline's age check sees the sensor's age, not the tick's). On the bus
the ik runs the same cores on ``sensor/depth`` (:mod:`cobotguard.perception.tracked_input`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cobotguard.control.observation import CommandState, Stamped
from cobotguard.interface import messages as M
from cobotguard.interface.keys import RATE_DEPTH_HZ
from cobotguard.node import Pacer
from cobotguard.perception.frame import CameraFrame
from cobotguard.perception.tracked_input import make_tracked_perception
from cobotguard.perception.tracking import HullPerceptionConfig, HullScene
from cobotguard.sim.camera import DepthCamera, DepthNoise
from cobotguard.sim.world import SimWorld

EPOCH_NS = 1_000_000_000  # sim time 0 as a frame stamp [ns]: the cores take stamp 0 for "no frame yet"


class SimDepthFeed:
    """The sim service's camera, paced on sim time (module docstring)."""

    def __init__(self, depth_hz: float = RATE_DEPTH_HZ, noise: DepthNoise | None = None):
        if not depth_hz > 0:
            raise ValueError(f"depth_hz must be > 0, got {depth_hz}")
        self.depth_hz = depth_hz
        self.camera = DepthCamera(noise=noise or DepthNoise())
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 1])  # the sim service's camera generator
        self.pacer = Pacer(1.0 / self.depth_hz, 0.0)
        self.seq = self.frames = 0

    def frame(self, world: SimWorld, t_s: float) -> Stamped | None:
        """A new frame (``CameraFrame``, stamped ``t_s``) if one is due at ``t_s``, else None."""
        if t_s + 1e-9 < self.pacer.due_s:
            return None
        self.pacer.advance(t_s)
        stamp_ns = EPOCH_NS + int(round(t_s * 1e9))
        model, data = world.snapshot()  # the geometry with its kinematics, as the sim's depth loop reads it
        msg = self.camera.to_message(self.camera.render_data(model, data, self.rng), self.seq, stamp_ns)
        self.seq += 1
        self.frames += 1
        return Stamped(CameraFrame.from_message(M.decode_stream("depth", msg.SerializeToString())), t_s)


@dataclass(frozen=True)
class HullSourceConfig:
    depth_hz: float = RATE_DEPTH_HZ
    depth_noise: DepthNoise = field(default_factory=DepthNoise)
    perception: HullPerceptionConfig = field(default_factory=HullPerceptionConfig)


class HullSource:
    """The ``hull`` perception input in eval: camera frames -> tracked hulls (module docstring)."""

    def __init__(self, cfg: HullSourceConfig | None = None):
        self.cfg = cfg or HullSourceConfig()
        self.feed = SimDepthFeed(self.cfg.depth_hz, self.cfg.depth_noise)
        self.perception, _ = make_tracked_perception("hull", cfg=self.cfg.perception)
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.feed.reset(seed)
        self.perception.reset()
        self.latest: Stamped | None = None
        self.bad_frames = 0

    def step(self, world: SimWorld, t_s: float, command: CommandState) -> Stamped | None:
        """The latest :class:`HullScene` (stamped with its frame's time) at tick ``t_s``; a new frame is processed
        when one is due. None before the first frame."""
        frame = self.feed.frame(world, t_s)
        if frame is not None:
            scene: HullScene = self.perception.step(frame.value, world.q, command.tool, frame.stamp_s)
            self.bad_frames += not scene.ok
            self.latest = Stamped(scene, frame.stamp_s)
        return self.latest

    def describe(self) -> dict:
        """For the report: the camera and the pipeline's parameters."""
        from dataclasses import asdict

        c = self.feed.camera.camera
        return {"camera": {"depth_hz": self.cfg.depth_hz, "width_px": c.width_px, "height_px": c.height_px},
                **asdict(self.cfg.perception)}


class SdfSource(HullSource):
    """The ``sdf`` perception input in eval: the same camera frames and clusters as :class:`HullSource`, each
    cluster a learned field (:class:`cobotguard.perception.sdf.SdfPerception` on the model file ``model``)."""

    def __init__(self, model: Path, cfg: HullSourceConfig | None = None):
        self.cfg = cfg or HullSourceConfig()
        self.feed = SimDepthFeed(self.cfg.depth_hz, self.cfg.depth_noise)
        self.model_path = Path(model)
        self.perception, self.model_info = make_tracked_perception("sdf", self.model_path, self.cfg.perception)
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.feed.reset(seed)
        self.perception.reset(seed)
        self.latest = None
        self.bad_frames = 0

    def describe(self) -> dict:
        from cobotguard.learn.checkpoint import file_sha256

        return {**super().describe(), "model": {"path": str(self.model_path), "sha256": file_sha256(self.model_path),
                                                **{k: v for k, v in self.model_info.items() if k in ("iterations",
                                                                                                     "samples")}}}
