"""Policy service: the Zenoh shell over :class:`cobotguard.policy.core.PolicyCore` (see README.md).

Start-up, before the node exists (so a bad model file never announces ``alive/policy``): load the model file
(``--model``, a missing or corrupt one is exit 2 with its reason), build the Pinocchio kinematics (the ik's FK), run
the actor once. Then a :class:`cobotguard.node.Node`: the latent, joint state and the command state are decoded and
checked in their callbacks (``bad_latent``, also for a latent whose length is not the model's, ``bad_joint_state``,
``bad_command_state`` error events; the joint states kept as the history the core reads; with
``--core.previous-action commanded`` also the ik's ``control/joint_command``, ``bad_joint_command``, kept as its
residual against the joint state it was computed from, ``policy.core.command_residual``); one ``control`` loop
steps on each new latent (perception's 50 Hz) and publishes ``policy/target``, its header's origin the latent's (the
depth frame's). An exception in the loop ends the process (exit 70): launch / compose start a fresh one.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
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
from cobotguard.learn.checkpoint import CheckpointError, file_sha256
from cobotguard.learn.device import select_device
from cobotguard.learn.policy import JOINT_HISTORY, load_policy
from cobotguard.node import Latest, Node, triggered_ticks
from cobotguard.perception import grid
from cobotguard.policy.core import PolicyCore, PolicyCoreConfig, PolicyInputs, PolicyOutput, command_residual
from cobotguard.robot.table import INDY7

log = logging.getLogger("cobotguard.policy")
SERVICE = "policy"
EXIT_START_FAILED = 2


@dataclass(frozen=True)
class PolicyServiceConfig:
    """policy service configuration (``cobotguard policy --help``)."""

    model: Path = Path("models/policy.pt")
    """Model file (``cobotguard.learn.policy.save_policy``); relative paths from the working directory."""
    device: str = "cpu"
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto``: the actor's device (an MLP at batch 1: the CPU is enough)."""
    perception_model: Path = Path("models/perception.pt")
    """The perception model whose latent the policy reads: a warning at start-up when the policy file names another
    one (its ``train.perception_sha256``)."""
    core: PolicyCoreConfig = field(default_factory=PolicyCoreConfig)
    """Staleness of the latent and joint state, joint-history restarts."""
    rate_hz: float = RATE_CONTROL_HZ
    """Control rate: one step per new latent, at most this often (and a check every 1.5 periods without one)."""
    torch_threads: int = 1
    """torch intra-op threads: one leaves the other core of a 2-core machine to the rest of the system."""
    loop_deadline_s: float = 0.5
    """The control loop must come round at least this often [s], or the service withdraws ``alive/policy``."""

    def __post_init__(self) -> None:
        if not (1.0 <= self.rate_hz <= 1000.0 and self.torch_threads >= 1 and self.loop_deadline_s > 0):
            raise ValueError("rate_hz in [1, 1000], torch_threads >= 1 and loop_deadline_s > 0")


def _check_perception(cfg: PolicyServiceConfig, info: dict) -> None:
    """Warn when the policy was trained on another perception model's latent than the one next to it."""
    want = info.get("perception_sha256")
    if not want or not cfg.perception_model.is_file():
        return
    have = file_sha256(cfg.perception_model)
    if have != want:
        log.warning("policy %s was trained on the latent of perception model sha256 %s..., but %s is %s...: its "
                    "latent may mean something else", cfg.model, want[:12], cfg.perception_model, have[:12])


