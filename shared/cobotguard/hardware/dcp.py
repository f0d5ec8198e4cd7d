"""The Indy7 controller over IndyDCP3: Neuromeka's client (PyPI ``neuromeka``) with a deadline on every call.

``neuromeka`` is installed with ``--no-deps`` (the ``bridge`` extra and ``[tool.cobotguard.no-deps]`` in
pyproject.toml; docs/real_robot.md has the measurements): its own pins would downgrade numpy, protobuf, grpcio,
Pillow and requests under the rest of the stack, and its generated ``*_pb2`` modules load and work under our
protobuf runtime. It is imported here only, lazily, so the rest of cobotguard never needs it.

Why a deadline: ``IndyDCP3`` passes none to its stubs, so a controller that stops answering would block the
bridge's tick forever. Every call of the two stubs the bridge uses (``rtde``: GetControlData; ``control``:
StartTeleOp, MoveTeleJ, StopTeleOp) goes through a client interceptor that sets ``timeout_s``.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence

from cobotguard.hardware.indy7 import LinkError, RobotReading

INSTALL_HINT = "the Indy7 bridge needs the `bridge` extra: make setup (or pip install -e '.[bridge]' and then " \
               "pip install --no-deps neuromeka==<the pin in pyproject.toml [tool.cobotguard.no-deps]>)"


def import_client():
    """``(neuromeka, grpc, proto)``: the client package, grpc, and its generated modules; ImportError naming the
    extra when they are not installed."""
    try:
        import grpc
        import neuromeka
        from neuromeka import proto
    except ImportError as exc:
        raise ImportError(f"{exc}: {INSTALL_HINT}") from exc
    return neuromeka, grpc, proto


_CHANNEL_OPTIONS = [("grpc.initial_reconnect_backoff_ms", 100), ("grpc.min_reconnect_backoff_ms", 100),
                    ("grpc.max_reconnect_backoff_ms", 500)]
_FIELDS = ("method", "timeout", "metadata", "credentials", "wait_for_ready", "compression")


def _deadline_interceptor(grpc, timeout_s: float):
    """A client interceptor that gives every unary call at most ``timeout_s`` (grpc's documented pattern)."""

    class Details(collections.namedtuple("Details", _FIELDS), grpc.ClientCallDetails):
        pass

    class Deadline(grpc.UnaryUnaryClientInterceptor):
        def intercept_unary_unary(self, continuation, details, request):
            timeout = timeout_s if details.timeout is None else min(details.timeout, timeout_s)
            fields = {f: getattr(details, f, None) for f in _FIELDS}
            return continuation(Details(**dict(fields, timeout=timeout)), request)

    return Deadline()


class DcpLink:
    """:class:`cobotguard.hardware.indy7.RobotLink` over ``neuromeka.IndyDCP3(robot_ip, index)``: each call has
    ``timeout_s``; any gRPC error becomes :class:`LinkError` with its status code."""

    def __init__(self, robot_ip: str, port_index: int = 0, timeout_s: float = 0.04):
        neuromeka, grpc, proto = import_client()
        self._grpc, self._proto = grpc, proto
        from neuromeka import indydcp3

        self.indy = neuromeka.IndyDCP3(robot_ip=robot_ip, index=port_index)
        deadline = _deadline_interceptor(grpc, timeout_s)
        # The two channels the bridge uses are replaced by ones that retry a lost controller within 0.5 s
        # (gRPC's default reconnect back-off grows to 120 s) and carry the deadline; same addresses.
        for name, ports, stub in (("rtde", indydcp3.RTDE_SOCKET_PORT, proto.RTDataExchangeStub),
                                  ("control", indydcp3.CONTROL_SOCKET_PORT, proto.ControlStub)):
            getattr(self.indy, f"{name}_channel").close()
            channel = grpc.insecure_channel(f"{robot_ip}:{ports[port_index]}", options=_CHANNEL_OPTIONS)
            setattr(self.indy, f"{name}_channel", channel)
            setattr(self.indy, name, stub(grpc.intercept_channel(channel, deadline)))
        self._op_name = proto.common_msgs.OpState.Name
        self._joint_absolute = neuromeka.enums.JointTeleopType.ABSOLUTE

    def _call(self, what: str, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except self._grpc.RpcError as exc:
            code = exc.code() if hasattr(exc, "code") else None
            details = exc.details() if hasattr(exc, "details") else str(exc)
            raise LinkError(f"{what}: {getattr(code, 'name', code)} ({details})") from None

    def read(self) -> RobotReading:
        d = self._call("get_control_data", self.indy.get_control_data)
        try:
            op = self._op_name(int(d["op_state"]))
        except ValueError:
            op = f"OP_UNKNOWN_{d['op_state']}"
        return RobotReading(tuple(d.get("q", ())), tuple(d.get("qdot", ())), op)

    def start_teleop(self) -> str:
        """``start_teleop(method=JOINT_ABSOLUTE)``; returns the controller's answer (code, message) as text."""
        answer = self._call("start_teleop", self.indy.start_teleop, method=self._joint_absolute)
        return "" if not answer else f" (controller: {answer})"

    def move(self, q_deg: Sequence[float], vel_ratio: float, acc_ratio: float) -> None:
        self._call("movetelej_abs", self.indy.movetelej_abs, jpos=list(q_deg), vel_ratio=vel_ratio,
                   acc_ratio=acc_ratio)

    def stop_teleop(self) -> None:
        self._call("stop_teleop", self.indy.stop_teleop)

    def close(self) -> None:
        for name in ("boot", "control", "device", "config", "rtde", "cri", "teleop"):
            channel = getattr(self.indy, f"{name}_channel", None)
            if channel is not None:
                channel.close()
                setattr(self.indy, f"{name}_channel", None)  # IndyDCP3.__del__ closes what is left
