"""Sim service: the thin Zenoh shell over :class:`cobotguard.sim.world.SimWorld` (see README.md).

One loop thread owns the world: it drains the inputs (latest joint command, command state, queued
scenarios), advances physics in real time and publishes joint state. The depth camera renders in its
own thread from a snapshot of the geometry, so physics never waits for a frame. One lock guards the
world (loop, camera snapshot, status queryable).
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from dataclasses import dataclass

import numpy as np
import tyro
import zenoh
from cobotguard.bus import BusConfig, Events, declare_alive, open_session, reply_json, stream_publisher
from cobotguard.interface import messages
from cobotguard.interface.commands import CommandError, parse_mode, parse_tool
from cobotguard.interface.keys import RATE_DEPTH_HZ, RATE_JOINT_STATE_HZ
from cobotguard.robot.table import INDY7
from cobotguard.scenario import ScenarioError, load_scenario, parse_obstacles, parse_scenario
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
    """Depth frame rate (a frame costs ~20-25 ms of one core at 424x240, see cobotguard.sim.camera)."""
    camera_width: int = INDY7.camera.width_px
    """Depth image width [px]; intrinsics follow from the D435 field of view."""
    camera_height: int = INDY7.camera.height_px
    """Depth image height [px]."""
    depth_noise: DepthNoise = DepthNoise()
    """Depth sensor model: std = base_m + quad_per_m * z^2 [m] and the dropout probability
    (``--depth-noise.base-m 0 --depth-noise.quad-per-m 0 --depth-noise.dropout 0``: ideal depth)."""
    max_command_jump_rad: float = 0.2
    """A joint command further than this from the current target is rejected (the robot side's own guard:
    ik's steps are <= 0.042 rad, and it re-seeds from the measured joints beyond 0.15 rad)."""
    reset_grace_s: float = 1.0
    """After the sim starts or a scenario load resets the robot, commands that jump (a controller still
    streaming the old pose until it re-seeds from the new joint state) are refused without an error event
    for this long."""
    error_event_interval_s: float = 1.0
    """Repeated errors of one kind (e.g. a stream of NaN commands) are published at most this often."""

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


class SimNode:
    """The world plus the input handling of the shell, testable without Zenoh: ``on_*`` take raw
    payloads, apply valid input under the lock and report bad input through ``events``."""

    def __init__(self, cfg: SimConfig, events):
        self.cfg, self.events = cfg, events
        self.lock = threading.Lock()
        scenario = load_scenario(cfg.scenario).randomized(cfg.seed) if cfg.scenario else None
        self.world = SimWorld(scenario, seed=cfg.seed, physics_hz=cfg.physics_hz)
        self._last_error_t: dict[str, float] = {}
        self._reset_t = time.monotonic()  # last episode reset (start, scenario load): see reset_grace_s
        self._suppressed: dict[str, int] = {}
        self.rates = {"joint_state_hz": 0.0, "depth_hz": 0.0, "depth_frame_ms": 0.0}

    def error(self, kind: str, message: str) -> None:
        now = time.monotonic()
        if now - self._last_error_t.get(kind, -1e9) < self.cfg.error_event_interval_s:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return
        self._last_error_t[kind] = now
        self.events.error(kind, message, suppressed=self._suppressed.pop(kind, 0))

    def on_joint_command(self, payload: bytes) -> None:
        try:
            msg = messages.decode(messages.JointCommand, payload)
            q = messages.finite_vector(msg.q_rad, INDY7.dof, "joint_command.q_rad")
            if not np.isfinite(msg.gripper_m):
                raise messages.DecodeError(f"joint_command.gripper_m: non-finite value {msg.gripper_m}")
        except messages.DecodeError as exc:
            self.error("joint_command", f"rejected joint command, keeping the last target: {exc}")
            return
        with self.lock:
            jump = float(np.abs(q - self.world.q_cmd).max())
            if jump > self.cfg.max_command_jump_rad:
                reason = (f"rejected joint command, keeping the last target: it jumps {jump:.3f} rad from the "
                          f"current target (limit {self.cfg.max_command_jump_rad} rad)")
            else:
                reason = None
                self.world.apply_command(q, msg.gripper_m)
        if reason:
            if time.monotonic() - self._reset_t < self.cfg.reset_grace_s:
                # Just after a start or an episode reset the controller still streams targets of the old pose
                # until it re-seeds from the new joint state: expected, refused quietly.
                log.info("%s (just after an episode reset)", reason)
            else:
                self.error("joint_command_jump", reason)

    def on_command_state(self, payload: bytes) -> None:
        try:
            obj = json.loads(payload)
            if not isinstance(obj, dict):
                raise CommandError("command_state: expected a JSON object")
            mode = parse_mode(json.dumps({"mode": obj["mode"]})) if obj.get("mode") is not None else None
            tool = parse_tool(json.dumps(obj["tool"])) if obj.get("tool") is not None else None
        except (ValueError, CommandError, TypeError) as exc:
            self.error("command_state", f"ignored command state: {exc}")
            return
        with self.lock:
            if mode is not None:
                self.world.set_mode(mode)
            if tool is not None:
                self.world.set_tool(tool)

    def on_scenario(self, payload: bytes) -> None:
        try:
            obj = json.loads(payload)
            if isinstance(obj, dict) and set(obj) == {"obstacles"}:
                obstacles, scenario = parse_obstacles(obj["obstacles"]), None
            else:
                obstacles, scenario = None, parse_scenario(obj).randomized(self.cfg.seed)
        except (ValueError, ScenarioError) as exc:  # json.JSONDecodeError is a ValueError
            self.error("scenario", f"rejected scenario: {exc}")
            return
        with self.lock:
            if scenario is not None:
                self.world.load(scenario)
                self._reset_t = time.monotonic()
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


def _depth_loop(node: SimNode, pub, stop: threading.Event) -> None:
    cfg = node.cfg
    cam = DepthCamera.with_resolution(cfg.camera_width, cfg.camera_height, noise=cfg.depth_noise)
    rng = np.random.default_rng([cfg.seed, 1])
    period, seq, next_t = 1.0 / cfg.depth_hz, 0, time.monotonic()
    t_rate, n_rate = time.monotonic(), 0
    while not stop.is_set():
        with node.lock:
            model, data = node.world.snapshot()
        stamp_ns, t0 = time.time_ns(), time.perf_counter()
        depth = cam.render_data(model, data, rng)
        pub.put(cam.to_message(depth, seq, stamp_ns).SerializeToString())
        seq, n_rate = seq + 1, n_rate + 1
        node.rates["depth_frame_ms"] = 1e3 * (time.perf_counter() - t0)
        now = time.monotonic()
        if now - t_rate >= 2.0:
            node.rates["depth_hz"], t_rate, n_rate = n_rate / (now - t_rate), now, 0
        next_t = max(next_t + period, now)  # never burst to catch up: a late frame is just late
        stop.wait(next_t - now)


def run(cfg: SimConfig, bus: BusConfig, stop: threading.Event) -> None:
    """Serve until ``stop`` is set: physics in real time, joint state + depth out, commands in."""
    session = open_session(bus)
    keys = bus.keys
    events = Events(session, keys, SERVICE)
    node = SimNode(cfg, events)
    js_pub = stream_publisher(session, keys.joint_state)
    cmd_sub = session.declare_subscriber(keys.joint_command, zenoh.handlers.RingChannel(1))
    state_sub = session.declare_subscriber(keys.command_state, zenoh.handlers.RingChannel(1))
    scen_sub = session.declare_subscriber(keys.scenario, zenoh.handlers.FifoChannel(16))
    queryable = session.declare_queryable(keys.sim_status, lambda q: reply_json(q, node.status()))
    camera = None
    if cfg.camera:
        camera = threading.Thread(target=_depth_loop, args=(node, stream_publisher(session, keys.depth), stop),
                                  name="sim-depth", daemon=True)
        camera.start()
    token = declare_alive(session, keys, SERVICE)
    log.info("sim up: scenario %s, physics %.0f Hz, joint state %.0f Hz, camera %s",
             cfg.scenario, cfg.physics_hz, cfg.joint_state_hz,
             f"{cfg.camera_width}x{cfg.camera_height} @ {cfg.depth_hz:.0f} Hz" if cfg.camera else "off")
    try:
        _loop(node, js_pub, cmd_sub, state_sub, scen_sub, stop)
    finally:
        stop.set()
        token.undeclare()
        if camera is not None:
            camera.join(timeout=2.0)
        queryable.undeclare()
        session.close()


def _loop(node: SimNode, js_pub, cmd_sub, state_sub, scen_sub, stop: threading.Event) -> None:
    cfg = node.cfg
    dt, js_period = 1.0 / cfg.tick_hz, 1.0 / cfg.joint_state_hz
    next_t = next_js = t_rate = time.monotonic()
    seq = n_rate = 0
    while not stop.is_set():
        for sub, handle in ((scen_sub, node.on_scenario), (state_sub, node.on_command_state),
                            (cmd_sub, node.on_joint_command)):
            while (sample := sub.try_recv()) is not None:
                handle(sample.payload.to_bytes())
        with node.lock:
            node.world.step(dt)
        now = time.monotonic()
        if now >= next_js:
            js_pub.put(node.joint_state(seq).SerializeToString())
            seq, n_rate = seq + 1, n_rate + 1
            next_js = max(next_js + js_period, now - js_period)
        if now - t_rate >= 2.0:
            node.rates["joint_state_hz"], t_rate, n_rate = n_rate / (now - t_rate), now, 0
        next_t += dt
        if next_t < now - 0.25:  # far behind (machine overloaded): resync instead of racing to catch up
            log.warning("sim loop %.0f ms behind real time; resyncing", 1e3 * (now - next_t))
            next_t = now
        stop.wait(max(0.0, next_t - time.monotonic()))


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(SimConfig, args=argv, prog="cobotguard sim", description="MuJoCo Indy7 simulation service")
    if cfg.scenario:
        try:
            load_scenario(cfg.scenario)
        except ScenarioError as exc:
            log.error("%s", exc)
            return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    run(cfg, BusConfig.from_env(), stop)
    return 0
