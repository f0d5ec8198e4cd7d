"""Perception service: the Zenoh shell over :class:`cobotguard.perception.core.PerceptionCore` (see README.md).

Start-up, before the node exists (so a bad model file never announces ``alive/perception``): load the model file
(``--model``, a missing or corrupt one is exit 2 with its reason), build the Warp voxelizer and launch its kernels
once (the kernel cache), run the network once. Then a :class:`cobotguard.node.Node`: depth frames, joint state
and the command state are decoded and checked in their callbacks (bad ones are ``bad_depth``,
``bad_joint_state``, ``bad_command_state`` error events); one ``control`` loop ticks on each joint state (50 Hz)
and publishes the core's outputs, every header's ``origin_stamp_ns`` the depth frame's. An exception in the loop
ends the process (exit 70): its recurrent state may be half-updated, and launch / compose start a fresh one.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import tyro
from cobotguard.bus import BusConfig, stream_publisher
from cobotguard.control.observation import Stamped, command_from_state
from cobotguard.interface import messages as M
from cobotguard.interface.commands import command_state_json
from cobotguard.interface.keys import RATE_CONTROL_HZ
from cobotguard.learn.checkpoint import CheckpointError
from cobotguard.learn.device import select_device
from cobotguard.learn.perception import check_deployable, load_model
from cobotguard.node import Latest, Node, triggered_ticks
from cobotguard.perception import grid
from cobotguard.perception.core import (
    PerceptionCore,
    PerceptionCoreConfig,
    PerceptionInputs,
    PerceptionOutput,
)
from cobotguard.perception.frame import decode_depth
from cobotguard.robot.table import INDY7

log = logging.getLogger("cobotguard.perception")
SERVICE = "perception"
EXIT_START_FAILED = 2


@dataclass(frozen=True)
class PerceptionServiceConfig:
    """perception service configuration (``cobotguard perception --help``)."""

    model: Path = Path("models/perception.pt")
    """Model file (``cobotguard.learn.perception.save_model``); relative paths from the working directory."""
    device: str = "cpu"
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto``: the network's and the voxelizer's device."""
    core: PerceptionCoreConfig = field(default_factory=PerceptionCoreConfig)
    """Depth and joint-state staleness, the model's stride and recurrence."""
    rate_hz: float = RATE_CONTROL_HZ
    """Output rate: one tick per joint state, at most this often (and 1 / 1.5 periods without joint state)."""
    torch_threads: int = 1
    """torch intra-op threads: one leaves the other core of a 2-core machine to the rest of the system."""
    loop_deadline_s: float = 0.5
    """The control loop must come round at least this often [s], or the service withdraws ``alive/perception``."""

    def __post_init__(self) -> None:
        if not (1.0 <= self.rate_hz <= 1000.0 and self.torch_threads >= 1 and self.loop_deadline_s > 0):
            raise ValueError("rate_hz in [1, 1000], torch_threads >= 1 and loop_deadline_s > 0")


def build_core(cfg: PerceptionServiceConfig) -> PerceptionCore:
    """Model, warmed voxelizer and a first pass of the network; CheckpointError / ValueError say what is wrong."""
    from cobotguard.perception.voxelize import Voxelizer, VoxelizerConfig, blank_frame

    device = select_device(cfg.device)
    model, info = load_model(cfg.model, device)
    check_deployable(model, cfg.model)
    vox = Voxelizer(VoxelizerConfig(device=str(device) if device.type == "cuda" else "cpu"))
    core = PerceptionCore(model, vox.voxelize, cfg.core, info, device)
    t0 = time.perf_counter()
    vox.warmup(blank_frame((INDY7.camera.height_px, INDY7.camera.width_px)).strided(core.stride).shape)
    t1 = time.perf_counter()
    with torch.inference_mode():
        dims = model.cfg.grid_dims
        z = torch.zeros((1, *dims), device=device)
        model.head(model.encode(z, z), torch.zeros((1, model.proprio[0].in_features), device=device))
    log.info("model %s (%s), stride %d, recurrence %s, on %s; Warp kernels warmed in %.2f s, network in %.2f s",
             cfg.model, ", ".join(f"{k} {info[k]}" for k in ("iterations", "task", "seed") if k in info) or "no info",
             core.stride, core.recurrence, device, t1 - t0, time.perf_counter() - t1)
    return core


