"""A fake Indy7 controller at the protocol level: a real gRPC server of the IndyDCP3 services the bridge uses.

Built from the servicers that ship in ``neuromeka.proto`` (``RTDataExchangeServicer.GetControlData``;
``ControlServicer.StartTeleOp``, ``MoveTeleJ``, ``StopTeleOp``), on the ports of the client's port set, so
``neuromeka.IndyDCP3(host)`` talks to it unchanged. Behind it, an arm model (:class:`ArmModel`): by default
:class:`KinematicArm`, where each joint moves toward the streamed target at ``vel_ratio`` times its published
speed limit (``robot.table``), integrated lazily at each call (no thread, no clock of its own beyond
``time.monotonic``); or the MuJoCo sim's world (``cobotguard fake_indy7``: the sim service serving its arm over
IndyDCP3, services/sim/README.md). Faults are injected by attribute: ``delay_s`` (every answer late),
``op_state`` (e.g. ``"OP_COLLISION"``), :meth:`stop` (the controller killed).

What it records for the tests: ``calls`` (method names in order), ``moves`` (every ``jpos`` received, deg),
``teleop`` (on/off), ``moves_outside_teleop`` (MoveTeleJ while teleop is off: a protocol error of the client).

``python -m cobotguard.hardware.fake_indy7 --host 127.0.0.1`` serves it for a bridge to drive (no hardware).
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from cobotguard.hardware.dcp import import_client
from cobotguard.hardware.indy7 import DEG_PER_RAD
from cobotguard.robot.table import INDY7

# IndyDCP3's ports (port set 0; set 1 adds 10000): the two services the bridge uses.
CONTROL_PORT, RTDE_PORT = 20001, 20004


def loopback_host() -> str:
    """A loopback address of its own for a fake controller (IndyDCP3's ports are fixed, so two fakes on one host
    need two addresses; 127.0.0.0/8 is all loopback on Linux)."""
    return f"127.{random.randint(1, 250)}.{random.randint(1, 250)}.{random.randint(2, 250)}"


class ArmModel(Protocol):
    """What the fake controller drives. Called under the fake's lock, from gRPC's threads."""

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """Now: (q_rad (6,), qd_rad_s (6,))."""
        ...

    def track(self, target_rad: np.ndarray, vel_ratio: float) -> str | None:
        """Move toward ``target_rad`` (6,), within the joint limits; a reason string if refused, else None."""
        ...

    def hold(self) -> None:
        """Stop where the arm is (teleop started or stopped: the controller decelerates to a stop)."""
        ...


class KinematicArm:
    """Joints that move toward the target at ``vel_ratio`` x their speed limit, integrated lazily at each call."""

    def __init__(self, q0_rad: np.ndarray):
        self.q_rad, self.qd_rad_s, self.target_rad = q0_rad.copy(), np.zeros(INDY7.dof), q0_rad.copy()
        self.vel_ratio = 0.0
        self._t = time.monotonic()

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        step = self.vel_ratio * INDY7.vmax_rad_s * dt
        delta = np.clip(self.target_rad - self.q_rad, -step, step)
        self.q_rad = self.q_rad + delta
        self.qd_rad_s = delta / dt if dt > 0 else np.zeros(INDY7.dof)

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        self._advance()
        return self.q_rad, self.qd_rad_s

    def track(self, target_rad: np.ndarray, vel_ratio: float) -> str | None:
        self._advance()
        self.target_rad = np.clip(target_rad, INDY7.lower_rad, INDY7.upper_rad)
        self.vel_ratio = min(max(vel_ratio, 0.0), 1.0)
        return None

    def hold(self) -> None:
        self._advance()
        self.target_rad = self.q_rad.copy()

    def place(self, q_rad: np.ndarray) -> None:
        self.q_rad, self.target_rad, self.qd_rad_s = q_rad.copy(), q_rad.copy(), np.zeros(INDY7.dof)
        self._t = time.monotonic()


class FakeIndy7:
    """Serves ``GetControlData`` and teleop joint-absolute on ``host`` for ``arm`` (default: a
    :class:`KinematicArm` at ``q0_deg`` or home); ``start()`` / ``stop()``."""

    def __init__(self, host: str = "127.0.0.1", port_index: int = 0, q0_deg: Sequence[float] | None = None,
                 arm: ArmModel | None = None):
        _neuromeka, self._grpc, self._proto = import_client()
        self.host, self.port_index = host, port_index
        self.lock = threading.Lock()
        q0 = np.asarray(INDY7.q_home_rad if q0_deg is None else np.asarray(q0_deg) / DEG_PER_RAD, dtype=np.float64)
        self.arm: ArmModel = KinematicArm(q0) if arm is None else arm
        self.teleop = False
        self.op_state: str | None = None  # forced op_state name; None: OP_IDLE, or TELE_OP while in teleop
        self.delay_s = 0.0
        self.calls: list[str] = []
        self.moves: list[list[float]] = []
        self.methods: list[int] = []
        self.moves_outside_teleop = 0
        self.refused: list[str] = []  # MoveTeleJ targets the arm model refused, with the reason
        self.reboots = 0
        self._rebooting_until = 0.0
        self._reboot_reported = True
        self._server = None

    def reboot(self, duration_s: float = 0.1) -> None:
        """The controller resets (the arm model was put somewhere new): teleop ends, ``op_state`` is
        ``OP_SYSTEM_RESET`` for ``duration_s`` and until a ``GetControlData`` has reported it (so a client
        cannot miss the reset), MoveTeleJ and StartTeleOp refused meanwhile; then ``OP_IDLE``."""
        with self.lock:
            self.teleop = False
            self.arm.hold()
            self._rebooting_until = time.monotonic() + duration_s
            self._reboot_reported = False
            self.reboots += 1

    def _op_state(self) -> str:
        if self.op_state:
            return self.op_state
        if time.monotonic() < self._rebooting_until or not self._reboot_reported:
            return "OP_SYSTEM_RESET"
        return "TELE_OP" if self.teleop else "OP_IDLE"

    @property
    def q_rad(self) -> np.ndarray:
        with self.lock:
            return self.arm.read()[0].copy()

    def set_q_deg(self, q_deg: Sequence[float]) -> None:
        """Put a :class:`KinematicArm` at ``q_deg`` at rest (test set-up)."""
        with self.lock:
            self.arm.place(np.asarray(q_deg, dtype=np.float64) / DEG_PER_RAD)

    def _answer(self, name: str) -> None:
        if self.delay_s > 0:
            time.sleep(self.delay_s)
        with self.lock:
            self.calls.append(name)

    # ---------------------------------------------------------------- services
    def _servicers(self):
        proto, fake = self._proto, self
        common, rtde, control = proto.common_msgs, proto.rtde_msgs, proto.control_msgs

        class Rtde(proto.RTDataExchangeServicer):
            def GetControlData(self, request, context):
                fake._answer("GetControlData")
                with fake.lock:
                    q_rad, qd_rad_s = fake.arm.read()
                    name = fake._op_state()
                    fake._reboot_reported = fake._reboot_reported or name == "OP_SYSTEM_RESET"
                    return rtde.ControlData(q=(q_rad * DEG_PER_RAD).tolist(), qdot=(qd_rad_s * DEG_PER_RAD).tolist(),
                                            op_state=common.OpState.Value(name), is_robot_connected=True)

        class Control(proto.ControlServicer):
            def StartTeleOp(self, request, context):
                fake._answer("StartTeleOp")
                with fake.lock:
                    state = fake._op_state()
                    if state not in ("OP_IDLE", "TELE_OP"):
                        return common.Response(code=1, msg=f"cannot start teleop in {state}")
                    fake.teleop = True
                    fake.methods.append(int(request.method))
                    fake.arm.hold()
                return common.Response(code=0, msg="")

            def StopTeleOp(self, request, context):
                fake._answer("StopTeleOp")
                with fake.lock:
                    fake.teleop = False
                    fake.arm.hold()  # the real controller decelerates to a stop
                return common.Response(code=0, msg="")

            def MoveTeleJ(self, request, context):
                fake._answer("MoveTeleJ")
                with fake.lock:
                    fake.moves.append(list(request.jpos))
                    fake.methods.append(int(request.method))
                    if not fake.teleop:
                        fake.moves_outside_teleop += 1
                        return common.Response(code=1, msg="not in teleop")
                    if (state := fake._op_state()) != "TELE_OP":
                        return common.Response(code=1, msg=f"not moving in {state}")
                    refused = fake.arm.track(np.asarray(request.jpos, dtype=np.float64) / DEG_PER_RAD,
                                             float(request.vel_ratio))
                    if refused is not None:
                        fake.refused.append(refused)
                        return common.Response(code=1, msg=refused)
                return common.Response(code=0, msg="")

        assert control.TELE_JOINT_ABSOLUTE == 10  # the method the bridge must use
        return Rtde(), Control()

    def start(self) -> FakeIndy7:
        from concurrent import futures

        grpc, proto = self._grpc, self._proto
        rtde, control = self._servicers()
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
        proto.add_RTDataExchangeServicer_to_server(rtde, server)
        proto.add_ControlServicer_to_server(control, server)
        offset = 10000 * self.port_index
        for port in (RTDE_PORT + offset, CONTROL_PORT + offset):
            if server.add_insecure_port(f"{self.host}:{port}") != port:
                raise OSError(f"fake Indy7: cannot listen on {self.host}:{port}")
        server.start()
        self._server = server
        return self

    def stop(self, grace_s: float | None = None) -> None:
        """Stop serving (a killed controller: open calls fail, new ones find no server)."""
        if self._server is not None:
            self._server.stop(grace_s).wait()
            self._server = None

    def __enter__(self) -> FakeIndy7:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m cobotguard.hardware.fake_indy7", description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port-index", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=0.0, help="serve this long (0: until Ctrl-C)")
    a = ap.parse_args(argv)
    with FakeIndy7(a.host, a.port_index) as fake:
        print(f"fake Indy7 on {a.host} (ports {CONTROL_PORT + 10000 * a.port_index}, "
              f"{RTDE_PORT + 10000 * a.port_index})", flush=True)
        try:
            time.sleep(a.seconds) if a.seconds > 0 else threading.Event().wait()
        except KeyboardInterrupt:
            pass
        print(f"served {len(fake.calls)} calls", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
