"""Sim service: the thin Zenoh shell over :class:`cobotguard.sim.world.SimWorld` (see README.md).

A :class:`cobotguard.node.Node` with two supervised loops. ``physics`` owns the world: each tick it drains
the inputs (latest joint command, command state, queued scenarios), advances physics in real time and
publishes joint state; an exception there leaves the world in an unknown state, so it ends the process
(exit 70) and launch / compose restart it. ``depth`` renders the camera from a snapshot of the geometry,
so physics never waits for a frame; it is restarted if it raises (a frame is lost, nothing else). One
lock guards the world (loop, camera snapshot, status queryable). The robot-side command guards are
:mod:`cobotguard.robot.guards`, shared with the hardware bridge.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
import tyro
import zenoh
from cobotguard.bus import BusConfig, stream_publisher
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

    def status(self) -> dict:
        with self.lock:
            out = self.world.status()
        return {"service": SERVICE, **out, "rates": dict(self.rates)}


class PhysicsStep:
    """One tick of the ``physics`` loop: drain the inputs, step the world by 1/tick_hz, publish joint state
    when it is due (never in a burst after a stall)."""

    def __init__(self, sim: SimNode, js_pub, inputs: list[tuple[zenoh.Subscriber, object]]):
        self.sim, self.js_pub, self.inputs = sim, js_pub, inputs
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
            self.js_pub.put(self.sim.joint_state(self.seq).SerializeToString())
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
    """Serve until SIGINT / SIGTERM or ``stop``: physics in real time, joint state + depth out, commands in.
    Returns the exit code (``cobotguard.node``)."""
    with Node(SERVICE, bus, stop=stop) as node:
        keys, session = node.keys, node.session
        sim = SimNode(cfg, node.events)
        inputs = [
            (session.declare_subscriber(keys.scenario, zenoh.handlers.FifoChannel(16)), sim.on_scenario),
            (session.declare_subscriber(keys.command_state, zenoh.handlers.RingChannel(1)), sim.on_command_state),
            (session.declare_subscriber(keys.joint_command, zenoh.handlers.RingChannel(1)), sim.on_joint_command),
        ]
        node.queryable(keys.sim_status, lambda _payload: {**sim.status(), "workers": node.supervisor.snapshot()})
        physics = PhysicsStep(sim, stream_publisher(session, keys.joint_state), inputs)
        # 0.25 s behind real time (an overloaded machine): resync rather than race to catch up
        node.loop("physics", physics.dt, physics, on_crash="exit", deadline_s=cfg.loop_deadline_s, max_lag_s=0.25)
        if cfg.camera:
            depth = DepthStep(sim, stream_publisher(session, keys.depth))
            node.loop("depth", 1.0 / cfg.depth_hz, depth, on_crash="restart", deadline_s=2.0 + 3.0 / cfg.depth_hz)
        log.info("sim up: scenario %s, physics %.0f Hz, joint state %.0f Hz, camera %s",
                 cfg.scenario, cfg.physics_hz, cfg.joint_state_hz,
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
    return run(cfg, BusConfig.from_env())
