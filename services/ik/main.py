"""IK service: the nominal controller, policy switching and the safety filter, at 50 Hz.

Thin shell over :class:`cobotguard.control.pipeline.ControlPipeline` (controller -> arbiter -> safety
filter -> hold; keys, rates and config: ``services/ik/README.md``). The observation each tick is built by
the same :class:`~cobotguard.control.observation.ObservationBuilder` that ``cobotguard eval`` uses.
Threads: Zenoh callbacks only enqueue; a command worker validates JSON commands (goal reachability
needs IK solves, which must not stall the control tick); the control loop owns the core. Both are supervised
workers of a :class:`cobotguard.node.Node`: the command worker is restarted if it raises (the command it was
checking is dropped, with a ``worker_crashed`` error event); the control loop ends the process (exit 70) so
that launch / compose start a fresh ik, which re-seeds from the measured joints.
An obstacle baseline reads its perception input here too (``--perception``): the sim's ``sim/obstacles``
(ground truth), or ``sensor/depth`` through the tracked hull / learned-SDF perception in a third supervised worker
(``tracked``, restarted from empty tracks if it raises), never on the control tick.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import tyro
import zenoh
from cobotguard import priority
from cobotguard.bus import BusConfig, Health, stream_publisher
from cobotguard.control import registry
from cobotguard.control.nominal import NominalIk
from cobotguard.control.observation import CommandState, NominalCorrection, ObservationBuilder, Stamped
from cobotguard.control.pipeline import PipelineConfig, make_pipeline
from cobotguard.graph import by_name
from cobotguard.interface import messages as M
from cobotguard.interface.commands import CommandError, parse_event, parse_goal, parse_mode, parse_stop, parse_tool
from cobotguard.interface.inbox import CommandInbox
from cobotguard.node import Heartbeat, Latest, Node, await_newer, triggered_ticks
from cobotguard.perception.frame import decode_depth
from cobotguard.perception.tracked_input import TRACKED_KINDS, TrackedInput, make_tracked_perception

log = logging.getLogger("cobotguard.ik")
SERVICE = "ik"
EXIT_START_FAILED = 2


@dataclass(frozen=True)
class IkServiceConfig:
    """ik service configuration (``cobotguard ik --help``)."""

    controller: str = "nominal"
    """Controller of the pipeline (the registry: ``cobotguard.control.registry``)."""
    perception: str | None = None
    """The controller's perception variant (``registry.perceptions``; None: its default). ``apf`` / ``mppi``:
    ``ground_truth`` (the sim's ``sim/obstacles``, privileged), ``hull`` (tracked convex hulls of ``sensor/depth``,
    computed here), ``apf``: ``sdf`` (learned fields of the same clusters, ``--sdf-model``)."""
    sdf_model: Path = Path("models/sdf.pt")
    """``--perception sdf``: the learned-SDF model file (``cobotguard train sdf``)."""
    pipeline: PipelineConfig = PipelineConfig()
    """Rate, nominal IK, arbiter (critic threshold) and hold settings."""
    command_state_hz: float = 2.0  # republish rate of the accepted command state (and on every change)
    policy_wait_s: float = 0.0
    """While the policy target and the critic stream (a policy runs), a tick may wait up to this long after its
    joint state for the target and critic that perception and the policy compute from that same state, so that the
    command carries this tick's decision, not the last one's (one period less from depth frame to command where
    they take less than the wait). Off by default: on the 2-core machine they take 9 ms p50 / 19 ms p99, so a
    10 ms wait met half the ticks, did not shorten the chain measurably and made the command stream more jittery
    (docs/benchmarks.md); 0.01 where perception and the policy have cores or a GPU of their own."""
    loop_deadline_s: float = 0.5
    """The control loop must come round at least this often [s] (it does every 1.5 periods even without
    joint state), or ik withdraws its liveliness token ``alive/ik`` until it does again."""
    command_deadline_s: float = 5.0
    """The longest one command check (goal reachability: IK solves) may take before ik counts as stalled [s]."""

    def __post_init__(self) -> None:
        registry.spec(self.controller, self.perception)  # unknown name or variant -> ValueError naming the known
        if not (self.loop_deadline_s > 0 and self.command_deadline_s > 0):
            raise ValueError("loop_deadline_s and command_deadline_s must be > 0")
        if not 0.0 <= self.policy_wait_s <= 0.5 / self.pipeline.rate_hz:
            raise ValueError(f"policy_wait_s must be in [0, half a period = {0.5 / self.pipeline.rate_hz:.3f} s]")


def _stamped(slot: Latest) -> Stamped | None:
    """The last valid sample of ``slot`` with its receive time (read under the slot's lock)."""
    return None if slot.stamp_s is None else Stamped(slot.value, slot.stamp_s)


def _joint_state(payload: bytes) -> tuple[tuple[np.ndarray, np.ndarray | None], int]:
    js = M.decode_stream("joint_state", payload)
    q = M.finite_vector(js.q_rad, 6, "JointState.q_rad")
    qd = M.finite_vector(js.qd_rad_s, 6, "JointState.qd_rad_s") if len(js.qd_rad_s) else None
    return (q, qd), js.header.origin_stamp_ns


def _policy_target(payload: bytes) -> tuple[np.ndarray | NominalCorrection, int]:
    """(6,) joint target, or the correction on the nominal law's step that the pipeline composes (decode_stream
    checks that exactly one of them is there, finite, and the correction's step limit)."""
    pt = M.decode_stream("policy_target", payload)
    if len(pt.correction_rad):
        correction = NominalCorrection(np.asarray(pt.correction_rad, dtype=float), pt.step_limit_rad)
        return correction, pt.header.origin_stamp_ns
    return M.finite_vector(pt.q_rad, 6, "PolicyTarget.q_rad"), pt.header.origin_stamp_ns


def _obstacles(payload: bytes) -> tuple[tuple, int]:
    """``sim/obstacles`` -> (``scenario.Obstacle``, ...) now, checked as a scenario's (``obstacles_from_message``)."""
    return M.obstacles_from_message(M.decode_stream("sim_obstacles", payload)), 0


def _critic(payload: bytes) -> tuple[tuple[float, float, bool], int]:
    """(V_body, V_tool, unknown): decode_stream checks the range and that an unknown one reads 1.0, 1.0."""
    c = M.decode_stream("critic", payload)
    return (float(c.body), float(c.tool), bool(c.unknown)), c.header.origin_stamp_ns


def _replaces_world(ev: dict) -> bool:
    """The sim's (or the fake arm's) event that it loaded a scenario or an obstacle set (``services/sim``)."""
    return (ev.get("level") == "info" and ev.get("kind") == "scenario" and ev.get("service") in ("sim", "fake_indy7")
            and ev.get("message", "").startswith("loaded "))


def tracked_input(cfg: IkServiceConfig) -> TrackedInput | None:
    """The tracked hull / learned-SDF input of a baseline that reads one (else None), built before the node: a
    missing or corrupt model file raises (FileNotFoundError, CheckpointError) and the ik never announces itself."""
    kind = next((k for k in TRACKED_KINDS if k in registry.spec(cfg.controller, cfg.perception).needs), None)
    if kind is None:
        return None
    perception, info = make_tracked_perception(kind, cfg.sdf_model)
    log.info("controller %r reads tracked %s from depth frames (%s)", cfg.controller, kind,
             f"model {cfg.sdf_model}, {info.get('iterations', '?')} iterations" if kind == "sdf" else "scipy")
    return TrackedInput(perception, kind)


class IkService:
    def __init__(self, node: Node, cfg: IkServiceConfig, tracked: TrackedInput | None = None):
        session, keys = node.session, node.keys
        self.session, self.keys, self.cfg, self.supervisor = session, keys, cfg, node.supervisor
        self.core = make_pipeline(cfg.controller, cfg.pipeline, perception=cfg.perception)
        self.observe = ObservationBuilder(self.core.controller.needs)
        self.spec = registry.spec(cfg.controller, cfg.perception)
        self.perception_name = cfg.perception or registry.default_perception(self.spec)
        self.tracked = tracked  # the hull / sdf input of a baseline (``tracked_input``), before the subscriptions
        # the command worker's own nominal IK, with its own Pinocchio data (thread safety)
        self.checker = NominalIk(cfg.pipeline.nominal, cfg.pipeline.dt_s)
        self.command = CommandState()
        self.events = node.events
        self.health = Health(keys).attach(session)
        self.last_error: str | None = None
        self._lock = threading.Lock()
        self._status: dict = {}
        self._inbox = CommandInbox(maxlen=256)  # goals coalesce; a burst never loses the latest goal or a stop
        self._accepted: queue.Queue = queue.Queue()
        self._seq = 0
        self._state_dirty = True
        self.ticks = self.missed = 0
        self._last_goal_event = -1e9

        self.pub_cmd = stream_publisher(session, keys.joint_command)
        self.pub_state = session.declare_publisher(keys.command_state)
        # Joint state drives the tick (lowest latency: compute as soon as the state arrives); a timer
        # still ticks without it, so that stale input is detected and the arm held.
        # Streams are decoded and validated in their callbacks (microseconds), so that every bad sample is
        # reported, none is hidden by a newer good one, and a bad one never replaces the last valid value.
        self._joint_arrived = threading.Event()
        self._stream_lock = threading.Lock()  # shared by the three holders: one snapshot of all per tick
        self.joint = node.latest(keys.joint_state, self._joint_state, "bad_joint_state", self._joint_arrived,
                                 self._stream_lock)
        self._learned_arrived = threading.Event()  # a policy target or critic came (policy_wait_s)
        self.policy = node.latest(keys.policy_target, _policy_target, "bad_policy_target", self._learned_arrived,
                                  self._stream_lock)
        self.critic = node.latest(keys.critic, _critic, "bad_critic", self._learned_arrived, self._stream_lock)
        # An obstacle baseline's perception input (docs/baselines.md): ground truth from the sim's stream, or depth
        # frames through the tracked perception in a worker of its own (never on the control tick).
        self.truth = self.depth = None
        if "ground_truth" in self.observe.needs:
            self.truth = node.latest(keys.sim_obstacles, _obstacles, "bad_sim_obstacles", lock=self._stream_lock)
            log.info("controller %r reads ground truth on %s (privileged: only the sim publishes it; without it "
                     "the arm holds)", cfg.controller, keys.sim_obstacles)
        if self.tracked is not None:
            self._depth_arrived, self._world_replaced = threading.Event(), threading.Event()
            self.depth = node.latest(keys.depth, decode_depth, "bad_depth", self._depth_arrived)
            self._frames_seen: float | None = None
            self._last_frame_problem = 0.0
        self.waited = self.waits_timed_out = 0
        for name in ("goal", "mode", "tool", "stop"):
            node.subscribe(getattr(keys, name), self._enqueue(name))
        node.subscribe(keys.events, self._on_event)
        node.queryable(keys.status, self._status_reply)

    # ---------------------------------------------------------------- callbacks (Zenoh threads: tiny)
    def _joint_state(self, payload: bytes):
        value, origin_ns = _joint_state(payload)
        if self.tracked is not None:  # the arm at each depth frame's stamp (the robot's points are removed there)
            self.tracked.add_joints(origin_ns, value[0])
        return value, origin_ns

    def _enqueue(self, name: str):
        def cb(sample: zenoh.Sample) -> None:
            self._inbox.put(name, sample.payload.to_bytes())

        return cb

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = parse_event(sample.payload.to_bytes())
        except CommandError:  # not an event of the interface, or whatever a hostile payload raises
            return
        if isinstance(ev, dict) and ev.get("level") == "error":
            self.last_error = f"{ev.get('service', '?')}: {ev.get('message', '')}"
        elif self.tracked is not None and _replaces_world(ev):
            self._world_replaced.set()  # the tracked worker forgets its tracks before its next frame

    def _status_reply(self, _payload: bytes | None) -> dict:
        with self._lock:
            status = dict(self._status)
        status["services"] = self.health.snapshot()
        status["workers"] = self.supervisor.snapshot()
        status["last_error"] = self.last_error
        return status

    # ---------------------------------------------------------------- command worker
    def command_worker(self, stop: threading.Event) -> None:
        while not stop.is_set():
            item = self._inbox.get(timeout=0.1)
            if item is None:
                continue
            name, payload = item
            try:
                if name == "goal":
                    goal = parse_goal(payload)
                    joints = self.joint.value
                    reason = self.checker.check_goal(goal, None if joints is None else joints[0])
                    if reason:
                        raise CommandError(reason)
                    self._accepted.put(("goal", goal))
                elif name == "mode":
                    self._accepted.put(("mode", parse_mode(payload)))
                elif name == "tool":
                    self._accepted.put(("tool", parse_tool(payload)))
                else:
                    parse_stop(payload)
                    self._accepted.put(("stop", None))
            except CommandError as exc:
                self.events.error("rejected_command", str(exc), key=getattr(self.keys, name))

    # ---------------------------------------------------------------- tracked perception worker
    def tracked_worker(self, hb: Heartbeat) -> None:
        """Each new depth frame through the tracked perception (the newest only: a frame that came while the last
        was processed is skipped, the tracker's filter takes the longer step). Restarted on a crash, from empty
        tracks (a half-updated tracker is not trusted)."""
        assert self.tracked is not None and self.depth is not None
        self.tracked.reset()
        while not hb.is_set():
            if self._world_replaced.is_set():
                self._world_replaced.clear()
                self.tracked.world_replaced()
            if not self._depth_arrived.wait(0.1):
                continue
            self._depth_arrived.clear()
            with self.depth.lock:
                frame, origin_ns, received_s = self.depth.value, self.depth.origin_ns, self.depth.stamp_s
            if frame is None or received_s == self._frames_seen:
                continue
            self._frames_seen = received_s
            age_s = (time.time_ns() - origin_ns) * 1e-9 - (time.monotonic() - received_s)
            problem = self.tracked.process(frame, origin_ns, age_s, received_s, self.command.tool)
            if problem is not None and time.monotonic() - self._last_frame_problem > 5.0:  # at most one per 5 s
                self._last_frame_problem = time.monotonic()
                self.events.publish("warn", "tracked_frame_unused", f"{self.tracked.kind}: {problem}")

    # ---------------------------------------------------------------- control loop
    def _apply_accepted(self) -> None:
        while True:
            try:
                name, value = self._accepted.get_nowait()
            except queue.Empty:
                return
            if name == "goal":
                self.command = replace(self.command, goal=value, stopped=False)
                if time.monotonic() - self._last_goal_event > 1.0:  # streamed goals: at most 1 event/s
                    self.events.info("goal", f"goal accepted: {json.dumps(value.to_json())}")
                    self._last_goal_event = time.monotonic()
            elif name == "mode":
                self.command = replace(self.command, mode=value)
            elif name == "tool":
                self.command = replace(self.command, tool=value)
            else:
                self.command = replace(self.command, stopped=True)
                self.events.info("stop", "controlled stop: holding until the next goal")
            self._state_dirty = True

    def tick(self, now: float) -> None:
        self._apply_accepted()
        with self._stream_lock:  # one consistent snapshot of the three streams for this tick
            joints, origin_ns = _stamped(self.joint), self.joint.origin_ns
            policy, critic = _stamped(self.policy), _stamped(self.critic)
            truth = None if self.truth is None else _stamped(self.truth)
        sources = {"critic": lambda: critic, "ground_truth": lambda: truth}
        if self.tracked is not None:
            sources[self.tracked.kind] = self.tracked.get
        obs = self.observe.build(now, self.command, joints, policy, critic, sources=sources)
        out = self.core.step(obs)
        q_meas = obs.q_rad
        for level, kind, message in out.events:
            self.events.publish(level, kind, message)
        if out.q_cmd_rad is not None:
            msg = M.JointCommand(controller=out.controller)
            msg.q_rad.extend(out.q_cmd_rad.tolist())
            self._seq += 1
            M.stamp(msg, self._seq, origin_stamp_ns=origin_ns or None)
            self.pub_cmd.put(msg.SerializeToString())
        self._update_status(q_meas, out.controller, None if critic is None else critic.value)

    def _command_state(self) -> dict:
        return self.command.to_json()

    def _update_status(self, q_meas, controller: str, critic) -> None:
        status = self._command_state()
        status.update(
            q=None if q_meas is None else q_meas.tolist(),
            q_cmd=None if self.core.q_cmd is None else self.core.q_cmd.tolist(),
            tcp=None if q_meas is None else self.core.tcp(q_meas),
            controller=controller,
            controller_name=self.cfg.controller,
            perception=self.perception_name,
            **({"tracked": dataclasses.asdict(self.tracked.counts)} if self.tracked is not None else {}),
            critic=None if critic is None else {"body": critic[0], "tool": critic[1],
                                                "unknown": bool(critic[2]) if len(critic) > 2 else False},
            ticks=self.ticks,
            missed_ticks=self.missed,
            policy_waits={"met": self.waited, "timed_out": self.waits_timed_out},
            commands_coalesced=self._inbox.coalesced,
            commands_dropped=self._inbox.dropped,
            stamp_ns=time.time_ns(),
        )
        with self._lock:
            self._status = status

    def publish_command_state(self) -> None:
        self.pub_state.put(json.dumps(self._command_state()).encode())
        self._state_dirty = False

    def _await_learned(self, now: float) -> float:
        """``policy_wait_s``: on a tick that its joint state triggered, wait for the policy target and critic
        computed from that state (``node.await_newer``; none while either stream is silent for the arbiter's
        stale age). The time to tick at."""
        wait, t_joint = self.cfg.policy_wait_s, self.joint.stamp_s
        if wait <= 0 or t_joint is None or now - t_joint > self.cfg.pipeline.dt_s:
            return now
        live_s = self.cfg.pipeline.arbiter.policy_stale_ticks * self.cfg.pipeline.dt_s
        if await_newer((self.policy, self.critic), t_joint, t_joint + wait, self._learned_arrived, live_s):
            self.waited += 1
        elif time.monotonic() >= t_joint + wait:
            self.waits_timed_out += 1
        return time.monotonic()

    def run(self, stop: threading.Event) -> None:
        """Tick on each joint state (at most at ``rate_hz``), or after 1.5 periods without one
        (``node.triggered_ticks``): without joint state the core then holds; with it, never faster than 0.9
        periods, so the safety filter's per-tick limits stay per-period limits."""
        dt = self.cfg.pipeline.dt_s
        state_period = 1.0 / self.cfg.command_state_hz
        last = [time.monotonic() - dt, 0.0]  # last tick, next command state

        def step(now: float) -> None:
            if now - last[0] > 1.5 * dt and self.ticks > 0 and self.joint.value is not None:
                self.missed += int((now - last[0]) / dt + 0.5) - 1
            last[0] = now
            now = self._await_learned(now)
            self.tick(now)
            self.ticks += 1
            if self._state_dirty or now >= last[1]:
                self.publish_command_state()
                last[1] = now + state_period

        triggered_ticks(stop, self._joint_arrived, dt, step)


def run(cfg: IkServiceConfig, bus: BusConfig, stop: threading.Event | None = None) -> int:
    # The command worker's IK solves hold the GIL; switch threads often so the 50 Hz tick never waits.
    sys.setswitchinterval(0.0005)
    try:
        tracked = tracked_input(cfg)
    # a missing model file, a corrupt one (learn.checkpoint.CheckpointError, a RuntimeError: imported only with
    # torch, which the ik loads only for --perception sdf), a bad config: not alive, the node is not even opened
    except (OSError, ValueError, RuntimeError) as exc:
        log.error("ik cannot start: %s", exc)
        return EXIT_START_FAILED
    with Node(SERVICE, bus, stop=stop) as node:
        svc = IkService(node, cfg, tracked)
        node.worker("commands", svc.command_worker, on_crash="restart", deadline_s=cfg.command_deadline_s)
        node.worker("control", svc.run, on_crash="exit", deadline_s=cfg.loop_deadline_s)
        if svc.tracked is not None:
            node.worker("tracked", svc.tracked_worker, on_crash="restart", deadline_s=2.0,  # perception's work
                        setup=lambda: priority.thread("ik tracked", by_name("perception").nice))  # at its priority
        log.info("ik running at %.0f Hz on %s", cfg.pipeline.rate_hz, bus.keys.prefix)
        return node.run()


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(IkServiceConfig, args=argv, description="cobotguard IK service")
    return run(cfg, BusConfig.from_env())
