"""Frame sources of the RealSense bridge (:class:`cobotguard.hardware.realsense.FrameSource`).

- :class:`RealSenseSource`: the camera through ``pyrealsense2`` (the ``bridge`` extra; imported here only, lazily,
  with an ImportError naming the extra). A pipeline with one stream, ``depth`` z16 at the configured mode; each
  read is ``try_wait_for_frames`` with the bridge's timeout, so a stalled or unplugged camera answers None
  rather than blocking (the bridge then reports the timeout and restarts the pipeline).
- :class:`SyntheticSource`: frames from memory, paced at ``fps`` and looped, each with a new frame number and a
  capture time of when it is read. For the tests and for running without hardware.
- :class:`RecordedSource`: the same, with the frames of a file: an MCAP recording of our recorder (its
  ``sensor/depth`` channel: the sim's or a real camera's frames, with their intrinsics) or a ``.npz`` written by
  :func:`save_npz`. The recording's camera pose is not used: the bridge's extrinsics are.
- :func:`synthetic_frames` (a plane with a box moving across it, exact in metres) and :func:`sim_frames` (the
  MuJoCo sim's depth camera looking at the Indy7 cell), and ``python -m cobotguard.hardware.depth_sources`` to
  write the latter to a ``.npz`` for ``cobotguard realsense_bridge --source-file``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from cobotguard.hardware.realsense import RawDepth, RealSenseConfig, SourceError
from cobotguard.robot.table import INDY7, Camera

INSTALL_HINT = "the RealSense bridge needs pyrealsense2, from the `bridge` extra: make setup (or pip install -e " \
               "'.[bridge]')"


def import_realsense():
    """The ``pyrealsense2`` module, or an ImportError naming the extra."""
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise ImportError(f"{exc}: {INSTALL_HINT}") from exc
    return rs


def rs_name(enum_value) -> str:
    """``rs.format.z16`` -> "z16" (pybind11 enums print as ``format.z16``)."""
    return str(enum_value).rsplit(".", 1)[-1]


class RealSenseSource:
    """The depth stream of a RealSense camera (D435) at ``cfg``'s mode; ``cfg.serial`` picks one of several."""

    def __init__(self, cfg: RealSenseConfig):
        self.cfg = cfg
        self.rs = import_realsense()
        self.pipeline = None
        self.device = f"RealSense {cfg.serial or '(first found)'}"

    def describe(self) -> str:
        return f"{self.device} depth {self.cfg.mode}"

    def start(self) -> None:
        rs, c = self.rs, self.cfg
        try:
            ctx = rs.context()
            devices = list(ctx.query_devices())
            serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
        except RuntimeError as exc:
            raise SourceError(f"librealsense cannot list devices: {exc}") from None
        if not devices:
            raise SourceError("no RealSense camera attached (librealsense finds no device: check the USB 3 cable "
                              "and `rs-enumerate-devices`; in a container, the /dev/bus/usb mapping)")
        if c.serial and c.serial not in serials:
            raise SourceError(f"no RealSense camera with serial {c.serial} (attached: {', '.join(serials)})")
        serial = c.serial or serials[0]
        config = rs.config()
        config.enable_device(serial)
        config.enable_stream(rs.stream.depth, c.width_px, c.height_px, rs.format.z16, c.fps)
        pipeline = rs.pipeline(ctx)
        try:
            profile = pipeline.start(config)
            device = profile.get_device()
            self.device = f"{device.get_info(rs.camera_info.name)} {serial}"
            self.depth_scale_m = device.first_depth_sensor().get_depth_scale()
        except RuntimeError as exc:  # "Couldn't resolve requests": the mode is not offered (USB 2?), busy...
            raise SourceError(f"camera {serial} refused depth {c.mode} z16: {exc}") from None
        self.pipeline = pipeline

    def read(self, timeout_s: float) -> RawDepth | None:
        if self.pipeline is None:
            raise SourceError("read before start")
        try:
            ok, frames = self.pipeline.try_wait_for_frames(max(1, int(1000 * timeout_s)))
            if not ok:
                return None
            depth = frames.get_depth_frame()
            if not depth:
                return None
            profile = depth.get_profile().as_video_stream_profile()
            intr = profile.get_intrinsics()
            # copy: the frame's buffer goes back to librealsense's pool when `depth` is released
            image = np.array(np.asanyarray(depth.get_data()), copy=True)
            return RawDepth(image=image, depth_scale_m=float(depth.get_units()), fx=intr.fx, fy=intr.fy,
                            ppx=intr.ppx, ppy=intr.ppy, frame_number=int(depth.get_frame_number()),
                            timestamp_ms=float(depth.get_timestamp()),
                            timestamp_domain=rs_name(depth.get_frame_timestamp_domain()),
                            format=rs_name(profile.format()), model=rs_name(intr.model), coeffs=tuple(intr.coeffs))
        except RuntimeError as exc:  # the device is gone or the pipeline broke
            raise SourceError(str(exc)) from None

    def stop(self) -> None:
        pipeline, self.pipeline = self.pipeline, None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError:  # the device is already gone
                pass


