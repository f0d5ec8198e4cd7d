"""The Indy7 bridge's core: IndyDCP3 joint state in, streamed teleop joint targets out, and the faults that stop it.

:class:`Indy7Bridge` is synchronous and owns no thread, clock or socket: the shell (``services/indy7_bridge``)
calls :meth:`Indy7Bridge.tick` once per period with the time, the newest joint command and whether a new goal
arrived, and publishes what it returns (joint state, events as data). Between ticks the shell may hand it a command that
just arrived (:meth:`Indy7Bridge.forward`, ``BridgeConfig.forward_on_arrival``): it is judged and sent at once,
rather than up to a period later at the next tick. The robot is behind :class:`RobotLink` (``dcp.DcpLink`` over
IndyDCP3 gRPC; a scripted link in the tests).

States: ``idle`` (reading and publishing joint state, teleop off), ``streaming`` (teleop joint-absolute on:
each accepted command is sent with ``movetelej_abs``), ``faulted`` (teleop stopped, commands ignored). Rules:

- The bridge starts *disarmed*: teleop begins only with the first accepted command after a goal arrived on
  ``cmd/goal`` since it started. So a bridge restarted by launch or compose after a crash does not resume the
  motion ik is still streaming.
- Fault (teleop stopped, an ``error`` event, disarmed): the controller does not answer (connection lost, an RPC
  past its deadline, or refused); the robot reports an ``op_state`` outside ``ready_states``; the command stream
  has a gap of more than ``max_gap_ticks`` ticks (no accepted command for that many ticks, or that many
  sequence numbers missing); another arm (the sim) is alive on the bus. A new goal re-arms it (``resume``).
- Every command passes the robot side's guards shared with the sim (:mod:`cobotguard.robot.guards`): a target
  outside the joint limits, or one that jumps from the tracked target, is refused (an ``error`` event) and never
  sent; a refused command counts as a missing one for the gap rule.

Units: IndyDCP3 speaks degrees (q, qdot); the bus speaks radians. Conversion happens here and only here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from cobotguard.robot.guards import CommandGuard, GuardConfig
from cobotguard.robot.table import INDY7

DEG_PER_RAD = 180.0 / math.pi
# IndyDCP3 OpState names (common_msgs.proto) in which the controller accepts teleop: at rest, or in teleop.
READY_STATES = ("OP_IDLE", "TELE_OP")


@dataclass(frozen=True)
class RobotReading:
    """One ``get_control_data()`` answer: q (6,) [deg], qdot (6,) [deg/s], ``op_state`` by its IndyDCP3 name."""

    q_deg: tuple[float, ...]
    qd_deg_s: tuple[float, ...]
    op_state: str


class LinkError(RuntimeError):
    """An IndyDCP3 call failed: the controller is unreachable, answered past the deadline, or refused."""


class RobotLink(Protocol):
    """The robot controller as the bridge uses it (``dcp.DcpLink``: IndyDCP3 over gRPC). Each call raises
    :class:`LinkError` and nothing else when it fails."""

    def read(self) -> RobotReading: ...

    def start_teleop(self) -> str: ...

    def move(self, q_deg: Sequence[float], vel_ratio: float, acc_ratio: float) -> None: ...

    def stop_teleop(self) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class BridgeConfig:
    """Indy7 bridge configuration (``cobotguard indy7_bridge --help``)."""

    robot_ip: str = "127.0.0.1"
    """Address of the robot controller (IndyDCP3); 127.0.0.1 is the fake controller of the tests and demos."""
    port_index: int = 0
    """IndyDCP3 port set: 0 = control 20001, RTDE 20004 ...; 1 = 30001, 30004 ... (a second arm)."""
    rate_hz: float = 50.0
    """Bridge tick: joint state read and published, the newest command sent (the bus's 50 Hz)."""
    vel_ratio: float = 0.8
    """``movetelej_abs`` velocity ratio, a fraction of the controller's joint speed limits (the client's default;
    the same 0.8 as ik's joint speed limit)."""
    acc_ratio: float = 7.0
    """``movetelej_abs`` acceleration ratio (the client's default)."""
    rpc_timeout_s: float = 0.04
    """Deadline of every IndyDCP3 call [s]; past it the controller counts as lost (a state query over wired
    Ethernet takes ~2 ms; 0.04 s is two ticks)."""
    max_gap_ticks: int = 2
    """More ticks than this without an accepted command (or sequence numbers missing) while streaming: fault."""
    ready_states: tuple[str, ...] = READY_STATES
    """IndyDCP3 ``op_state`` names in which commands are forwarded; any other stops teleop (fault)."""
    guards: GuardConfig = field(default_factory=GuardConfig)
    """The robot side's command guards, shared with the sim (jump guard; joint limits always apply)."""
    forward_on_arrival: bool = True
    """Send a command as soon as it arrives, between ticks (``--no-forward-on-arrival``: at the next tick). The ik
    answers each joint state a few ms after it is published, so at the tick it waits most of a period: measured
    with the MuJoCo sim behind the fake controller, docs/real_robot.md. The gap rule still counts ticks."""

    def __post_init__(self) -> None:
        if not self.robot_ip or any(c.isspace() for c in self.robot_ip):
            raise ValueError(f"robot_ip must be a host name or address, got {self.robot_ip!r}")
        if self.port_index not in (0, 1):
            raise ValueError(f"port_index must be 0 or 1 (IndyDCP3's two port sets), got {self.port_index}")
        if not 0 < self.rate_hz <= 500:
            raise ValueError(f"rate_hz must be in (0, 500], got {self.rate_hz}")
        if not 0 < self.vel_ratio <= 1:
            raise ValueError(f"vel_ratio must be in (0, 1], got {self.vel_ratio}")
        if not self.acc_ratio > 0:
            raise ValueError(f"acc_ratio must be > 0, got {self.acc_ratio}")
        if not 0 < self.rpc_timeout_s <= 0.5:
            raise ValueError(f"rpc_timeout_s must be in (0, 0.5] s, got {self.rpc_timeout_s}")
        if self.max_gap_ticks < 1:
            raise ValueError(f"max_gap_ticks must be >= 1, got {self.max_gap_ticks}")
        if not self.ready_states:
            raise ValueError("ready_states must name at least one op_state")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class Command:
    """A decoded joint command: target (6,) [rad] and the publisher's sequence number."""

    q_rad: np.ndarray
    seq: int
    origin_ns: int = 0
    """``header.origin_stamp_ns``: for the ik's commands, the stamp of the joint state it answers (0: unknown)."""


@dataclass(frozen=True)
class TickOutput:
    """What the shell publishes: the joint state (None when the robot could not be read, or must not be
    published) and ``events`` as ``(level, kind, message)``."""

    q_rad: np.ndarray | None = None
    qd_rad_s: np.ndarray | None = None
    q_cmd_rad: np.ndarray | None = None
    events: tuple[tuple[str, str, str], ...] = ()


class Indy7Bridge:
    """Joint state from the controller, commands to it, faults (module docstring). ``tick(now_s, command,
    goal, other_arm) -> TickOutput``; ``close()`` stops teleop (on exit)."""

    def __init__(self, cfg: BridgeConfig, link: RobotLink, now_s: float):
        self.cfg, self.link = cfg, link
        self.guard = CommandGuard(cfg.guards, now_s)
        self.state = "idle"  # idle | streaming | faulted
        self.armed = False
        self.fault: str | None = None  # reason of the last fault, until the next goal
        self.q_rad: np.ndarray | None = None
        self.q_target_rad: np.ndarray | None = None  # last target sent while streaming
        self.missed = 0  # ticks without an accepted command while streaming
        self.last_seq: int | None = None
        self.ready = False  # the last reading was in a ready state (forward() sends only then)
        self.counts = {"ticks": 0, "sent": 0, "refused": 0, "faults": 0, "teleop_starts": 0}

    # ---------------------------------------------------------------- transitions
    def _fault(self, kind: str, reason: str, events: list) -> None:
        if self.state == "faulted":
            return
        was_streaming = self.state == "streaming"
        self.state, self.armed, self.fault = "faulted", False, reason
        self.counts["faults"] += 1
        stopped = ""
        if was_streaming:
            try:
                self.link.stop_teleop()
                stopped = " teleop stopped;"
            except LinkError as exc:  # the controller is gone: it ends teleop itself when the stream stops
                stopped = f" stop_teleop failed too ({exc});"
        events.append(("error", kind, f"{reason}:{stopped} waiting for a new goal before moving again"))

    def on_goal(self, events: list) -> None:
        if not self.armed:
            self.armed = True
            if self.state == "faulted":
                events.append(("info", "resume", f"new goal: re-armed after '{self.fault}'"))
                self.state, self.fault = "idle", None
            self.last_seq, self.missed = None, 0

    # ---------------------------------------------------------------- tick
    def tick(self, now_s: float, command: Command | None, goal: bool = False,
             other_arm: str | None = None) -> TickOutput:
        """One period: read the robot, judge it, forward ``command`` (the newest since the last tick, or None)."""
        events: list[tuple[str, str, str]] = []
        self.counts["ticks"] += 1
        if goal:
            self.on_goal(events)
        if other_arm is not None:
            self._fault("other_arm", f"{other_arm} is alive on this bus: two arms would share its keys", events)
            return TickOutput(events=tuple(events))  # nothing published: the keys belong to the other arm
        try:
            reading = self.link.read()
        except LinkError as exc:
            self._fault("robot_connection", f"robot controller at {self.cfg.robot_ip} lost: {exc}", events)
            return TickOutput(events=tuple(events))
        q = np.asarray(reading.q_deg, dtype=np.float64) / DEG_PER_RAD
        qd = np.asarray(reading.qd_deg_s, dtype=np.float64) / DEG_PER_RAD
        if q.shape != (INDY7.dof,) or qd.shape != (INDY7.dof,) or not (np.all(np.isfinite(q)) and
                                                                      np.all(np.isfinite(qd))):
            self._fault("robot_state", f"robot controller sent an invalid state: q {list(reading.q_deg)}, "
                                       f"qdot {list(reading.qd_deg_s)}", events)
            return TickOutput(events=tuple(events))
        self.q_rad = q
        self.ready = reading.op_state in self.cfg.ready_states
        if not self.ready:
            self._fault("robot_not_ready", f"robot op_state is {reading.op_state} (ready: "
                                           f"{', '.join(self.cfg.ready_states)})", events)
        elif self.state != "faulted":
            self._forward(now_s, command, q, events)
        tracked = self.q_target_rad if self.state == "streaming" else q
        return TickOutput(q, qd, tracked.copy(), tuple(events))

    def forward(self, now_s: float, command: Command) -> tuple[tuple[str, str, str], ...]:
        """A command that arrived between ticks: judged and sent now, by the tick's rules, if the bridge is armed,
        not faulted and its last reading was ready; else dropped, as a tick drops it then (a not-ready robot
        faults at the next tick). An accepted one counts as the period's command for the gap rule, a refused one
        is left to the next tick to count. Returns the events."""
        events: list[tuple[str, str, str]] = []
        if self.ready and self.state != "faulted" and self.q_rad is not None and self.armed:
            self._forward(now_s, command, self.q_rad, events, between_ticks=True)
        return tuple(events)

    def _forward(self, now_s: float, command: Command | None, q: np.ndarray, events: list,
                 between_ticks: bool = False) -> None:
        accepted = None
        if command is not None and self.armed:
            if (self.state == "streaming" and self.last_seq is not None
                    and command.seq - self.last_seq - 1 > self.cfg.max_gap_ticks):
                self._fault("command_gap", f"joint command stream skipped {command.seq - self.last_seq - 1} "
                                           f"sequence numbers (more than {self.cfg.max_gap_ticks})", events)
                return
            self.last_seq = command.seq
            reference = self.q_target_rad if self.state == "streaming" else q
            verdict = self.guard.check(command.q_rad, reference, now_s)
            if verdict.accept:
                accepted = np.asarray(command.q_rad, dtype=np.float64)
            else:
                self.counts["refused"] += 1
                events.append(("error", verdict.kind, verdict.reason))
        if self.state == "streaming":
            if accepted is None:
                if between_ticks:
                    return  # refused between ticks: the next tick counts the gap
                self.missed += 1
                if self.missed > self.cfg.max_gap_ticks:
                    self._fault("command_gap", f"no accepted joint command for {self.missed} ticks (more than "
                                               f"{self.cfg.max_gap_ticks})", events)
                return
            self._send(accepted, events)
        elif accepted is not None:  # idle and armed: the first accepted command starts teleop
            try:
                answer = self.link.start_teleop()
            except LinkError as exc:
                self._fault("robot_connection", f"start_teleop failed: {exc}", events)
                return
            self.state = "streaming"
            self.counts["teleop_starts"] += 1
            events.append(("info", "teleop", f"teleop started (joint absolute){answer}"))
            self._send(accepted, events)

    def _send(self, q_rad: np.ndarray, events: list) -> None:
        try:
            self.link.move((q_rad * DEG_PER_RAD).tolist(), self.cfg.vel_ratio, self.cfg.acc_ratio)
        except LinkError as exc:
            self._fault("robot_connection", f"movetelej_abs failed: {exc}", events)
            return
        self.q_target_rad, self.missed = q_rad, 0
        self.counts["sent"] += 1

    def close(self) -> list[tuple[str, str, str]]:
        """Stop teleop if streaming (exit); the link is closed by its owner. Returns the events."""
        events: list[tuple[str, str, str]] = []
        if self.state == "streaming":
            try:
                self.link.stop_teleop()
                events.append(("info", "teleop", "teleop stopped (bridge exiting)"))
            except LinkError as exc:
                events.append(("error", "robot_connection", f"stop_teleop on exit failed: {exc}"))
            self.state = "idle"
        return events

    def status(self) -> dict:
        return {"state": self.state, "armed": self.armed, "fault": self.fault, "robot_ip": self.cfg.robot_ip,
                **self.counts}
