"""Indy7 bridge service: the real arm over IndyDCP3 on the sim's keys (see README.md, docs/real_robot.md).

Thin Zenoh shell over :class:`cobotguard.hardware.indy7.Indy7Bridge` with the IndyDCP3 link
:class:`cobotguard.hardware.dcp.DcpLink`. One supervised loop, ``robot``, at ``rate_hz``: it takes the newest
joint command (latest only), whether a goal arrived, whether a sim is alive on the bus, ticks the core and
publishes joint state and the core's events. An exception there ends the process (exit 70): teleop is stopped
on the way out, and the restarted bridge starts disarmed (it waits for a new goal).
"""

from __future__ import annotations

import logging
import threading
import time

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
    return Command(M.finite_vector(msg.q_rad, 6, "JointCommand.q_rad"), int(msg.header.seq))


class BridgeShell:
    """The inputs of one tick, gathered from Zenoh (callbacks only set flags) and the publishing of its output."""

    def __init__(self, node: Node, core: Indy7Bridge, health: Health):
        self.node, self.core, self.health = node, core, health
        self.commands = node.session.declare_subscriber(node.keys.joint_command, zenoh.handlers.RingChannel(1))
        self.pub = stream_publisher(node.session, node.keys.joint_state)
        self.goals = 0
        self._goals_seen = 0
        self.seq = 0
        self.lock = threading.Lock()
        node.subscribe(node.keys.goal, self._on_goal)
        node.queryable(node.keys.bridge_status, lambda _p: self.status())

    def _on_goal(self, sample: zenoh.Sample) -> None:
        try:
            parse_goal(sample.payload.to_bytes())  # ik judges reachability; a well-formed goal re-arms
        except Exception as exc:  # noqa: BLE001 - hostile input raises anything; ik reports malformed goals
            log.debug("ignored malformed goal: %s", describe(exc))
            return
        self.goals += 1

    def _command(self) -> Command | None:
        sample = self.commands.try_recv()
        if sample is None:
            return None
        try:
            return decode_command(sample.payload.to_bytes())
        except M.DecodeError as exc:
            self.node.events.error("joint_command", f"rejected joint command: {exc}")
            return None

    def step(self, now_s: float) -> None:
        goal, self._goals_seen = self.goals != self._goals_seen, self.goals
        alive = self.health.snapshot()
        other = next((name for name in OTHER_ARMS if alive.get(name)), None)
        with self.lock:
            out = self.core.tick(now_s, self._command(), goal=goal, other_arm=other)
        self.publish(out)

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
            return {"service": SERVICE, **self.core.status()}


def robot_loop(cfg: BridgeConfig, shell: BridgeShell, hb) -> None:
    """The ``robot`` worker: ``shell.step`` every period (far behind: resync, never a burst); on the way out, a
    stop or a crash, teleop is stopped while the bus is still up, so the event reaches it."""
    pacer = Pacer(cfg.period_s, time.monotonic(), max_lag_s=0.1)
    try:
        while not hb.is_set():
            shell.step(time.monotonic())
            hb.wait(pacer.advance(time.monotonic()))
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
