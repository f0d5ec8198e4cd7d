"""Sim service: the thin Zenoh shell over :class:`cobotguard.sim.world.SimWorld` (see README.md).

A :class:`cobotguard.node.Node` with two supervised loops. ``physics`` owns the world: each tick it drains
the inputs (latest joint command, command state, queued scenarios), advances physics in real time and
publishes joint state and the obstacles (``sim/obstacles``: privileged ground truth, which only a baseline that
declares it reads); an exception there leaves the world in an unknown state, so it ends the process
(exit 70) and launch / compose restart it. ``depth`` renders the camera from a snapshot of the geometry,
so physics never waits for a frame; it is restarted if it raises (a frame is lost, nothing else). One
lock guards the world (loop, camera snapshot, status queryable). The robot-side command guards are
:mod:`cobotguard.robot.guards`, shared with the hardware bridge.

``--serve-indy7`` (the graph's ``fake_indy7`` node, ``cobotguard launch --arm fake``) puts the arm behind a fake
Indy7 controller instead of on the bus: a real IndyDCP3 gRPC server (:class:`cobotguard.hardware.fake_indy7.
FakeIndy7`) whose arm model is this world (:class:`WorldArm`), so the Indy7 bridge publishes the joint state and
streams the commands exactly as with the real robot, while the sim keeps the camera, the obstacles and its status.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
import tyro
import zenoh
from cobotguard import priority
from cobotguard.bus import BusConfig, stream_publisher
from cobotguard.graph import by_name
from cobotguard.interface import messages
from cobotguard.interface.commands import parse_command_state
from cobotguard.interface.keys import RATE_DEPTH_HZ, RATE_JOINT_STATE_HZ
from cobotguard.node import Node, describe
from cobotguard.robot.guards import CommandGuard, GuardConfig
from cobotguard.robot.table import INDY7
from cobotguard.scenario import ScenarioError, load_scenario, parse_scenario_payload
from cobotguard.sim.camera import DepthCamera, DepthNoise
from cobotguard.sim.world import SimWorld

log = logging.getLogger("cobotguard.sim")
SERVICE = "sim"
FAKE_SERVICE = "fake_indy7"  # the same process serving its arm over IndyDCP3 (--serve-indy7)


@dataclass(frozen=True)
class SimConfig:
    """Sim service configuration (``cobotguard sim --help``)."""

    scenario: str | None = None
    """Scenario to load at start: packaged name (e.g. ``crossing_0.2``) or file; none = empty cell, home pose."""
    seed: int = 0
    """Seeds the scenario jitter (``randomize``) and the sensor noise."""
    physics_hz: float = 500.0
    """Physics substep rate (>= 500 Hz)."""
    tick_hz: float = 250.0
    """Loop rate: inputs are read and physics advanced (physics_hz / tick_hz substeps) at this rate."""
    joint_state_hz: float = RATE_JOINT_STATE_HZ
    """Joint state publishing rate."""
    camera: bool = True
    """Simulate and publish the depth camera."""
    depth_hz: float = RATE_DEPTH_HZ
    """Depth frame rate (a frame costs ~8 ms of one core at 424x240, culled; see cobotguard.sim.camera)."""
    camera_cull: bool = True
    """Cast only the rays that may meet a moving geom (the same image; ``--no-camera-cull``: every ray)."""
    camera_width: int = INDY7.camera.width_px
    """Depth image width [px]; intrinsics follow from the D435 field of view."""
    camera_height: int = INDY7.camera.height_px
    """Depth image height [px]."""
    depth_noise: DepthNoise = DepthNoise()
    """Depth sensor model: std = base_m + quad_per_m * z^2 [m] and the dropout probability
    (``--depth-noise.base-m 0 --depth-noise.quad-per-m 0 --depth-noise.dropout 0``: ideal depth)."""
    guards: GuardConfig = GuardConfig()
    """The robot side's own guards on joint commands (jump guard, reset grace; ``cobotguard.robot.guards``)."""
    loop_deadline_s: float = 1.0
    """The physics loop must tick at least this often [s], or the sim withdraws its liveliness token
    (``alive/sim``) until it does again (the depth loop: 2 s + 3 frame periods)."""
    serve_indy7: bool = False
    """Serve the arm as a fake Indy7 controller (IndyDCP3 over gRPC, on ``indy7_host``) instead of on the bus:
    no joint state published, no joint command read; the Indy7 bridge does both. Liveliness token
    ``alive/fake_indy7``. Needs the ``bridge`` extra (``neuromeka``)."""
    indy7_host: str = "127.0.0.1"
    """With ``serve_indy7``: the address the fake controller listens on (IndyDCP3's ports are fixed)."""
    indy7_port_index: int = 0
    """With ``serve_indy7``: IndyDCP3 port set (0: control 20001, RTDE 20004; 1: 30001, 30004)."""

    def __post_init__(self) -> None:
        if self.physics_hz < 500.0:
            raise ValueError(f"physics_hz must be >= 500, got {self.physics_hz}")
        if not 0 < self.tick_hz <= self.physics_hz:
            raise ValueError(f"tick_hz must be in (0, physics_hz], got {self.tick_hz}")
        for name in ("joint_state_hz", "depth_hz"):
            if not 0 < getattr(self, name) <= self.tick_hz:
                raise ValueError(f"{name} must be in (0, tick_hz], got {getattr(self, name)}")
        if self.camera_width < 16 or self.camera_height < 16:
            raise ValueError(f"camera size {self.camera_width}x{self.camera_height} is too small")
        if not self.loop_deadline_s > 0:
            raise ValueError(f"loop_deadline_s must be > 0, got {self.loop_deadline_s}")
        if self.indy7_port_index not in (0, 1):
            raise ValueError(f"indy7_port_index must be 0 or 1, got {self.indy7_port_index}")

    @property
    def service(self) -> str:
        return FAKE_SERVICE if self.serve_indy7 else SERVICE


