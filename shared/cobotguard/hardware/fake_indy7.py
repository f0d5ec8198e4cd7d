"""A fake Indy7 controller at the protocol level: a real gRPC server of the IndyDCP3 services the bridge uses.

Built from the servicers that ship in ``neuromeka.proto`` (``RTDataExchangeServicer.GetControlData``;
``ControlServicer.StartTeleOp``, ``MoveTeleJ``, ``StopTeleOp``), on the ports of the client's port set, so
``neuromeka.IndyDCP3(host)`` talks to it unchanged. Behind it, a joint model: each joint moves toward the
streamed target at ``vel_ratio`` times its published speed limit (``robot.table``), integrated lazily at each
call (no thread, no clock of its own beyond ``time.monotonic``). Faults are injected by attribute:
``delay_s`` (every answer late), ``op_state`` (e.g. ``"OP_COLLISION"``), :meth:`stop` (the controller killed).

What it records for the tests: ``calls`` (method names in order), ``moves`` (every ``jpos`` received, deg),
``teleop`` (on/off), ``moves_outside_teleop`` (MoveTeleJ while teleop is off: a protocol error of the client).

``python -m cobotguard.hardware.fake_indy7 --host 127.0.0.1`` serves it for a bridge to drive (no hardware).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

import numpy as np

from cobotguard.hardware.dcp import import_client
from cobotguard.hardware.indy7 import DEG_PER_RAD
from cobotguard.robot.table import INDY7

# IndyDCP3's ports (port set 0; set 1 adds 10000): the two services the bridge uses.
CONTROL_PORT, RTDE_PORT = 20001, 20004


class FakeIndy7:
    """Serves ``GetControlData`` and teleop joint-absolute on ``host``; ``start()`` / ``stop()``."""

    def __init__(self, host: str = "127.0.0.1", port_index: int = 0, q0_deg: Sequence[float] | None = None):
        _neuromeka, self._grpc, self._proto = import_client()
        self.host, self.port_index = host, port_index
        self.lock = threading.Lock()
        q0 = np.asarray(INDY7.q_home_rad if q0_deg is None else np.asarray(q0_deg) / DEG_PER_RAD, dtype=np.float64)
        self.q_rad, self.qd_rad_s, self.target_rad = q0.copy(), np.zeros(INDY7.dof), q0.copy()
        self.vel_ratio = 0.0
        self._t = time.monotonic()
        self.teleop = False
        self.op_state: str | None = None  # forced op_state name; None: OP_IDLE, or TELE_OP while in teleop
        self.delay_s = 0.0
        self.calls: list[str] = []
        self.moves: list[list[float]] = []
        self.methods: list[int] = []
        self.moves_outside_teleop = 0
        self._server = None

    # ---------------------------------------------------------------- joint model
    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        step = self.vel_ratio * INDY7.vmax_rad_s * dt
        delta = np.clip(self.target_rad - self.q_rad, -step, step)
        self.q_rad = self.q_rad + delta
        self.qd_rad_s = delta / dt if dt > 0 else np.zeros(INDY7.dof)

    def set_q_deg(self, q_deg: Sequence[float]) -> None:
        """Put the arm at ``q_deg`` at rest (test set-up)."""
        with self.lock:
            self.q_rad = self.target_rad = np.asarray(q_deg, dtype=np.float64) / DEG_PER_RAD
            self.qd_rad_s = np.zeros(INDY7.dof)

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
                    fake._advance()
                    name = fake.op_state or ("TELE_OP" if fake.teleop else "OP_IDLE")
                    return rtde.ControlData(q=(fake.q_rad * DEG_PER_RAD).tolist(),
                                            qdot=(fake.qd_rad_s * DEG_PER_RAD).tolist(),
                                            op_state=common.OpState.Value(name), is_robot_connected=True)

        class Control(proto.ControlServicer):
            def StartTeleOp(self, request, context):
                fake._answer("StartTeleOp")
                with fake.lock:
                    fake._advance()
                    fake.teleop = True
                    fake.methods.append(int(request.method))
                    fake.target_rad = fake.q_rad.copy()
                return common.Response(code=0, msg="")

            def StopTeleOp(self, request, context):
                fake._answer("StopTeleOp")
                with fake.lock:
                    fake._advance()
                    fake.teleop = False
                    fake.target_rad = fake.q_rad.copy()  # the real controller decelerates to a stop
                return common.Response(code=0, msg="")

            def MoveTeleJ(self, request, context):
                fake._answer("MoveTeleJ")
                with fake.lock:
                    fake._advance()
                    fake.moves.append(list(request.jpos))
                    fake.methods.append(int(request.method))
                    if not fake.teleop:
                        fake.moves_outside_teleop += 1
                        return common.Response(code=1, msg="not in teleop")
                    fake.target_rad = np.clip(np.asarray(request.jpos) / DEG_PER_RAD, INDY7.lower_rad,
                                              INDY7.upper_rad)
                    fake.vel_ratio = min(max(float(request.vel_ratio), 0.0), 1.0)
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
        with self.lock:
            self._t = time.monotonic()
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
