"""Indy7 bridge service: the real arm over IndyDCP3 on the sim's keys (see README.md, docs/real_robot.md).

Thin Zenoh shell over :class:`cobotguard.hardware.indy7.Indy7Bridge` with the IndyDCP3 link
:class:`cobotguard.hardware.dcp.DcpLink`. One supervised loop, ``robot``, at ``rate_hz``: it takes the newest
joint command (latest only), whether a goal arrived, whether a sim is alive on the bus, ticks the core and
publishes joint state and the core's events; between ticks it hands each command that arrives to the core at once
(``forward_on_arrival``), so a command answering this tick's joint state is sent in this period, not the next.
An exception there ends the process (exit 70): teleop is stopped on the way out, and the restarted bridge starts
disarmed (it waits for a new goal).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import numpy as np
import tyro
import zenoh
from cobotguard.bus import BusConfig, Health, stream_publisher
from cobotguard.hardware.indy7 import BridgeConfig, Command, Indy7Bridge, TickOutput
from cobotguard.interface import messages as M
from cobotguard.interface.commands import parse_goal
from cobotguard.node import Node, Pacer, describe

log = logging.getLogger("cobotguard.indy7_bridge")
SERVICE = "indy7_bridge"
OTHER_ARMS = ("sim",)  # services that publish the same joint state keys


def decode_command(payload: bytes) -> Command:
    msg = M.decode_stream("joint_command", payload)
    return Command(M.finite_vector(msg.q_rad, 6, "JointCommand.q_rad"), int(msg.header.seq),
                   int(msg.header.origin_stamp_ns))


class BridgeShell:
    """The inputs of one tick, gathered from Zenoh (callbacks only set flags) and the publishing of its output."""

    def __init__(self, node: Node, core: Indy7Bridge, health: Health):
        self.node, self.core, self.health = node, core, health
        self.pub = stream_publisher(node.session, node.keys.joint_state)
        self.goals = 0
        self._goals_seen = 0
        self.seq = 0
        self.lock = threading.Lock()
        self._newest: bytes | None = None  # the newest joint command's payload, not yet handed to the core
        self._inbox = threading.Lock()
        self.arrived = threading.Event()
        # joint state published -> the command answering it sent [ms], the last 1000 sent (status)
        self.state_to_send_ms: deque[float] = deque(maxlen=1000)
        node.subscribe(node.keys.joint_command, self._on_command)
        node.subscribe(node.keys.goal, self._on_goal)
        node.queryable(node.keys.bridge_status, lambda _p: self.status())

    def _on_command(self, sample: zenoh.Sample) -> None:
        with self._inbox:
            self._newest = sample.payload.to_bytes()
        self.arrived.set()

    def _on_goal(self, sample: zenoh.Sample) -> None:
        try:
            parse_goal(sample.payload.to_bytes())  # ik judges reachability; a well-formed goal re-arms
        except Exception as exc:  # noqa: BLE001 - hostile input raises anything; ik reports malformed goals
            log.debug("ignored malformed goal: %s", describe(exc))
            return
        self.goals += 1

    def _command(self) -> Command | None:
        with self._inbox:
            payload, self._newest = self._newest, None
        if payload is None:
            return None
        try:
            return decode_command(payload)
        except M.DecodeError as exc:
            self.node.events.error("joint_command", f"rejected joint command: {exc}")
            return None

    def _sent(self, before: int, command: Command | None) -> None:
        if command is not None and command.origin_ns and self.core.counts["sent"] > before:
            self.state_to_send_ms.append((time.time_ns() - command.origin_ns) / 1e6)

    def step(self, now_s: float) -> None:
        goal, self._goals_seen = self.goals != self._goals_seen, self.goals
        alive = self.health.snapshot()
        other = next((name for name in OTHER_ARMS if alive.get(name)), None)
        command = self._command()
        with self.lock:
            sent = self.core.counts["sent"]
            out = self.core.tick(now_s, command, goal=goal, other_arm=other)
            self._sent(sent, command)
        self.publish(out)

    def forward_until(self, deadline_s: float, hb) -> None:
        """Until ``deadline_s`` (monotonic) or a stop: each command that arrives goes to the core at once."""
        while not hb.is_set() and (left := deadline_s - time.monotonic()) > 0:
            if not self.arrived.wait(min(left, 0.05)):
                continue
            self.arrived.clear()
            command = self._command()
            if command is None:
                continue
            with self.lock:
                sent = self.core.counts["sent"]
                events = self.core.forward(time.monotonic(), command)
                self._sent(sent, command)
            self.publish(TickOutput(events=events))

    def publish(self, out: TickOutput) -> None:
        for level, kind, message in out.events:
            self.node.events.publish(level, kind, message)
        if out.q_rad is None:
            return
        msg = M.JointState(gripper_m=0.0, sim_time_s=0.0)
        msg.q_rad[:] = out.q_rad.tolist()
        msg.qd_rad_s[:] = out.qd_rad_s.tolist()
        msg.q_cmd_rad[:] = out.q_cmd_rad.tolist()
        self.seq += 1
        self.pub.put(M.stamp(msg, self.seq).SerializeToString())

    def status(self) -> dict:
        with self.lock:
            lat = np.asarray(self.state_to_send_ms)
            out = {"service": SERVICE, **self.core.status()}
        out["state_to_send_ms"] = ({"n": int(lat.size), "p50": round(float(np.percentile(lat, 50)), 2),
                                    "p99": round(float(np.percentile(lat, 99)), 2)} if lat.size else {"n": 0})
        return out


def robot_loop(cfg: BridgeConfig, shell: BridgeShell, hb) -> None:
    """The ``robot`` worker: ``shell.step`` every period (far behind: resync, never a burst); on the way out, a
    stop or a crash, teleop is stopped while the bus is still up, so the event reaches it."""
    pacer = Pacer(cfg.period_s, time.monotonic(), max_lag_s=0.1)
    try:
        while not hb.is_set():
            shell.step(time.monotonic())
            wait_s = pacer.advance(time.monotonic())
            if cfg.forward_on_arrival:
                shell.forward_until(time.monotonic() + wait_s, hb)
            else:
                hb.wait(wait_s)
    finally:
        with shell.lock:
            shell.publish(TickOutput(events=tuple(shell.core.close())))


def run(cfg: BridgeConfig, bus: BusConfig, stop: threading.Event | None = None) -> int:
    """Serve until SIGINT / SIGTERM or ``stop``; teleop is stopped on the way out. Returns the exit code."""
    from cobotguard.hardware.dcp import DcpLink

    link = DcpLink(cfg.robot_ip, cfg.port_index, cfg.rpc_timeout_s)
    core = Indy7Bridge(cfg, link, time.monotonic())
    try:
        with Node(SERVICE, bus, stop=stop) as node:
            health = Health(node.keys).attach(node.session)
            shell = BridgeShell(node, core, health)
            # a tick blocks on at most two calls of rpc_timeout_s
            node.worker("robot", lambda hb: robot_loop(cfg, shell, hb), on_crash="exit",
                        deadline_s=max(0.5, 3 * cfg.rpc_timeout_s + 0.1))
            log.info("indy7_bridge: controller %s (port set %d), %.0f Hz, vel_ratio %.2f, acc_ratio %.2f",
                     cfg.robot_ip, cfg.port_index, cfg.rate_hz, cfg.vel_ratio, cfg.acc_ratio)
            return node.run()
    finally:
        core.close()
        link.close()


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(BridgeConfig, args=argv, prog="cobotguard indy7_bridge",
                   description="Indy7 bridge: the real arm over IndyDCP3 on the sim's keys")
    try:
        from cobotguard.hardware.dcp import import_client

        import_client()
    except ImportError as exc:
        log.error("%s", exc)
        return 2
    return run(cfg, BusConfig.from_env())
