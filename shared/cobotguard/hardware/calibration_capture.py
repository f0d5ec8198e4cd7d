"""Online capture of calibration samples (``cobotguard calibrate-camera capture``): images from the RealSense,
measured joints from the bus, the arm driven by goals or jogged by hand.

- :class:`RealSenseImages`: one image stream of the D435 through ``pyrealsense2`` (imported lazily, with an
  error naming the extra): ``infrared1`` (y8, the left imager, which *is* the depth optical frame; the IR
  projector is switched off while capturing, its dots would speckle the marker) or ``color`` (bgr8, with
  librealsense's colour -> depth extrinsics recorded so the solve still returns the depth frame).
- :class:`Settle`: pure: has the arm reached a goal and stopped? (joint motion over a window, TCP near the goal).
- :func:`suggest_goals`: a default pose list for the nominal camera: TCP positions in front of the base, the
  flange (and so the marker plate) turned toward the camera, tilted and rolled about different axes.

The bus and the prompt live in ``cobotguard.tools.calibrate_camera``; everything here but the camera is tested.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from cobotguard.geometry import make_T, matrix_to_rpy, rpy_to_matrix
from cobotguard.hardware.calibration import Intrinsics
from cobotguard.hardware.depth_sources import import_realsense, rs_name
from cobotguard.hardware.realsense import DISTORTION_TOL
from cobotguard.robot.table import INDY7, Camera


class CaptureError(RuntimeError):
    """The camera cannot give images for the calibration (missing library or device, an unsupported mode)."""


def import_pyrealsense2():
    try:
        return import_realsense()
    except ImportError as exc:
        raise CaptureError(f"{exc}; `calibrate-camera solve` works without it, on saved samples") from None


def intrinsics_from_rs(intr) -> Intrinsics:
    """librealsense ``rs2_intrinsics`` -> :class:`Intrinsics`. OpenCV's (k1, k2, p1, p2, k3) is librealsense's
    Brown-Conrady; its *inverse* Brown-Conrady (the D435 colour stream's model) differs, so it is accepted only
    with zero coefficients (what the D435 reports)."""
    coeffs = tuple(float(c) for c in intr.coeffs)
    model = rs_name(intr.model)
    if any(abs(c) > DISTORTION_TOL for c in coeffs) and model != "brown_conrady":
        raise CaptureError(f"the stream's distortion model {model} with coefficients {coeffs} is not OpenCV's; "
                           "use --stream infrared1")
    return Intrinsics(int(intr.width), int(intr.height), float(intr.fx), float(intr.fy), float(intr.ppx),
                      float(intr.ppy), coeffs)


def extrinsics_to_T(extr) -> np.ndarray:
    """librealsense ``rs2_extrinsics`` (p_to = R p_from + t; ``rotation`` column-major) -> (4, 4) T_to_from."""
    R = np.asarray(extr.rotation, dtype=float).reshape(3, 3).T
    return make_T(R, np.asarray(extr.translation, dtype=float))


class RealSenseImages:
    """Frames of one image stream (``infrared1`` or ``color``) plus, alongside, the depth stream (only for its
    extrinsics). ``grab()`` -> (image uint8, :class:`Intrinsics`, T_depth_stream (4, 4))."""

    def __init__(self, stream: str = "infrared1", width_px: int = 1280, height_px: int = 720, fps: int = 15,
                 serial: str = ""):
        if stream not in ("infrared1", "color"):
            raise ValueError(f"stream must be infrared1 or color, got {stream!r}")
        self.stream, self.size, self.fps, self.serial = stream, (width_px, height_px), fps, serial
        self.rs = import_pyrealsense2()
        self.pipeline = None

    def start(self) -> None:
        rs = self.rs
        config = rs.config()
        if self.serial:
            config.enable_device(self.serial)
        w, h = self.size
        if self.stream == "infrared1":
            config.enable_stream(rs.stream.infrared, 1, w, h, rs.format.y8, self.fps)
        else:
            config.enable_stream(rs.stream.color, w, h, rs.format.bgr8, self.fps)
        # depth beside, for its profile (the extrinsics): on the stereo module it must match the infrared
        # stream's size and rate; the colour sensor is separate, so any D435 depth mode does there
        dw, dh, dfps = (w, h, self.fps) if self.stream == "infrared1" else (640, 480, 15)
        config.enable_stream(rs.stream.depth, dw, dh, rs.format.z16, dfps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:  # no device, busy (the realsense_bridge running?), mode not offered
            raise CaptureError(f"the RealSense refused {self.stream} {w}x{h}@{self.fps}: {exc} (is the "
                               "realsense_bridge holding the camera? stop it while calibrating)") from None
        self.pipeline = pipeline
        depth_sensor = profile.get_device().first_depth_sensor()
        if self.stream == "infrared1" and depth_sensor.supports(rs.option.emitter_enabled):
            depth_sensor.set_option(rs.option.emitter_enabled, 0)
        kind = rs.stream.infrared if self.stream == "infrared1" else rs.stream.color
        self._image_profile = profile.get_stream(kind, 1 if self.stream == "infrared1" else -1)
        self._depth_profile = profile.get_stream(rs.stream.depth)

    def grab(self, settle_frames: int = 10, timeout_s: float = 2.0) -> tuple[np.ndarray, Intrinsics, np.ndarray]:
        """The newest frame after ``settle_frames`` (auto exposure after a move, the projector switched off)."""
        if self.pipeline is None:
            raise CaptureError("grab before start")
        frame = None
        for _ in range(settle_frames + 1):
            ok, frames = self.pipeline.try_wait_for_frames(int(timeout_s * 1000))
            if not ok:
                raise CaptureError(f"no frame from the RealSense within {timeout_s} s")
            frame = frames.get_infrared_frame(1) if self.stream == "infrared1" else frames.get_color_frame()
        vsp = self._image_profile.as_video_stream_profile()
        T_depth_stream = extrinsics_to_T(self._image_profile.get_extrinsics_to(self._depth_profile))
        # copy: the buffer goes back to librealsense's pool with the frame
        return np.array(np.asanyarray(frame.get_data()), copy=True), intrinsics_from_rs(vsp.get_intrinsics()), \
            T_depth_stream

    def stop(self) -> None:
        pipeline, self.pipeline = self.pipeline, None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError:
                pass


@dataclass
class Settle:
    """Feed joint states; :meth:`update` is True once the arm has stopped: no joint moved more than ``still_rad``
    over the last ``hold_s``, and (when a goal position is given) the TCP is within ``goal_tol_m`` of it."""

    hold_s: float = 1.0
    still_rad: float = 0.001
    goal_tol_m: float = 0.005
    goal_m: tuple[float, float, float] | None = None
    _window: deque = field(default_factory=deque)

    def update(self, t_s: float, q_rad, tcp_m=None) -> bool:
        q = np.asarray(q_rad, dtype=float)
        self._window.append((t_s, q))
        # keep the newest sample at least hold_s old as the window's start: the window spans >= hold_s
        while len(self._window) > 1 and self._window[1][0] <= t_s - self.hold_s:
            self._window.popleft()
        if t_s - self._window[0][0] < self.hold_s:  # not yet hold_s of history
            return False
        Q = np.stack([w[1] for w in self._window])
        if float(np.max(Q.max(axis=0) - Q.min(axis=0))) > self.still_rad:
            return False
        if self.goal_m is not None and tcp_m is not None:
            return float(np.linalg.norm(np.asarray(tcp_m) - np.asarray(self.goal_m))) <= self.goal_tol_m
        return True


def suggest_goals(camera: Camera = INDY7.camera, n: int = 12, seed: int = 0) -> list[dict]:
    """``n`` goals ``{"position": [3], "rpy": [3]}`` (base frame) for a marker on the flange plate, facing the
    camera at ``camera`` (the table's nominal mounting: it only needs to be roughly right): TCP positions on a
    grid between base and camera, flange z toward the camera, tilted up to 25 deg about two axes and rolled about
    its own axis, so the relative rotations span several axes (what :func:`calibration.check_motion` asks)."""
    rng = np.random.default_rng(seed)
    cam = np.asarray(camera.position_m)
    grid = [(x, y, z) for x in (0.35, 0.5, 0.65) for y in (-0.3, -0.15) for z in (0.3, 0.5)]
    goals = []
    for i in range(n):
        p = np.asarray(grid[i % len(grid)]) + rng.uniform(-0.03, 0.03, 3)
        z = cam - p
        z = z / np.linalg.norm(z)  # flange z (the marker's normal) toward the camera
        x = np.cross([0.0, 0.0, 1.0], z)
        x = x / np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z], axis=1)
        tilt = np.radians(25.0) * np.array([math.cos(2.4 * i), math.sin(2.4 * i), 0.0])  # about flange x and y
        roll = np.radians(rng.uniform(-60.0, 60.0))
        R = R @ rpy_to_matrix((tilt[0], tilt[1], roll))
        goals.append({"position": [round(float(v), 4) for v in p],
                      "rpy": [round(float(v), 4) for v in matrix_to_rpy(R)]})
    return goals