def build_core(cfg: PolicyServiceConfig) -> PolicyCore:
    """Model, kinematics and a first pass of the actor; CheckpointError / ValueError say what is wrong."""
    from cobotguard.control.kinematics import ArmKinematics
    from cobotguard.learn.policy import DOF

    device = select_device(cfg.device)
    actor, info = load_policy(cfg.model, device)
    core = PolicyCore(actor, ArmKinematics().fk, 1.0 / cfg.rate_hz, cfg.core.for_model(info), device,
                      on_nominal=bool(info.get("nominal_prior")))
    t0 = time.perf_counter()
    with torch.inference_mode():
        actor(torch.zeros((1, actor.cfg.obs_dim), device=device))
        actor.residual(torch.zeros((1, DOF), device=device))
    _check_perception(cfg, info)
    log.info("model %s (%s), latent %d, action scale %.3f rad x clip %.1f%s, previous action %s, on %s; actor "
             "warmed in %.3f s", cfg.model,
             ", ".join(f"{k} {info[k]}" for k in ("iterations", "env_steps", "seed") if k in info) or "no info",
             actor.cfg.latent_dim, actor.cfg.action_scale_rad, actor.cfg.action_clip,
             ", a correction on the nominal law's step" if core.on_nominal else "", core.cfg.previous_action, device,
             time.perf_counter() - t0)
    return core


def latent_decoder(latent_dim: int):
    """The latent decoder for a model of ``latent_dim``: the one decode path, then the model's length."""

    def decode(payload: bytes) -> tuple[np.ndarray, int]:
        msg = M.decode_stream("latent", payload)
        values = M.latent_values(msg)
        if values.size != latent_dim:
            raise M.DecodeError(f"Latent: {values.size} values, the policy model takes {latent_dim}")
        return values, msg.header.origin_stamp_ns

    return decode


def _occupancy(payload: bytes) -> tuple[np.ndarray, int]:
    """A ``perception/occupancy`` grid -> its bytes (X, Y, Z) and origin: the workspace grid only (dims checked by
    the one decode path; its origin and voxel size here, since an occupancy policy's features place its cells)."""
    msg = M.decode_stream("occupancy", payload)
    ws = INDY7.workspace
    if not (np.allclose(msg.origin_m, ws.lower_m, atol=1e-6) and abs(msg.voxel_m - ws.voxel_m) < 1e-9):
        raise M.DecodeError(f"VoxelGrid: origin {list(msg.origin_m)} m, voxel {msg.voxel_m} m; the workspace grid "
                            f"is at {list(ws.lower_m)} m, {ws.voxel_m} m")
    return grid.decode_grid(msg, states=False), msg.header.origin_stamp_ns


def _joint_state(payload: bytes) -> tuple[np.ndarray, int]:
    js = M.decode_stream("joint_state", payload)
    return M.finite_vector(js.q_rad, 6, "JointState.q_rad"), js.header.origin_stamp_ns


def _joint_command(payload: bytes) -> tuple[np.ndarray, int]:
    jc = M.decode_stream("joint_command", payload)
    return M.finite_vector(jc.q_rad, 6, "JointCommand.q_rad"), jc.header.origin_stamp_ns


def _command_state(payload: bytes) -> tuple[dict, int]:
    return command_state_json(payload), 0


