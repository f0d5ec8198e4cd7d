"""RealSense bridge service: the D435's depth on the sim camera's key (see README.md, docs/real_robot.md).

Thin Zenoh shell over :class:`cobotguard.hardware.realsense.DepthBridge` with a frame source of
:mod:`cobotguard.hardware.depth_sources` (the camera through ``pyrealsense2``, or ``--source-file``'s frames). One
supervised loop, ``camera``: each tick reads at most one frame (waiting up to ``read_timeout_s``: the camera paces
the loop), and publishes the core's DepthFrame and events. Whether a sim (whose camera publishes the same key) is
alive on the bus comes from the liveliness tokens. An exception there restarts the loop after the source is
stopped: the core starts the source again.
"""

from __future__ import annotations

import logging
import threading
import time

import tyro
from cobotguard.bus import BusConfig, Health, stream_publisher
from cobotguard.hardware.realsense import DepthBridge, RealSenseConfig, TickOutput
from cobotguard.node import Node

log = logging.getLogger("cobotguard.realsense_bridge")
SERVICE = "realsense_bridge"
OTHER_CAMERAS = ("sim", "fake_indy7")  # services whose camera publishes sensor/depth


class CameraShell:
    """The core's ticks on the bus: the depth publisher, the status queryable, the other cameras' tokens."""

    def __init__(self, node: Node, core: DepthBridge, health: Health):
        self.node, self.core, self.health = node, core, health
        self.pub = stream_publisher(node.session, node.keys.depth)
        node.queryable(node.keys.camera_status, lambda _p: self.status())

    def step(self) -> float:
        """One tick; returns how long to wait before the next (0 after a read, which waited for the camera)."""
        alive = self.health.snapshot()
        other = next((name for name in OTHER_CAMERAS if alive.get(name)), None)
        out = self.core.tick(time.monotonic(), other_camera=other)
        self.publish(out)
        return out.idle_s

    def publish(self, out: TickOutput) -> None:
        for level, kind, message in out.events:
            self.node.events.publish(level, kind, message)
        if out.frame is not None:
            self.pub.put(out.frame.SerializeToString())

    def status(self) -> dict:
        # no lock: the counts are ints read whole, and the tick may block on the camera for read_timeout_s
        return {"service": SERVICE, **self.core.status(time.monotonic())}


def camera_loop(shell: CameraShell, hb) -> None:
    """The ``camera`` worker: ticks until stopped; the source is stopped on the way out (a stop or a crash)."""
    try:
        while not hb.is_set():
            idle = shell.step()
            if idle > 0:
                hb.wait(idle)
    finally:
        shell.core.close()


def run(cfg: RealSenseConfig, bus: BusConfig, stop: threading.Event | None = None, source=None) -> int:
    """Serve until SIGINT / SIGTERM or ``stop``. ``source``: a :class:`~cobotguard.hardware.realsense.FrameSource`
    (tests); default the camera, or ``cfg.source_file``. Returns the exit code."""
    from cobotguard.hardware.depth_sources import make_source

    extrinsics = cfg.load_extrinsics()
    source = make_source(cfg) if source is None else source
    core = DepthBridge(cfg, source, extrinsics, time.monotonic())
    try:
        with Node(SERVICE, bus, stop=stop) as node:
            health = Health(node.keys).attach(node.session)
            shell = CameraShell(node, core, health)
            # a tick waits up to read_timeout_s; starting a RealSense pipeline takes up to ~2 s
            node.worker("camera", lambda hb: camera_loop(shell, hb), on_crash="restart",
                        deadline_s=max(5.0, 3 * cfg.read_timeout_s))
            e = extrinsics
            log.info("realsense_bridge: %s, depth %s, range [%.2f, %.2f] m, camera at %s (extrinsics: %s%s)",
                     source.describe(), cfg.mode, cfg.min_range_m, cfg.max_range_m,
                     [round(v, 4) for v in e.p_base_cam_m], e.source,
                     "" if cfg.extrinsics_from_table else f", {cfg.extrinsics}")
            if cfg.source_file is not None:
                node.events.publish("warn", "not_a_camera", f"depth frames come from {cfg.source_file}, looped: "
                                                            "not a live camera (tests and demos only)")
            return node.run()
    finally:
        core.close()


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(RealSenseConfig, args=argv, prog="cobotguard realsense_bridge",
                   description="RealSense bridge: D435 depth frames with intrinsics and the calibrated camera pose "
                               "on sensor/depth")
    from cobotguard.hardware.extrinsics import ExtrinsicsError
    from cobotguard.hardware.realsense import SourceError

    try:
        if cfg.source_file is None:
            from cobotguard.hardware.depth_sources import import_realsense

            import_realsense()
        return run(cfg, BusConfig.from_env())
    except (ImportError, ExtrinsicsError, SourceError) as exc:  # before the node: nothing to serve
        log.error("%s", exc)
        return 2
