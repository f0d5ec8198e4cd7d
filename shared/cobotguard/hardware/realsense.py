"""The RealSense depth bridge's core: raw z16 depth frames in, ``DepthFrame`` messages on ``sensor/depth`` out.

:class:`DepthBridge` is synchronous and owns no thread, clock or socket: the shell (``services/realsense_bridge``)
calls :meth:`DepthBridge.tick` in its loop with the time (the stamps' wall clock is read only when it gives none,
as ``messages.stamp`` does), and publishes what it returns (a ``DepthFrame`` or nothing, events as data). The
camera is behind :class:`FrameSource` (``start / read(timeout_s) / stop``):
:class:`~cobotguard.hardware.depth_sources.RealSenseSource` (``pyrealsense2``), or frames from memory or a file
(``SyntheticSource``, ``RecordedSource``) for everything after the device read, in the tests and without hardware.

What a frame must be to be published (else it is dropped, counted, and the first of each kind since the last good
frame is an ``error`` event): the configured size, format z16, a finite positive depth scale, finite pinhole
intrinsics (fx, fy > 0, the principal point inside the image, no distortion: the D435's depth stream is
rectified and reports zero coefficients; a DepthFrame has no distortion fields), and new: a frame number after
the last one, captured (where the device clock is the host's) no more than ``max_frame_age_s`` ago. The bridge
never publishes a frame twice, nor one it made up: perception treats missing depth as unknown (the critic
reports unknown and the ik holds), which is the safe answer to a camera that stalls.

Faults: no valid frame for ``frame_timeout_s``: ``error`` ``camera_timeout``, once per outage; the source failing
(device unplugged, pipeline error) or no valid frame for ``restart_after_s``: ``error`` ``camera_lost``, once per
outage, the pipeline stopped and started again after a back-off (``restart_backoff_s`` doubling to
``restart_backoff_max_s``; each retry is counted, not reported); frames again: ``info`` ``camera_recovered``.
Another camera on the bus (the sim's, ``other_camera``): frames are read and judged, none published.

Units and frames: the image stays the device's uint16 z16 values with the device's ``depth_scale_m`` (metres per
unit; 0.001 on the D435), so nothing is re-quantised; depth is along the optical axis (z). The pose is the
calibration's (:class:`~cobotguard.hardware.extrinsics.CameraExtrinsics`): the optical frame (x right, y down,
z forward) in base. RealSense's ``ppx, ppy`` use the pixel-centre convention of the sim's ``cx, cy`` (pixel u's
centre is at u), so they are carried unchanged.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from cobotguard.hardware.extrinsics import DEFAULT_PATH, CameraExtrinsics
from cobotguard.interface import messages
from cobotguard.interface.keys import RATE_DEPTH_HZ
from cobotguard.robot.table import INDY7

# D435 depth modes of the perception benchmark (bench/voxelize.py SIZES) -> the frame rates the D435 offers in
# each (Intel RealSense D400 datasheet, USB 3; over USB 2 fewer are offered and the pipeline refuses the others).
D435_DEPTH_MODES: dict[tuple[int, int], tuple[int, ...]] = {
    (424, 240): (6, 15, 30, 60, 90),
    (640, 480): (6, 15, 30, 60, 90),
    (1280, 720): (6, 15, 30),
}
DISTORTION_TOL = 1e-6  # |coefficient| below which a distortion model counts as none (the D435 depth reports 0)
HOST_CLOCK_DOMAINS = ("global_time", "system_time")  # RealSense timestamp domains on the host's wall clock
PINHOLE_MODELS = ("none", "brown_conrady", "inverse_brown_conrady", "modified_brown_conrady")


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


class SourceError(RuntimeError):
    """The frame source failed: no device, the device lost, the pipeline refused the mode, an unreadable file."""


@dataclass(frozen=True)
class RawDepth:
    """One frame as the device gives it: ``image`` (H, W) uint16 (z16 units, 0 = no return), ``format`` by its
    RealSense name ("z16"), ``depth_scale_m`` [m per unit], intrinsics fx, fy, ppx, ppy [px] with the distortion
    ``model`` and its ``coeffs`` (5,), the device's ``timestamp_ms`` in ``timestamp_domain`` ("global_time" and
    "system_time": the host's wall clock, ms since the epoch; "hardware_clock" or "none": not comparable with it)
    and ``frame_number``."""

    image: np.ndarray
    depth_scale_m: float
    fx: float
    fy: float
    ppx: float
    ppy: float
    frame_number: int
    timestamp_ms: float = 0.0
    timestamp_domain: str = "none"
    format: str = "z16"
    model: str = "brown_conrady"
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)


class FrameSource(Protocol):
    """A depth camera as the bridge uses it. ``start()`` opens it (raises :class:`SourceError`); ``read(timeout_s)``
    returns the next frame, or None when none came within ``timeout_s`` (raises :class:`SourceError` when the
    device is lost); ``stop()`` closes it and never raises. ``describe()`` names it for the status."""

    def start(self) -> None: ...

    def read(self, timeout_s: float) -> RawDepth | None: ...

    def stop(self) -> None: ...

    def describe(self) -> str: ...


@dataclass(frozen=True)
class RealSenseConfig:
    """RealSense depth bridge configuration (``cobotguard realsense_bridge --help``)."""

    extrinsics: Path = DEFAULT_PATH
    """Camera extrinsics file (YAML/JSON, written by ``cobotguard calibrate-camera``; ``hardware/extrinsics.py``):
    the optical frame in base. Without it the bridge does not start, unless ``--extrinsics-from-table``."""
    extrinsics_from_table: bool = False
    """Use the robot table's nominal camera pose (``INDY7.camera``, the sim's mounting) instead of the file."""
    width_px: int = 424
    """Depth mode width (D435: 424x240, 640x480, 1280x720)."""
    height_px: int = 240
    """Depth mode height."""
    fps: int = int(RATE_DEPTH_HZ)
    """Frame rate (D435: 6, 15, 30, 60, 90 at 424x240 and 640x480; 6, 15, 30 at 1280x720)."""
    serial: str = ""
    """Serial number of the camera to open ("" = the first one found)."""
    min_range_m: float = INDY7.camera.min_range_m
    """Depth below this is no return (the DepthFrame's min range; the D435's min-Z is ~0.2-0.5 m by mode)."""
    max_range_m: float = INDY7.camera.max_range_m
    """Depth beyond this is no return (the DepthFrame's max range)."""
    read_timeout_s: float = 0.2
    """Longest one read waits for a frame (the loop's beat)."""
    frame_timeout_s: float = 1.0
    """No frame for this long: ``camera_timeout`` (perception reports its critic unknown far sooner: after 2 camera
    periods without a frame)."""
    restart_after_s: float = 3.0
    """No frame for this long: the pipeline is restarted (``camera_lost``), as when the device fails."""
    restart_backoff_s: float = 0.5
    """Wait before the first restart of the pipeline; doubles per failed restart."""
    restart_backoff_max_s: float = 5.0
    """Longest wait between restarts."""
    max_frame_age_s: float = 0.5
    """A frame captured longer ago than this (device clock = host clock) is stale: dropped (a coarse check: perception
    rejects frames older than 2 camera periods by their origin stamp, the capture time)."""
    source_file: Path | None = None
    """Frames from a file instead of the camera (tests, demos without hardware; NOT a live camera): an MCAP
    recording of our recorder (its ``sensor/depth`` channel) or a ``.npz`` (``depth_sources.save_npz``), looped."""

    def __post_init__(self) -> None:
        modes = ", ".join(f"{w}x{h} at {'/'.join(map(str, f))} fps" for (w, h), f in D435_DEPTH_MODES.items())
        mode = (self.width_px, self.height_px)
        if mode not in D435_DEPTH_MODES:
            raise ValueError(f"depth mode {self.width_px}x{self.height_px} is not one of the D435 modes we cover: "
                             f"{modes}")
        if self.fps not in D435_DEPTH_MODES[mode]:
            raise ValueError(f"the D435 has no {self.fps} fps at {self.width_px}x{self.height_px}: it offers "
                             f"{', '.join(map(str, D435_DEPTH_MODES[mode]))} fps there")
        if not 0 <= self.min_range_m < self.max_range_m or not math.isfinite(self.max_range_m):
            raise ValueError(f"need 0 <= min_range_m < max_range_m, got [{self.min_range_m}, {self.max_range_m}]")
        if not 0 < self.read_timeout_s <= 1.0:
            raise ValueError(f"read_timeout_s must be in (0, 1] s, got {self.read_timeout_s}")
        if not self.frame_timeout_s > 1.0 / self.fps:
            raise ValueError(f"frame_timeout_s must be longer than one frame period ({1.0 / self.fps:.3f} s), got "
                             f"{self.frame_timeout_s}")
        if not self.restart_after_s >= self.frame_timeout_s:
            raise ValueError(f"restart_after_s ({self.restart_after_s}) must be >= frame_timeout_s "
                             f"({self.frame_timeout_s}): the timeout is reported before the restart")
        if not 0 < self.restart_backoff_s <= self.restart_backoff_max_s:
            raise ValueError(f"need 0 < restart_backoff_s <= restart_backoff_max_s, got {self.restart_backoff_s}, "
                             f"{self.restart_backoff_max_s}")
        if not self.max_frame_age_s > 0:
            raise ValueError(f"max_frame_age_s must be > 0, got {self.max_frame_age_s}")

    @property
    def mode(self) -> str:
        return f"{self.width_px}x{self.height_px}@{self.fps}"

    def load_extrinsics(self) -> CameraExtrinsics:
        """The camera pose: the file, or the table's nominal pose with ``extrinsics_from_table``; never a silent
        default (``ExtrinsicsError`` saying what to do)."""
        from cobotguard.hardware.extrinsics import ExtrinsicsError

        if self.extrinsics_from_table:
            return CameraExtrinsics.from_camera(INDY7.camera)
        if not Path(self.extrinsics).is_file():
            raise ExtrinsicsError(f"no camera extrinsics file {self.extrinsics}: run `cobotguard calibrate-camera` "
                                  "(it writes that file), give --extrinsics FILE, or --extrinsics-from-table for "
                                  "the table's nominal camera pose (the sim's mounting); the bridge never guesses "
                                  "where the camera is")
        return CameraExtrinsics.load(self.extrinsics)


@dataclass(frozen=True)
class TickOutput:
    """What the shell publishes: ``frame`` (a stamped ``messages.DepthFrame``, or None), ``events`` as
    ``(level, kind, message)``, and ``idle_s``: how long to wait before the next tick (the source is down and its
    restart not due; 0 after a read, which paces the loop itself)."""

    frame: object | None = None
    events: tuple[tuple[str, str, str], ...] = ()
    idle_s: float = 0.0


@dataclass
class _Outage:
    """Book-keeping of frames not arriving: since when, and which events were sent."""

    since_s: float
    timeout_reported: bool = False
    lost_reported: bool = False


@dataclass
class DepthBridge:
    """Raw frames to DepthFrames, faults and restarts (module docstring). ``tick(now_s) -> TickOutput``;
    ``close()`` stops the source; ``status(now_s)`` for the queryable."""

    cfg: RealSenseConfig
    source: FrameSource
    extrinsics: CameraExtrinsics
    now_s: float = 0.0
    counts: dict = field(default_factory=lambda: {"frames": 0, "dropped": 0, "timeouts": 0, "lost": 0,
                                                  "restarts": 0, "start_failures": 0})
    last_error: str | None = None
    state: str = "starting"  # starting | streaming | waiting (no frame) | restarting (source down) | blocked

    def __post_init__(self) -> None:
        self.running = False
        self.seq = 0
        self.restart_at_s = self.now_s  # the first start is due at once
        self.backoff_s = self.cfg.restart_backoff_s
        self.last_frame_s: float | None = None
        self.last_number: int | None = None  # frame number of the last accepted frame since the source started
        self.outage = _Outage(self.now_s)  # frames are missing until the first one
        self.reported: set[str] = set()  # bad-frame kinds reported since the last good frame
        self.blocked_by: str | None = None
        self.starts = 0
        self.started_s = self.now_s

    # ---------------------------------------------------------------- faults
    def _error(self, kind: str, message: str, events: list) -> None:
        self.last_error = message
        events.append(("error", kind, message))

    def _lost(self, now_s: float, reason: str, events: list) -> None:
        """The source failed (or stalled past ``restart_after_s``): stop it, restart after the back-off."""
        if self.running:
            self.source.stop()
            self.running = False
        self.counts["lost"] += 1
        if not self.outage.lost_reported:
            self.outage.lost_reported = True
            self._error("camera_lost", f"{reason}; restarting the pipeline (back-off {self.backoff_s:.1f} s, "
                                       f"up to {self.cfg.restart_backoff_max_s:.1f} s)", events)
        self.restart_at_s = now_s + self.backoff_s
        self.backoff_s = min(2 * self.backoff_s, self.cfg.restart_backoff_max_s)
        self.state = "restarting"

    def _check_gap(self, now_s: float, events: list) -> None:
        gap = now_s - self.outage.since_s
        if gap > self.cfg.frame_timeout_s and not self.outage.timeout_reported:
            self.outage.timeout_reported = True
            self.counts["timeouts"] += 1
            what = "since the last one" if self.last_frame_s is not None else "since the bridge started"
            self._error("camera_timeout", f"no valid depth frame for {gap:.1f} s {what} (frame_timeout_s "
                                          f"{self.cfg.frame_timeout_s:g}; {self.source.describe()}): nothing is "
                                          "published, perception reports unknown", events)
            if self.state == "streaming":
                self.state = "waiting"
        # measured from the last frame or the last start, whichever is later: a fresh pipeline gets its time
        if self.running and now_s - max(self.outage.since_s, self.started_s) > self.cfg.restart_after_s:
            self._lost(now_s, f"no valid depth frame for {gap:.1f} s (restart_after_s "
                              f"{self.cfg.restart_after_s:g})", events)

    def _refuse(self, kind: str, reason: str, events: list) -> None:
        self.counts["dropped"] += 1
        self.last_error = reason
        if kind not in self.reported:
            self.reported.add(kind)
            events.append(("error", kind, f"depth frame dropped, not published: {reason}"))

    # ---------------------------------------------------------------- tick
    def tick(self, now_s: float, now_ns: int | None = None, other_camera: str | None = None) -> TickOutput:
        """One step: start the source if it is down and due, read one frame (waits up to ``read_timeout_s``),
        judge it, and return the message to publish. ``now_ns``: the wall clock for the stamps (default: now);
        ``other_camera``: a service alive on the bus that publishes ``sensor/depth`` too (nothing is published)."""
        events: list[tuple[str, str, str]] = []
        if other_camera is not None:
            if self.blocked_by is None:
                self._error("other_camera", f"{other_camera} is alive on this bus and publishes sensor/depth too: "
                                            "no frame is published while it is", events)
            self.blocked_by, self.state = other_camera, "blocked"
        elif self.blocked_by is not None:
            events.append(("info", "other_camera", f"{self.blocked_by} is gone: publishing depth again"))
            self.blocked_by, self.state = None, "waiting" if self.running else "restarting"
        if not self.running:
            if now_s < self.restart_at_s:
                self._check_gap(now_s, events)
                return TickOutput(events=tuple(events), idle_s=min(self.restart_at_s - now_s, 0.1))
            try:
                self.source.start()
            except SourceError as exc:
                self.counts["start_failures"] += 1
                self._lost(now_s, f"cannot start {self.source.describe()}: {exc}", events)
                self._check_gap(now_s, events)
                return TickOutput(events=tuple(events))
            self.running, self.last_number, self.started_s = True, None, now_s
            self.counts["restarts"] += self.starts > 0
            self.starts += 1
            if self.state != "blocked":
                self.state = "waiting"
        try:
            raw = self.source.read(self.cfg.read_timeout_s)
        except SourceError as exc:
            self._lost(now_s, f"{self.source.describe()} failed: {exc}", events)
            return TickOutput(events=tuple(events))
        if raw is None:
            self._check_gap(now_s, events)
            return TickOutput(events=tuple(events))
        msg = self._accept(raw, now_s, now_ns, events)
        if msg is None or self.blocked_by is not None:
            self._check_gap(now_s, events)
            return TickOutput(events=tuple(events))
        return TickOutput(msg, tuple(events))

    def _accept(self, raw: RawDepth, now_s: float, now_ns: int | None, events: list):
        """The DepthFrame of ``raw``, or None (refused: an event, counted)."""
        now_ns = time.time_ns() if now_ns is None else now_ns  # after the read: the stamps' wall clock
        reason = self._judge(raw, now_ns)
        if reason is not None:
            self._refuse(*reason, events)
            return None
        origin_ns = self._capture_ns(raw, now_ns)
        if self.outage.timeout_reported or self.outage.lost_reported:
            gap = now_s - self.outage.since_s
            events.append(("info", "camera_recovered", f"depth frames again after {gap:.1f} s "
                                                       f"({self.source.describe()})"))
        self.outage = _Outage(now_s)
        self.backoff_s = self.cfg.restart_backoff_s
        self.reported.clear()
        self.last_frame_s, self.last_number = now_s, raw.frame_number
        if self.blocked_by is not None:
            return None  # judged and counted as read, not published
        self.state = "streaming"
        self.counts["frames"] += 1
        self.seq += 1
        return self._message(raw, origin_ns, now_ns)

    def _judge(self, raw: RawDepth, now_ns: int) -> tuple[str, str] | None:
        """(event kind, reason) why ``raw`` must not be published, or None."""
        c, img = self.cfg, raw.image
        if raw.format != "z16":
            return "depth_format", f"format {raw.format!r}, expected z16 (uint16 depth units)"
        if not (isinstance(img, np.ndarray) and img.dtype == np.uint16 and img.ndim == 2):
            return "depth_format", (f"image is {getattr(img, 'dtype', type(img).__name__)} of shape "
                                    f"{getattr(img, 'shape', None)}, expected (H, W) uint16")
        if img.shape != (c.height_px, c.width_px):
            return "depth_size", f"{img.shape[1]}x{img.shape[0]}, configured {c.width_px}x{c.height_px}"
        scale = raw.depth_scale_m
        if not (_finite(scale) and scale > 0):
            return "depth_scale", f"depth scale {scale!r} m per unit, expected finite and > 0"
        intr = dict(fx=raw.fx, fy=raw.fy, ppx=raw.ppx, ppy=raw.ppy)
        if not all(_finite(v) for v in intr.values()):
            return "depth_intrinsics", f"non-finite intrinsics {intr}"
        if raw.fx <= 0 or raw.fy <= 0 or not (0 <= raw.ppx < c.width_px and 0 <= raw.ppy < c.height_px):
            return "depth_intrinsics", f"intrinsics {intr} out of range for {c.width_px}x{c.height_px}"
        try:
            coeffs = np.asarray(raw.coeffs, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            return "depth_intrinsics", f"unreadable distortion coefficients {raw.coeffs!r}"
        if not np.all(np.isfinite(coeffs)):
            return "depth_intrinsics", f"non-finite distortion coefficients {coeffs.tolist()}"
        if raw.model not in PINHOLE_MODELS or np.any(np.abs(coeffs) > DISTORTION_TOL):
            return "depth_intrinsics", (f"distortion {raw.model} {coeffs.tolist()}: a DepthFrame is pinhole "
                                        "(the D435's depth stream is rectified, coefficients 0)")
        if self.last_number is not None and raw.frame_number <= self.last_number:
            return "depth_stale", f"frame number {raw.frame_number} after {self.last_number}: a repeated frame"
        if raw.timestamp_domain in HOST_CLOCK_DOMAINS:
            age_s = (now_ns - raw.timestamp_ms * 1e6) / 1e9
            if age_s > c.max_frame_age_s:
                return "depth_stale", f"captured {age_s:.2f} s ago (max_frame_age_s {c.max_frame_age_s:g})"
        return None

    @staticmethod
    def _capture_ns(raw: RawDepth, now_ns: int) -> int | None:
        """The capture time on the host's wall clock (the header's origin stamp), when the device says it; a
        device clock ahead of the host is clamped to now (latency is never negative)."""
        if raw.timestamp_domain not in HOST_CLOCK_DOMAINS:
            return None
        return min(int(raw.timestamp_ms * 1e6), now_ns)

    def _message(self, raw: RawDepth, origin_ns: int | None, now_ns: int):
        msg = messages.DepthFrame()
        messages.stamp(msg, self.seq, origin_ns, now_ns)
        msg.width, msg.height = self.cfg.width_px, self.cfg.height_px
        msg.fx, msg.fy, msg.cx, msg.cy = float(raw.fx), float(raw.fy), float(raw.ppx), float(raw.ppy)
        msg.depth_scale_m = float(raw.depth_scale_m)
        msg.min_range_m, msg.max_range_m = self.cfg.min_range_m, self.cfg.max_range_m
        msg.p_base_cam_m[:] = list(self.extrinsics.p_base_cam_m)
        msg.q_base_cam_wxyz[:] = list(self.extrinsics.q_base_cam_wxyz)
        msg.data = raw.image.astype("<u2", copy=False).tobytes()
        return msg

    # ---------------------------------------------------------------- lifecycle
    def close(self) -> None:
        if self.running:
            self.source.stop()
            self.running = False

    def status(self, now_s: float) -> dict:
        e = self.extrinsics
        age = None if self.last_frame_s is None else round(now_s - self.last_frame_s, 3)
        return {"state": self.state, "source": self.source.describe(), "mode": self.cfg.mode,
                "last_frame_age_s": age, "last_error": self.last_error, "blocked_by": self.blocked_by,
                "extrinsics": {"source": e.source, "file": None if self.cfg.extrinsics_from_table
                               else str(self.cfg.extrinsics), "rms_m": e.rms_m, "created": e.created,
                               "p_base_cam_m": list(e.p_base_cam_m), "q_base_cam_wxyz": list(e.q_base_cam_wxyz)},
                **self.counts}
