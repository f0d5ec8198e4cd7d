"""The ``hull`` / ``sdf`` input of an obstacle baseline on the bus (``cobotguard ik --controller apf --perception
hull``): the same tracked perception that headless ``cobotguard eval`` runs on the sim camera
(:class:`cobotguard.eval_camera.HullSource`, :class:`~cobotguard.eval_camera.SdfSource`), here fed from
``sensor/depth`` and ``state/joints`` by the ik's shell.

Pure core, no Zenoh. Each depth frame goes through :meth:`TrackedInput.process` with

- the joint angles the frame was taken at: of the recent joint states (:meth:`TrackedInput.add_joints`, by their
  origin stamps), the one nearest the frame's origin stamp, within :data:`JOINT_MATCH_S` (else the frame is not
  used: the robot's own points could not be removed where they are);
- the command's tool box (removed from the cloud, as in eval);
- its sensor time on the consumer's monotonic clock: the arrival minus the frame's age at arrival (wall clock
  now minus its origin stamp), so that the baseline's age limit and the Kalman extrapolation count the camera's
  and the bus's delay, as eval counts sim time from the frame's tick.

A frame older than ``max_frame_age_s`` at arrival, or stamped in the future by more than the clock skew allowed, is
not used (counted). The latest result is a :class:`~cobotguard.control.observation.Stamped` scene
(``HullScene`` / ``SdfScene``) stamped with that sensor time, which ``control.ground_truth.fresh_tracked`` checks
and moves to now.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cobotguard.control.observation import Stamped
from cobotguard.interface.commands import Tool
from cobotguard.perception.frame import CameraFrame
from cobotguard.perception.tracking import HullPerception, HullPerceptionConfig

TRACKED_KINDS = ("hull", "sdf")
JOINT_MATCH_S = 0.05  # a joint state within 2.5 periods of the frame's stamp stands for the arm at that frame
JOINT_HISTORY = 64  # joint states kept (1.3 s at 50 Hz)


def make_tracked_perception(kind: str, sdf_model: Path | None = None, cfg: HullPerceptionConfig | None = None):
    """(perception core, model info) for input ``kind``: ``hull`` (:class:`HullPerception`) or ``sdf``
    (:class:`cobotguard.perception.sdf.SdfPerception` on the model file ``sdf_model``, torch loaded here only).
    A missing or corrupt model file raises ``CheckpointError`` / ``FileNotFoundError`` naming it."""
    cfg = cfg or HullPerceptionConfig()
    if kind == "hull":
        return HullPerception(cfg), {}
    if kind == "sdf":
        from cobotguard.learn.sdf import load_sdf_model
        from cobotguard.perception.sdf import SdfPerception, SdfPerceptionConfig

        if sdf_model is None or not Path(sdf_model).is_file():
            raise FileNotFoundError(f"sdf model file {sdf_model} not found (train one with `cobotguard train sdf`)")
        net, info = load_sdf_model(Path(sdf_model))
        return SdfPerception(net, SdfPerceptionConfig(cfg)), info
    raise ValueError(f"tracked perception {kind!r} unknown; known: {list(TRACKED_KINDS)}")


@dataclass
class TrackedCounts:
    frames: int = 0  # processed
    unusable: int = 0  # processed, but the pipeline could not use the frame (the tracks kept)
    no_joints: int = 0  # no joint state near the frame's stamp
    too_old: int = 0  # older than max_frame_age_s at arrival, or from the future
    world_replaced: int = 0  # tracks forgotten because the sim replaced its world (a scenario or obstacle set)
    last_ms: float = 0.0  # the last frame's processing time


class TrackedInput:
    """Depth frames -> the latest tracked scene, stamped with the frame's sensor time (module docstring)."""

    def __init__(self, perception, kind: str, max_frame_age_s: float = 0.5, max_future_s: float = 0.05):
        if kind not in TRACKED_KINDS:
            raise ValueError(f"tracked perception {kind!r} unknown; known: {list(TRACKED_KINDS)}")
        if not (max_frame_age_s > 0 and max_future_s >= 0):
            raise ValueError("max_frame_age_s > 0 and max_future_s >= 0")
        self.perception, self.kind = perception, kind
        self.max_frame_age_s, self.max_future_s = max_frame_age_s, max_future_s
        self._joints: deque[tuple[int, np.ndarray]] = deque(maxlen=JOINT_HISTORY)
        self._lock = threading.Lock()
        self.latest: Stamped | None = None
        self.counts = TrackedCounts()

    def reset(self) -> None:
        """Forget the tracks and the last scene (a restarted worker: its state may be half-updated)."""
        self.perception.reset()
        with self._lock:
            self.latest = None

    def world_replaced(self) -> None:
        """The sim loaded a scenario or an obstacle set: its obstacles jumped, so tracks and velocities from
        before describe nothing there now. Forget them, as headless eval starts each trial from empty tracks."""
        self.reset()
        self.counts.world_replaced += 1

    def add_joints(self, origin_ns: int, q_rad: np.ndarray) -> None:
        """A joint state (its origin stamp, wall clock [ns]); called from the joint-state callback."""
        with self._lock:
            self._joints.append((int(origin_ns), np.array(q_rad, dtype=float)))

    def joints_at(self, stamp_ns: int) -> np.ndarray | None:
        """The joint angles nearest ``stamp_ns`` within :data:`JOINT_MATCH_S`, or None."""
        with self._lock:
            if not self._joints:
                return None
            t, q = min(self._joints, key=lambda item: abs(item[0] - stamp_ns))
        return q if abs(t - stamp_ns) <= JOINT_MATCH_S * 1e9 else None

    def process(self, frame: CameraFrame, origin_ns: int, age_s: float, received_s: float, tool: Tool | None
                ) -> str | None:
        """Run the pipeline on ``frame`` (origin stamp ``origin_ns``, ``age_s`` old when it arrived at monotonic
        ``received_s``). None when used, else why not (the caller counts and logs; the last scene stays)."""
        if not -self.max_future_s <= age_s <= self.max_frame_age_s:
            self.counts.too_old += 1
            return f"depth frame {age_s * 1e3:.0f} ms old at arrival (used: -{self.max_future_s * 1e3:.0f} .. " \
                   f"{self.max_frame_age_s * 1e3:.0f} ms; clocks in step?)"
        q = self.joints_at(origin_ns)
        if q is None:
            self.counts.no_joints += 1
            return f"no joint state within {JOINT_MATCH_S * 1e3:.0f} ms of the depth frame's stamp"
        stamp_s = received_s - max(age_s, 0.0)
        t0 = time.perf_counter()
        scene = self.perception.step(frame, q, tool, stamp_s)
        self.counts.last_ms = 1e3 * (time.perf_counter() - t0)
        self.counts.frames += 1
        self.counts.unusable += not scene.ok
        with self._lock:
            self.latest = Stamped(scene, stamp_s)
        return None

    def get(self) -> Stamped | None:
        with self._lock:
            return self.latest