class PolicyService:
    def __init__(self, node: Node, cfg: PolicyServiceConfig, core: PolicyCore):
        keys = node.keys
        self.cfg, self.core, self.events = cfg, core, node.events
        self.latent_arrived = threading.Event()  # the driver's arrival: the latent's, or an occupancy policy's grid
        self._lock = threading.Lock()  # shared by the holders: one snapshot of all per step
        self.occupancy = None
        if core.features is None:
            self.latent = node.latest(keys.latent, latent_decoder(core.latent_dim), "bad_latent",
                                      self.latent_arrived, self._lock)
        else:  # its input is the decoded occupancy (PolicyConfig.occupancy_input), not the latent
            self.latent = Latest(latent_decoder(core.latent_dim), "bad_latent", node.events.error, lock=self._lock)
            self.occupancy = node.latest(keys.occupancy, _occupancy, "bad_occupancy", self.latent_arrived,
                                         self._lock)
        self.command = node.latest(keys.command_state, _command_state, "bad_command_state", lock=self._lock)
        # every valid joint state (not just the latest): the core's history is the last JOINT_HISTORY received
        self.joint = Latest(_joint_state, "bad_joint_state", node.events.error, lock=self._lock)
        self.joints: deque[Stamped] = deque(maxlen=JOINT_HISTORY)  # newest first
        node.subscribe(keys.joint_state, self._on_joint_state)
        # the ik's last joint command, as its residual against the joints it was computed from: the joint state
        # whose origin stamp the command's header carries (the newest one here if none of the recent ones has it);
        # only the previous action "commanded" uses it
        self.joint_command = Latest(_joint_command, "bad_joint_command", node.events.error, lock=self._lock)
        self.commanded: Stamped | None = None
        self._by_origin: deque[tuple[int, np.ndarray]] = deque(maxlen=8)  # (origin_ns, q) of recent joint states
        if core.cfg.previous_action == "commanded":
            node.subscribe(keys.joint_command, self._on_joint_command)
        self.pub = stream_publisher(node.session, keys.policy_target)
        self.seq = self.ticks = self.published = 0

    def _on_joint_state(self, sample) -> None:
        if self.joint.offer(sample.payload.to_bytes()):
            with self._lock:
                self.joints.appendleft(Stamped(self.joint.value, self.joint.stamp_s))
                self._by_origin.append((self.joint.origin_ns, self.joint.value))

    def _on_joint_command(self, sample) -> None:
        if self.joint_command.offer(sample.payload.to_bytes()):
            with self._lock:
                if self.joints:
                    r = command_residual(self.joint_command.value, self.joint_command.origin_ns, self._by_origin,
                                         self.joints[0].value)
                    self.commanded = Stamped(r, self.joint_command.stamp_s)

    def tick(self, now_s: float) -> None:
        with self._lock:
            latent = None if self.latent.stamp_s is None else Stamped(self.latent.value, self.latent.stamp_s)
            occ = self.occupancy
            inp = PolicyInputs(now_s, latent, self.latent.origin_ns, tuple(self.joints),
                               None if self.command.value is None else command_from_state(self.command.value),
                               self.commanded,
                               None if occ is None or occ.stamp_s is None else Stamped(occ.value, occ.stamp_s),
                               0 if occ is None else occ.origin_ns)
        out = self.core.step(inp)
        for level, kind, message in out.events:
            self.events.publish(level, kind, message)
        self.publish(out)
        self.ticks += 1

    def publish(self, out: PolicyOutput) -> None:
        msg = M.PolicyTarget()
        if out.correction_rad is not None:  # a correction on the nominal law's step: the ik composes it
            msg.correction_rad.extend(out.correction_rad.tolist())
            msg.step_limit_rad = out.step_limit_rad
        elif out.q_rad is not None:
            msg.q_rad.extend(out.q_rad.tolist())
            msg.residual_rad.extend(out.residual_rad.tolist())
        else:
            return
        self.seq += 1
        self.pub.put(M.stamp(msg, self.seq, out.origin_stamp_ns or None).SerializeToString())
        self.published += 1


def run(cfg: PolicyServiceConfig, bus: BusConfig, stop: threading.Event | None = None) -> int:
    torch.set_num_threads(cfg.torch_threads)
    try:
        core = build_core(cfg)
    except (CheckpointError, ValueError) as exc:  # not alive: the node is not even opened
        log.error("policy cannot start: %s", exc)
        return EXIT_START_FAILED
    with Node(SERVICE, bus, stop=stop) as node:
        svc = PolicyService(node, cfg, core)
        # torch's thread count again in the thread that runs the model: OpenMP's is per thread (docs/libraries.md)
        node.worker("control", lambda hb: triggered_ticks(hb, svc.latent_arrived, 1.0 / cfg.rate_hz, svc.tick),
                    on_crash="exit", deadline_s=cfg.loop_deadline_s,
                    setup=lambda: torch.set_num_threads(cfg.torch_threads))
        log.info("policy running at %.0f Hz (one step per new latent) on %s", cfg.rate_hz, bus.keys.prefix)
        return node.run()


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(PolicyServiceConfig, args=argv, prog="cobotguard policy",
                   description="cobotguard policy service: latent + joints + command -> policy joint target")
    return run(cfg, BusConfig.from_env())