class SimNode:
    """The world plus the input handling of the shell, testable without Zenoh: ``on_*`` take raw
    payloads, apply valid input under the lock and report bad input through ``events`` (whose
    ``bus.EventBudget`` bounds a flood of them)."""

    def __init__(self, cfg: SimConfig, events):
        self.cfg, self.events = cfg, events
        self.lock = threading.Lock()
        scenario = load_scenario(cfg.scenario).randomized(cfg.seed) if cfg.scenario else None
        self.world = SimWorld(scenario, seed=cfg.seed, physics_hz=cfg.physics_hz)
        self.guard = CommandGuard(cfg.guards, time.monotonic())  # reset at start and on every scenario load
        self.rates = {"joint_state_hz": 0.0, "depth_hz": 0.0, "depth_frame_ms": 0.0}
        self.on_reset = None  # called after a scenario load put the arm at its start (the fake controller's reset)

    def on_joint_command(self, payload: bytes) -> None:
        try:
            msg = messages.decode_stream("joint_command", payload)
            q = np.asarray(msg.q_rad, dtype=np.float64)
        except messages.DecodeError as exc:
            self.events.error("joint_command", f"rejected joint command, keeping the last target: {exc}")
            return
        with self.lock:
            verdict = self.guard.check(q, self.world.q_cmd, time.monotonic())
            if verdict.accept:
                self.world.apply_command(q, msg.gripper_m)
        if not verdict.accept:
            if verdict.quiet:
                log.info("%s (just after an episode reset)", verdict.reason)
            else:
                self.events.error(verdict.kind, verdict.reason)

    def on_command_state(self, payload: bytes) -> None:
        try:
            mode, tool = parse_command_state(payload)
        except Exception as exc:  # hostile JSON raises more than ValueError (RecursionError...): never escape
            self.events.error("command_state", f"ignored command state: {describe(exc)}")
            return
        with self.lock:
            if mode is not None:
                self.world.set_mode(mode)
            if tool is not None:
                self.world.set_tool(tool)

    def on_scenario(self, payload: bytes) -> None:
        try:
            obstacles, scenario = parse_scenario_payload(payload, self.cfg.seed)
        except Exception as exc:  # ScenarioError, malformed JSON, or what deep nesting raises (RecursionError)
            self.events.error("scenario", f"rejected scenario: {describe(exc)}")
            return
        with self.lock:
            if scenario is not None:
                self.world.load(scenario)
                self.guard.reset(time.monotonic())
            else:
                self.world.set_obstacles(obstacles)
        if scenario is not None and self.on_reset is not None:
            self.on_reset()
        what = f"scenario {scenario.name!r}" if scenario else f"{len(obstacles)} obstacle(s)"
        self.events.info("scenario", f"loaded {what}")

    def joint_state(self, seq: int):
        w = self.world
        msg = messages.JointState()
        with self.lock:
            msg.q_rad[:] = w.q.tolist()
            msg.qd_rad_s[:] = w.qd.tolist()
            msg.q_cmd_rad[:] = w.q_cmd.tolist()
            msg.gripper_m = w.gripper_m
            msg.sim_time_s = w.time_s
        return messages.stamp(msg, seq)

    def obstacles(self, seq: int):
        """The ``sim/obstacles`` message: the obstacles now (privileged ground truth, for a baseline on it)."""
        with self.lock:
            obstacles, t = self.world.current_obstacles(), self.world.time_s
        return messages.stamp(messages.obstacles_message(obstacles, t), seq)

    def status(self) -> dict:
        with self.lock:
            out = self.world.status()
        return {"service": self.cfg.service, **out, "rates": dict(self.rates)}


