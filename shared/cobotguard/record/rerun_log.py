"""rerun view of the bus: robot frames, depth point cloud, voxels, critic curves and latencies.

    cobotguard rerun --rrd runs/view.rrd --seconds 30        # live bus -> .rrd file
    cobotguard rerun --serve                                 # live bus -> gRPC server (``rerun rerun+http://...``)
    cobotguard rerun --mcap runs/record/x.mcap --rrd x.rrd   # MCAP recording -> .rrd

rerun can also open our MCAP directly (``rerun x.mcap`` / ``rerun mcap convert``: its protobuf decoder
reads the FileDescriptorSet schemas) but shows raw fields; this logger gives the semantic view.

Entities (``world`` = robot base frame, z up, m):
- ``world/robot/<link>``, ``world/robot/tcp``: ``Transform3D`` of each link (T_base_link from the joint
  state through :func:`cobotguard.robot.kinematics.link_transforms`) with axes; ``world/robot/skeleton``:
  the link origins as a line strip; ``joints/q/<i>``: joint angles [rad];
- ``world/depth``: the depth frame back-projected to base-frame points (intrinsics and camera pose from
  the DepthFrame itself, so a real camera works the same), every ``depth_stride``-th pixel;
- ``world/voxels``, ``world/occupancy``: occupied voxel centres (>= ``voxel_threshold``) as boxes;
- ``critic/body``, ``critic/tool``: safety critic values; ``latency/<key>/transit_ms`` (receive - stamp)
  and ``latency/<key>/from_origin_ms`` (receive - origin stamp: end to end from the sensor frame);
- ``events``: the JSON events as text log entries.
Time: timeline ``log_time`` (receive time, the MCAP log_time when converting).
"""

from __future__ import annotations

import logging
import queue
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import tyro

from cobotguard.geometry import quat_to_matrix
from cobotguard.interface import messages as M
from cobotguard.interface.commands import parse_event
from cobotguard.record.channels import spec_for, split_key
from cobotguard.robot.kinematics import link_transforms

log = logging.getLogger("cobotguard.rerun")
_LEVELS = {"info": "INFO", "warn": "WARN", "error": "ERROR"}


def depth_points(frame, stride: int = 4) -> np.ndarray:
    """DepthFrame -> (N, 3) points in the base frame, every ``stride``-th pixel in u and v.
    p_cam = z ((u - cx) / fx, (v - cy) / fy, 1); p_base = R_base_cam p_cam + p_base_cam."""
    z = M.depth_image(frame)[::stride, ::stride]
    v, u = np.nonzero(z > 0)
    zz = z[v, u].astype(np.float64)
    u, v = u * stride, v * stride
    p_cam = np.stack([(u - frame.cx) / frame.fx * zz, (v - frame.cy) / frame.fy * zz, zz], axis=1)
    R = quat_to_matrix(np.asarray(frame.q_base_cam_wxyz, dtype=float))
    return p_cam @ R.T + np.asarray(frame.p_base_cam_m, dtype=float)


def voxel_centres(grid, threshold: int = 128) -> np.ndarray:
    """VoxelGrid -> (N, 3) centres [m, base] of voxels with occupancy >= threshold."""
    occ = M.voxel_array(grid)
    idx = np.argwhere(occ >= threshold)
    return np.asarray(grid.origin_m, dtype=float) + (idx + 0.5) * float(grid.voxel_m)


class RerunLogger:
    """Decodes bus samples and logs them to a rerun ``RecordingStream`` (any sink: file, gRPC, memory)."""

    def __init__(self, rec: rr.RecordingStream, depth_stride: int = 4, voxel_threshold: int = 128):
        self.rec, self.depth_stride, self.voxel_threshold = rec, depth_stride, voxel_threshold
        self.logged = 0
        self._rel = ""
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def log(self, key: str, payload: bytes, recv_ns: int) -> bool:
        """Log one sample received at ``recv_ns``; False if nothing was logged (unknown or bad payload)."""
        spec, parts = spec_for(key, payload), split_key(key)
        if spec is None or parts is None:
            return False
        self._rel = parts[1]
        self.rec.set_time("log_time", timestamp=np.datetime64(recv_ns, "ns"))
        try:
            if spec.message_encoding == "protobuf":
                msg = M.decode(M.message_class(spec.message), payload)
                getattr(self, f"_log_{spec.message}", lambda m: None)(msg)
                self._latency(parts[1], msg.header, recv_ns)
            elif spec.message == "events":
                ev = parse_event(payload)  # a CommandError (ValueError) whatever a hostile payload holds
                self.rec.log("events", rr.TextLog(f"{ev.get('service')}: {ev.get('kind')}: {ev.get('message')}",
                                                  level=_LEVELS.get(ev.get("level"), "INFO")))
            else:
                return False
        except (M.DecodeError, ValueError, AttributeError) as exc:
            log.debug("not logged %s: %s", key, exc)
            return False
        self.logged += 1
        return True

    def _latency(self, rel: str, h, recv_ns: int) -> None:
        if h.stamp_ns:
            self.rec.log(f"latency/{rel}/transit_ms", rr.Scalars((recv_ns - h.stamp_ns) / 1e6))
        if h.origin_stamp_ns and h.origin_stamp_ns != h.stamp_ns:
            self.rec.log(f"latency/{rel}/from_origin_ms", rr.Scalars((recv_ns - h.origin_stamp_ns) / 1e6))

    def _log_JointState(self, js) -> None:  # noqa: N802 (named after the message)
        q = M.finite_vector(js.q_rad, 6, "JointState.q_rad")
        Ts = link_transforms(q)
        for name, T in Ts.items():
            self.rec.log(f"world/robot/{name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
                         rr.TransformAxes3D(0.15 if name == "tcp" else 0.06))
        self.rec.log("world/robot/skeleton", rr.LineStrips3D([np.stack([T[:3, 3] for T in Ts.values()])]))
        for i, v in enumerate(q):
            self.rec.log(f"joints/q/{i}", rr.Scalars(float(v)))

    def _log_DepthFrame(self, f) -> None:  # noqa: N802
        self.rec.log("world/depth", rr.Points3D(depth_points(f, self.depth_stride), radii=0.004))

    def _voxels(self, path: str, g) -> None:
        c = voxel_centres(g, self.voxel_threshold)
        self.rec.log(path, rr.Boxes3D(centers=c, half_sizes=np.full_like(c, float(g.voxel_m) / 2)))

    def _log_VoxelGrid(self, g) -> None:  # noqa: N802 (voxels and occupancy share the message type)
        self._voxels("world/occupancy" if self._rel == "perception/occupancy" else "world/voxels", g)

    def _log_Critic(self, c) -> None:  # noqa: N802
        self.rec.log("critic/body", rr.Scalars(float(c.body)))
        self.rec.log("critic/tool", rr.Scalars(float(c.tool)))

    def _log_JointCommand(self, c) -> None:  # noqa: N802
        for i, v in enumerate(c.q_rad):
            self.rec.log(f"joints/q_cmd/{i}", rr.Scalars(float(v)))