class SyntheticSource:
    """``frames`` (templates) served in turn at ``fps`` (looped unless ``loop`` is False: then None), each with a
    new frame number and its read time as capture time (``system_time``, the host clock)."""

    def __init__(self, frames: Sequence[RawDepth], fps: float, loop: bool = True, name: str = "synthetic",
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        if not frames:
            raise ValueError(f"{name}: no frames")
        self.frames, self.period_s, self.loop, self.name = list(frames), 1.0 / fps, loop, name
        self.clock, self.sleep = clock, sleep
        self.started = False
        self.index = 0
        self.number = 0

    def describe(self) -> str:
        return f"{self.name} ({len(self.frames)} frames, not a live camera)"

    def start(self) -> None:
        self.started, self.next_s = True, self.clock()

    def read(self, timeout_s: float) -> RawDepth | None:
        if not self.started:
            raise SourceError("read before start")
        wait = self.next_s - self.clock()
        if wait > timeout_s or (self.index >= len(self.frames) and not self.loop):
            self.sleep(timeout_s)
            return None
        if wait > 0:
            self.sleep(wait)
        self.next_s = max(self.next_s + self.period_s, self.clock())  # far behind: resync, never a burst
        frame = self.frames[self.index % len(self.frames)]
        self.index += 1
        self.number += 1
        return replace(frame, frame_number=self.number, timestamp_ms=time.time() * 1e3,
                       timestamp_domain="system_time")

    def stop(self) -> None:
        self.started = False


class RecordedSource(SyntheticSource):
    """The frames of a file (:func:`load_frames`), served like :class:`SyntheticSource`."""

    def __init__(self, path: str | Path, fps: float, loop: bool = True, **kw):
        super().__init__(load_frames(path), fps, loop, name=f"file {path}", **kw)


def make_source(cfg: RealSenseConfig):
    """The camera, or ``cfg.source_file``'s frames."""
    if cfg.source_file is not None:
        return RecordedSource(cfg.source_file, cfg.fps)
    return RealSenseSource(cfg)


# ---------------------------------------------------------------- files
def load_frames(path: str | Path) -> list[RawDepth]:
    """Frames of an MCAP recording (every ``.../sensor/depth`` message) or of a ``.npz`` (:func:`save_npz`)."""
    path = Path(path)
    if not path.is_file():
        raise SourceError(f"{path}: no such frame file")
    if path.suffix == ".npz":
        return _load_npz(path)
    if path.suffix == ".mcap":
        return _load_mcap(path)
    raise SourceError(f"{path}: frames come from an .mcap recording or a .npz (save_npz), not {path.suffix!r}")


def save_npz(path: str | Path, frames: Sequence[RawDepth]) -> Path:
    """``depth`` (N, H, W) uint16, ``depth_scale_m``, ``fx``, ``fy``, ``ppx``, ``ppy``, ``model``, ``coeffs`` (5,):
    the intrinsics of the first frame (all frames of a file share them)."""
    f0 = frames[0]
    np.savez_compressed(path, depth=np.stack([f.image for f in frames]).astype(np.uint16),
                        depth_scale_m=f0.depth_scale_m, fx=f0.fx, fy=f0.fy, ppx=f0.ppx, ppy=f0.ppy,
                        model=f0.model, coeffs=np.asarray(f0.coeffs, dtype=np.float64))
    return Path(path)


def _load_npz(path: Path) -> list[RawDepth]:
    try:
        with np.load(path, allow_pickle=False) as z:
            depth = z["depth"]
            if depth.dtype != np.uint16 or depth.ndim != 3 or not len(depth):
                raise SourceError(f"{path}: depth must be (N, H, W) uint16, got {depth.dtype} {depth.shape}")
            common = dict(depth_scale_m=float(z["depth_scale_m"]), fx=float(z["fx"]), fy=float(z["fy"]),
                          ppx=float(z["ppx"]), ppy=float(z["ppy"]),
                          model=str(z["model"]) if "model" in z else "none",
                          coeffs=tuple(float(c) for c in z["coeffs"]) if "coeffs" in z else (0.0,) * 5)
    except (OSError, KeyError, ValueError) as exc:
        raise SourceError(f"{path}: unreadable frame file ({exc})") from None
    return [RawDepth(image=np.ascontiguousarray(d), frame_number=i, **common) for i, d in enumerate(depth, 1)]


def _load_mcap(path: Path) -> list[RawDepth]:
    from cobotguard.interface import messages
    from cobotguard.interface.keys import attr_of

    try:
        from cobotguard.record.writer import read_messages
    except ImportError as exc:
        raise SourceError(f"{path}: reading MCAP needs the `mcap` package (the `ui` extra): {exc}") from None
    frames = []
    for _schema, channel, msg in read_messages(path):
        if attr_of(channel.topic) != "depth":
            continue
        try:
            f = messages.decode_stream("depth", msg.data)
        except messages.DecodeError as exc:
            raise SourceError(f"{path}: a sensor/depth message does not decode ({exc})") from None
        image = np.frombuffer(f.data, dtype="<u2").reshape(f.height, f.width).astype(np.uint16)
        frames.append(RawDepth(image=image, depth_scale_m=f.depth_scale_m, fx=f.fx, fy=f.fy, ppx=f.cx, ppy=f.cy,
                               frame_number=int(f.header.seq), model="none"))
    if not frames:
        raise SourceError(f"{path}: no sensor/depth messages in this recording")
    return frames


# ---------------------------------------------------------------- frames without a camera
def pinhole(width_px: int, height_px: int, camera: Camera = INDY7.camera) -> dict:
    """fx, fy, ppx, ppy [px] of the table camera's field of view at this size (the sim's intrinsics)."""
    c = replace(camera, width_px=width_px, height_px=height_px)
    return dict(fx=c.fx, fy=c.fy, ppx=c.cx, ppy=c.cy)


def synthetic_frames(width_px: int = 424, height_px: int = 240, n: int = 8, depth_scale_m: float = 0.001,
                     plane_m: float = 1.5, box_m: float = 0.8) -> tuple[list[RawDepth], list[np.ndarray]]:
    """``n`` frames of a wall at ``plane_m`` with a near box at ``box_m`` moving left to right, and their depth
    images in metres (H, W) float64 (what the raw values times the scale are, exactly)."""
    intr = pinhole(width_px, height_px)
    frames, depths = [], []
    for i in range(n):
        raw = np.full((height_px, width_px), round(plane_m / depth_scale_m), dtype=np.uint16)
        u0 = int((i + 0.5) * width_px / (n + 1))
        raw[height_px // 3: 2 * height_px // 3, u0: u0 + width_px // 8] = round(box_m / depth_scale_m)
        raw[::17, ::13] = 0  # holes: no return
        frames.append(RawDepth(image=raw, depth_scale_m=depth_scale_m, frame_number=i + 1, **intr))
        depths.append(raw.astype(np.float64) * depth_scale_m)
    return frames, depths


def sim_frames(width_px: int = 424, height_px: int = 240, n: int = 1, scenario: str = "crossing_0.2",
               seed: int = 0) -> list[RawDepth]:
    """``n`` frames of the MuJoCo sim's depth camera (``INDY7.camera`` at this size, its sensor noise) looking at
    the cell of ``scenario``, as uint16 mm: the frames the sim would publish, served through the bridge."""
    from cobotguard.scenario import load_scenario
    from cobotguard.sim.camera import DEPTH_SCALE_M, DepthCamera
    from cobotguard.sim.world import SimWorld

    world = SimWorld(load_scenario(scenario))
    cam = DepthCamera.with_resolution(width_px, height_px)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        depth_m = cam.render(world, rng)
        raw = np.clip(np.rint(depth_m.astype(np.float64) / DEPTH_SCALE_M), 0, 65535).astype(np.uint16)
        out.append(RawDepth(image=raw, depth_scale_m=DEPTH_SCALE_M, frame_number=i + 1, model="none",
                            **pinhole(width_px, height_px)))
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m cobotguard.hardware.depth_sources OUT.npz [--width W --height H --frames N]``: sim frames."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m cobotguard.hardware.depth_sources", description=main.__doc__)
    ap.add_argument("out", type=Path)
    ap.add_argument("--width", type=int, default=424)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--scenario", default="crossing_0.2")
    a = ap.parse_args(argv)
    frames = sim_frames(a.width, a.height, a.frames, a.scenario)
    print(f"wrote {save_npz(a.out, frames)}: {len(frames)} frames {a.width}x{a.height}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