class WorldArm:
    """The world's arm as the fake Indy7 controller's arm model (``cobotguard.hardware.fake_indy7.ArmModel``):
    a teleop target goes through the sim's own guards to the position servos, as a bus command does. The
    controller's own interpolation (``vel_ratio``) is not modelled: the ik's commands are speed-limited already."""

    def __init__(self, sim: SimNode):
        self.sim = sim

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        with self.sim.lock:
            return self.sim.world.q.copy(), self.sim.world.qd.copy()

    def track(self, target_rad: np.ndarray, vel_ratio: float) -> str | None:
        with self.sim.lock:
            verdict = self.sim.guard.check(target_rad, self.sim.world.q_cmd, time.monotonic())
            if verdict.accept:
                self.sim.world.apply_command(target_rad)
        if not verdict.accept:
            log.warning("fake Indy7 refused a teleop target: %s", verdict.reason)
            return verdict.reason
        return None

    def hold(self) -> None:
        with self.sim.lock:  # the last target again: no velocity feed-forward, the servos stop the arm there
            self.sim.world.apply_command(self.sim.world.q_cmd)


class PhysicsStep:
    """One tick of the ``physics`` loop: drain the inputs, step the world by 1/tick_hz, publish joint state
    (``js_pub``, None behind the fake controller) and the obstacles (``obs_pub``) when they are due (never in a
    burst after a stall)."""

    def __init__(self, sim: SimNode, js_pub, inputs: list[tuple[zenoh.Subscriber, object]], obs_pub=None):
        self.sim, self.js_pub, self.obs_pub, self.inputs = sim, js_pub, obs_pub, inputs
        self.dt, self.js_period = 1.0 / sim.cfg.tick_hz, 1.0 / sim.cfg.joint_state_hz
        self.next_js = self.t_rate = time.monotonic()
        self.seq = self.n_rate = 0

    def __call__(self, now: float) -> None:
        for sub, handle in self.inputs:
            while (sample := sub.try_recv()) is not None:
                handle(sample.payload.to_bytes())
        with self.sim.lock:
            self.sim.world.step(self.dt)
        now = time.monotonic()
        if now >= self.next_js:
            if self.js_pub is not None:
                self.js_pub.put(self.sim.joint_state(self.seq).SerializeToString())
            if self.obs_pub is not None:
                self.obs_pub.put(self.sim.obstacles(self.seq).SerializeToString())
            self.seq, self.n_rate = self.seq + 1, self.n_rate + 1
            self.next_js = max(self.next_js + self.js_period, now - self.js_period)
        if now - self.t_rate >= 2.0:
            self.sim.rates["joint_state_hz"], self.t_rate, self.n_rate = self.n_rate / (now - self.t_rate), now, 0


class DepthStep:
    """One frame of the ``depth`` loop: snapshot the geometry under the lock, render outside it, publish."""

    def __init__(self, sim: SimNode, pub):
        cfg = sim.cfg
        self.sim, self.pub = sim, pub
        self.cam = DepthCamera.with_resolution(cfg.camera_width, cfg.camera_height, noise=cfg.depth_noise,
                                               cull=cfg.camera_cull)
        self.rng = np.random.default_rng([cfg.seed, 1])
        self.seq = self.n_rate = 0
        self.t_rate = time.monotonic()

    def __call__(self, now: float) -> None:
        with self.sim.lock:
            model, data = self.sim.world.snapshot()
        stamp_ns, t0 = time.time_ns(), time.perf_counter()
        depth = self.cam.render_data(model, data, self.rng)
        self.pub.put(self.cam.to_message(depth, self.seq, stamp_ns).SerializeToString())
        self.seq, self.n_rate = self.seq + 1, self.n_rate + 1
        self.sim.rates["depth_frame_ms"] = 1e3 * (time.perf_counter() - t0)
        if now - self.t_rate >= 2.0:
            self.sim.rates["depth_hz"], self.t_rate, self.n_rate = self.n_rate / (now - self.t_rate), now, 0