def make_logger(rec: rr.RecordingStream, **kw) -> RerunLogger:
    return RerunLogger(rec, **kw)


def mcap_to_rrd(paths: list[Path], rrd: Path, application_id: str = "cobotguard", **kw) -> int:
    """Convert MCAP recordings to a semantic ``.rrd``; returns the number of samples logged."""
    from cobotguard.record.replay import merged

    rec = rr.RecordingStream(application_id)
    rec.save(str(rrd))
    lg = make_logger(rec, **kw)
    for t_ns, key, payload in merged(paths):
        lg.log(key, payload, t_ns)
    rec.flush()
    rec.disconnect()
    return lg.logged


@dataclass(frozen=True)
class RerunArgs:
    mcap: tuple[Path, ...] = ()
    """convert these MCAP files instead of watching the live bus"""
    rrd: Path | None = None
    """write a .rrd file"""
    serve: bool = False
    """serve the live view over gRPC (connect a viewer to the printed URL)"""
    grpc_port: int = 9876
    """--serve: port of the gRPC server"""
    bind: str = "127.0.0.1"
    """--serve: address to listen on (0.0.0.0 for viewers on other machines)"""
    spawn: bool = False
    """spawn a native viewer (needs a display)"""
    key_expr: str = ""
    """live: what to watch; default cobotguard/<robot>/**"""
    seconds: float = 0.0
    """live: stop after this long (0 = until Ctrl-C)"""
    depth_stride: int = 4
    """log every n-th depth pixel in u and v"""


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(RerunArgs, args=argv, description="rerun view of the cobotguard bus or of MCAP recordings")
    if args.mcap:
        if args.rrd is None:
            raise SystemExit("cobotguard rerun --mcap needs --rrd OUT.rrd (or open the MCAP with `rerun x.mcap`)")
        n = mcap_to_rrd(list(args.mcap), args.rrd, depth_stride=args.depth_stride)
        print(f"{n} samples -> {args.rrd}")
        return 0
    if not (args.rrd or args.serve or args.spawn):
        raise SystemExit("cobotguard rerun: choose --rrd FILE, --serve or --spawn (or --mcap ... --rrd FILE)")
    from cobotguard.bus import BusConfig
    from cobotguard.node import Node

    rec = rr.RecordingStream("cobotguard")
    sinks = []
    if args.rrd:
        sinks.append(rr.FileSink(str(args.rrd)))
    if args.serve:
        server = rr.GrpcServerSink(bind_ip=args.bind, port=args.grpc_port)
        sinks.append(server)
        print(f"serving: rerun {server.uri}", flush=True)
    if args.spawn:
        rec.spawn(connect=False)
        sinks.append(rr.GrpcSink())
    rec.set_sinks(*sinks)
    lg = make_logger(rec, depth_stride=args.depth_stride)
    cfg = BusConfig.from_env()
    # Latest-per-key inbox: the view may fall behind (point clouds are costly); it then skips, never lags.
    inbox: queue.Queue = queue.Queue(maxsize=256)

    def on_sample(s) -> None:
        try:
            inbox.put_nowait((str(s.key_expr), s.payload.to_bytes(), time.time_ns()))
        except queue.Full:
            pass

    def view(stop) -> None:  # a supervised worker; returning at --seconds ends the command
        t_end = time.monotonic() + args.seconds if args.seconds > 0 else float("inf")
        while not stop.is_set() and time.monotonic() < t_end:
            try:
                lg.log(*inbox.get(timeout=0.1))
            except queue.Empty:
                pass

    with Node("rerun", cfg, alive=False) as node:  # a client of the system: no token
        node.subscribe(args.key_expr or cfg.keys.everything, on_sample)
        node.worker("view", view, on_crash="exit")
        code = node.run()
    rec.flush()
    print(f"{lg.logged} samples logged", flush=True)
    return code