def _joint_state(payload: bytes) -> tuple[np.ndarray, int]:
    js = M.decode_stream("joint_state", payload)
    return M.finite_vector(js.q_rad, 6, "JointState.q_rad"), js.header.origin_stamp_ns


def _command_state(payload: bytes) -> tuple[dict, int]:
    return command_state_json(payload), 0


def _stamped(slot: Latest) -> Stamped | None:
    return None if slot.stamp_s is None else Stamped(slot.value, slot.stamp_s)


class PerceptionService:
    def __init__(self, node: Node, cfg: PerceptionServiceConfig, core: PerceptionCore):
        keys, session = node.keys, node.session
        self.cfg, self.core, self.events = cfg, core, node.events
        self.joint_arrived = threading.Event()
        self._lock = threading.Lock()  # shared by the three holders: one snapshot of all per tick
        self.depth = node.latest(keys.depth, decode_depth, "bad_depth", lock=self._lock)
        self.joint = node.latest(keys.joint_state, _joint_state, "bad_joint_state", self.joint_arrived, self._lock)
        self.command = node.latest(keys.command_state, _command_state, "bad_command_state", lock=self._lock)
        self.pubs = {name: stream_publisher(session, getattr(keys, name))
                     for name in ("critic", "latent", "occupancy", "voxels")}
        self.seq = dict.fromkeys(self.pubs, 0)
        self.ticks = self.unknown_ticks = 0

    def tick(self, now_s: float) -> None:
        with self._lock:
            depth, joints, cs = _stamped(self.depth), _stamped(self.joint), self.command.value
        out = self.core.step(PerceptionInputs(now_s, time.time_ns(), depth, joints, command_from_state(cs)))
        for level, kind, message in out.events:
            self.events.publish(level, kind, message)
        self.publish(out)
        self.ticks += 1
        self.unknown_ticks += out.unknown

    def publish(self, out: PerceptionOutput) -> None:
        """The critic first (the ik waits for it), then the latent, occupancy and grid; all but an unknown critic
        carry the frame's stamp as their origin."""
        origin = out.origin_stamp_ns or None  # an unknown critic before any frame derives from no frame
        c = M.Critic(body=out.critic[0], tool=out.critic[1], unknown=out.unknown)
        self._put("critic", M.stamp(c, self.seq["critic"] + 1, origin))
        if out.unknown:
            return
        lat = M.Latent()
        lat.values.extend(out.latent.tolist())
        self._put("latent", M.stamp(lat, self.seq["latent"] + 1, origin))
        self._put("occupancy", grid.encode_grid(grid.occupancy_bytes(out.occupancy), self.seq["occupancy"] + 1,
                                                out.origin_stamp_ns))
        self._put("voxels", grid.encode_grid(out.voxels, self.seq["voxels"] + 1, out.origin_stamp_ns))

    def _put(self, name: str, msg) -> None:
        self.seq[name] += 1
        self.pubs[name].put(msg.SerializeToString())


def run(cfg: PerceptionServiceConfig, bus: BusConfig, stop: threading.Event | None = None) -> int:
    torch.set_num_threads(cfg.torch_threads)
    try:
        core = build_core(cfg)
    except (CheckpointError, ValueError) as exc:  # not alive: the node is not even opened
        log.error("perception cannot start: %s", exc)
        return EXIT_START_FAILED
    with Node(SERVICE, bus, stop=stop) as node:
        svc = PerceptionService(node, cfg, core)
        # torch's thread count again in the thread that runs the model: OpenMP's is per thread (docs/libraries.md)
        node.worker("control", lambda hb: triggered_ticks(hb, svc.joint_arrived, 1.0 / cfg.rate_hz, svc.tick),
                    on_crash="exit", deadline_s=cfg.loop_deadline_s,
                    setup=lambda: torch.set_num_threads(cfg.torch_threads))
        log.info("perception running at %.0f Hz on %s", cfg.rate_hz, bus.keys.prefix)
        return node.run()


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(PerceptionServiceConfig, args=argv, prog="cobotguard perception",
                   description="cobotguard perception service: depth -> voxels, occupancy, latent, safety critic")
    return run(cfg, BusConfig.from_env())