def run(cfg: SimConfig, bus: BusConfig, stop: threading.Event | None = None) -> int:
    """Serve until SIGINT / SIGTERM or ``stop``: physics in real time, joint state + depth out, commands in
    (with ``serve_indy7``: the arm over IndyDCP3 instead). Returns the exit code (``cobotguard.node``)."""
    with contextlib.ExitStack() as on_exit, Node(cfg.service, bus, stop=stop) as node:
        keys, session = node.keys, node.session
        sim = SimNode(cfg, node.events)
        inputs = [
            (session.declare_subscriber(keys.scenario, zenoh.handlers.FifoChannel(16)), sim.on_scenario),
            (session.declare_subscriber(keys.command_state, zenoh.handlers.RingChannel(1)), sim.on_command_state),
        ]
        if cfg.serve_indy7:
            from cobotguard.hardware.fake_indy7 import FakeIndy7

            controller = on_exit.enter_context(FakeIndy7(cfg.indy7_host, cfg.indy7_port_index, arm=WorldArm(sim)))
            # a scenario puts the arm at its start, which no real arm does: the controller reboots around it, so
            # the bridge stops teleop (robot_not_ready) and waits for the next goal, as after a real reset
            sim.on_reset = controller.reboot
            js_pub = None
        else:
            inputs.append((session.declare_subscriber(keys.joint_command, zenoh.handlers.RingChannel(1)),
                           sim.on_joint_command))
            js_pub = stream_publisher(session, keys.joint_state)
        node.queryable(keys.sim_status, lambda _payload: {**sim.status(), "workers": node.supervisor.snapshot()})
        physics = PhysicsStep(sim, js_pub, inputs, stream_publisher(session, keys.sim_obstacles))
        # 0.25 s behind real time (an overloaded machine): resync rather than race to catch up
        node.loop("physics", physics.dt, physics, on_crash="exit", deadline_s=cfg.loop_deadline_s, max_lag_s=0.25)
        if cfg.camera:
            depth = DepthStep(sim, stream_publisher(session, keys.depth))
            # the renderer stands in for a camera: the camera's priority, not the physics' (cobotguard.priority)
            node.loop("depth", 1.0 / cfg.depth_hz, depth, on_crash="restart", deadline_s=2.0 + 3.0 / cfg.depth_hz,
                      setup=lambda: priority.thread("sim depth", by_name("realsense_bridge").nice))
        log.info("sim up: scenario %s, physics %.0f Hz, arm %s, camera %s", cfg.scenario, cfg.physics_hz,
                 f"served over IndyDCP3 on {cfg.indy7_host} (port set {cfg.indy7_port_index})" if cfg.serve_indy7
                 else f"on the bus, joint state {cfg.joint_state_hz:.0f} Hz",
                 f"{cfg.camera_width}x{cfg.camera_height} @ {cfg.depth_hz:.0f} Hz" if cfg.camera else "off")
        return node.run()


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(SimConfig, args=argv, prog="cobotguard sim", description="MuJoCo Indy7 simulation service")
    if cfg.scenario:
        try:
            load_scenario(cfg.scenario)
        except ScenarioError as exc:
            log.error("%s", exc)
            return 2
    if cfg.serve_indy7:
        try:
            from cobotguard.hardware.dcp import import_client

            import_client()
        except ImportError as exc:
            log.error("--serve-indy7: %s", exc)
            return 2
    return run(cfg, BusConfig.from_env())


def fake_indy7_main(argv: list[str] | None = None) -> int:
    """``cobotguard fake_indy7``: this sim with its arm behind a fake Indy7 controller (``--serve-indy7``)."""
    import sys

    args = sys.argv[1:] if argv is None else list(argv)
    return main(["--serve-indy7", *args])
