"""Binary stream messages of the cobotguard bus: protobuf, defined here once.

Why protobuf: compact, fast (upb) in Python, readable by any language, and a *well-known MCAP encoding*,
so recordings of the raw bus open in Foxglove and rerun with no translation. The schema is built in code
(``descriptor_pb2``) rather than by ``protoc`` so that there is no generated file to keep in step and no
gencode/runtime version coupling; ``proto_text()`` prints the equivalent ``.proto`` for other languages.

Every stream message starts with a :class:`Header`:
- ``seq``: per-publisher sequence number (gaps = drops);
- ``stamp_ns``: wall-clock time (``time.time_ns()``) at which the source produced this message;
- ``origin_stamp_ns``: stamp of the *sensor frame* this message derives from (a joint state's own stamp,
  or the depth frame a voxel grid came from), so any subscriber can compute the latency of each hop
  (``stamp - parent stamp``) and end to end (``now - origin_stamp``).
Units are in field names: ``_rad``, ``_m``, ``_s``, ``_ns``. Poses are position (3,) + quaternion wxyz (4,).
"""

from __future__ import annotations

import math
import time

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from cobotguard.interface.keys import (
    DEPTH_MAX_HEIGHT_PX,
    DEPTH_MAX_WIDTH_PX,
    LATENT_MAX_VALUES,
    PAYLOAD_MAX_BYTES,
    SCENARIO_MAX_OBSTACLES,
    TABLE,
    VOXEL_DIMS,
)
from cobotguard.interface.payload import check_size, guarded

PACKAGE = "cobotguard.v1"

_F = descriptor_pb2.FieldDescriptorProto
_T = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "int64": _F.TYPE_INT64,
    "uint64": _F.TYPE_UINT64,
    "uint32": _F.TYPE_UINT32,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}

# name -> [(field, type or message name, repeated)]. Field numbers follow the order: append only.
SCHEMAS: dict[str, list[tuple[str, str, bool]]] = {
    "Header": [("seq", "uint64", False), ("stamp_ns", "int64", False), ("origin_stamp_ns", "int64", False)],
    "JointState": [
        ("header", "Header", False),
        ("q_rad", "double", True),  # (6,) measured joint positions
        ("qd_rad_s", "double", True),  # (6,) measured joint velocities
        ("gripper_m", "double", False),  # finger opening, each side
        ("sim_time_s", "double", False),  # 0 on the real robot
        ("q_cmd_rad", "double", True),  # (6,) joint target the robot is tracking now
    ],
    "JointCommand": [
        ("header", "Header", False),
        ("q_rad", "double", True),  # (6,) absolute joint position target
        ("controller", "string", False),  # "ik" | "policy" | "hold"
        ("gripper_m", "double", False),
    ],
    "DepthFrame": [
        ("header", "Header", False),
        ("width", "uint32", False),
        ("height", "uint32", False),
        ("fx", "double", False),
        ("fy", "double", False),
        ("cx", "double", False),
        ("cy", "double", False),
        ("depth_scale_m", "double", False),  # metres per unit of `data`
        ("min_range_m", "double", False),
        ("max_range_m", "double", False),
        ("p_base_cam_m", "double", True),  # (3,) camera optical centre in the base frame
        ("q_base_cam_wxyz", "double", True),  # (4,) optical frame (x right, y down, z forward) in base
        ("data", "bytes", False),  # height*width uint16 little-endian, 0 = no return
    ],
    "VoxelGrid": [
        ("header", "Header", False),
        ("dims", "uint32", True),  # (3,) nx, ny, nz
        ("origin_m", "double", True),  # (3,) lower corner of the grid in the base frame
        ("voxel_m", "double", False),
        ("data", "bytes", False),  # nx*ny*nz uint8 (C order, x slowest); encoding: cobotguard.perception.grid
    ],
    "Latent": [("header", "Header", False), ("values", "float", True)],
    "Critic": [
        ("header", "Header", False),
        ("body", "double", False),  # V_C_body in [0, 1]
        ("tool", "double", False),  # V_C_tool in [0, 1]
        ("unknown", "bool", False),  # perception cannot tell (no fresh depth): body = tool = 1.0, docs/control.md
    ],
    "PolicyTarget": [
        ("header", "Header", False),
        ("q_rad", "double", True),  # (6,) q_t + a_t, the policy's joint target; empty with a correction
        ("residual_rad", "double", True),  # (6,) a_t; empty with a correction
        # (6,) a correction on the nominal law's step instead (a policy trained on it, `train distill
        # --on-nominal`): the ik's target is q + clamp(clamp(q_nominal - q, +-L) + correction, +-L), L below
        ("correction_rad", "double", True),
        ("step_limit_rad", "double", False),  # L, with a correction: the policy's largest step per tick
    ],
    "ObstacleState": [
        ("shape", "string", False),  # "box" (size: full extents x, y, z) | "cylinder" (size: radius, height)
        ("size_m", "double", True),
        ("position_m", "double", True),  # (3,) centre now, in the base frame
        ("velocity_m_s", "double", True),  # (3,)
        ("yaw_rad", "double", False),  # about z
    ],
    "Obstacles": [
        ("header", "Header", False),
        ("obstacles", "ObstacleState", True),  # at most SCENARIO_MAX_OBSTACLES
        ("sim_time_s", "double", False),
    ],
}


def _build_file() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name="cobotguard/v1/messages.proto", package=PACKAGE, syntax="proto3")
    for name, fields in SCHEMAS.items():
        m = fd.message_type.add(name=name)
        for number, (fname, ftype, repeated) in enumerate(fields, start=1):
            f = m.field.add(name=fname, number=number)
            f.label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
            if ftype in _T:
                f.type = _T[ftype]
            else:
                f.type = _F.TYPE_MESSAGE
                f.type_name = f".{PACKAGE}.{ftype}"
    return fd


FILE_DESCRIPTOR = _build_file()
_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(FILE_DESCRIPTOR)


def message_class(name: str):
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.{name}"))


Header = message_class("Header")
JointState = message_class("JointState")
JointCommand = message_class("JointCommand")
DepthFrame = message_class("DepthFrame")
VoxelGrid = message_class("VoxelGrid")
Latent = message_class("Latent")
Critic = message_class("Critic")
PolicyTarget = message_class("PolicyTarget")
ObstacleState = message_class("ObstacleState")
Obstacles = message_class("Obstacles")


def file_descriptor_set() -> bytes:
    """Serialized ``FileDescriptorSet`` of all messages (the MCAP ``protobuf`` schema data)."""
    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(FILE_DESCRIPTOR)
    return fds.SerializeToString()


def full_name(name: str) -> str:
    return f"{PACKAGE}.{name}"


def proto_text() -> str:
    """The schema as ``.proto`` source, for clients in other languages (``docs/interface.md``)."""
    lines = ['syntax = "proto3";', f"package {PACKAGE};", ""]
    for name, fields in SCHEMAS.items():
        lines.append(f"message {name} {{")
        for number, (fname, ftype, repeated) in enumerate(fields, start=1):
            lines.append(f"  {'repeated ' if repeated else ''}{ftype} {fname} = {number};")
        lines.append("}")
    return "\n".join(lines) + "\n"


class DecodeError(ValueError):
    """A stream message that cannot be used: undecodable, wrong shape, or non-finite."""


def stamp(msg, seq: int, origin_stamp_ns: int | None = None, now_ns: int | None = None):
    """Fill ``msg.header``; ``origin_stamp_ns`` defaults to this message's own stamp (a sensor frame)."""
    t = time.time_ns() if now_ns is None else now_ns
    msg.header.seq = seq
    msg.header.stamp_ns = t
    msg.header.origin_stamp_ns = t if origin_stamp_ns is None else origin_stamp_ns
    return msg


# message name -> the stream keys that carry it (their size limit applies to ``decode`` of that message)
_STREAM_KEYS = {name: [attr for attr, _rel, _kind, enc, *_ in TABLE if enc == name] for name in SCHEMAS}


def decode(cls, payload: bytes, attr: str | None = None):
    """Parse ``payload`` as ``cls``; raise :class:`DecodeError` with a reason, never protobuf's errors.

    The size is checked first: against key ``attr``'s limit, or else the largest limit of the keys that carry
    ``cls`` (``keys.PAYLOAD_MAX_BYTES``)."""
    name = cls.DESCRIPTOR.name
    attrs = [attr] if attr else _STREAM_KEYS.get(name, [])
    if attrs:
        check_size(max(attrs, key=PAYLOAD_MAX_BYTES.__getitem__), payload, DecodeError, name)
    msg = cls()
    try:
        msg.ParseFromString(payload)
    except Exception as exc:  # protobuf's DecodeError, TypeError (not bytes), RecursionError, MemoryError...
        raise DecodeError(f"undecodable {name}: {type(exc).__name__}: {str(exc)[:120]}") from None
    return msg


@guarded("decode", DecodeError)
def finite_vector(values, n: int, what: str) -> np.ndarray:
    """Repeated field -> (n,) float64 array, or :class:`DecodeError` if the shape is wrong or values not finite."""
    a = np.asarray(values, dtype=np.float64)
    if a.shape != (n,):
        raise DecodeError(f"{what}: expected {n} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise DecodeError(f"{what}: non-finite value in {a.tolist()}")
    return a


@guarded(DepthFrame, DecodeError)
def depth_image(frame) -> np.ndarray:
    """DepthFrame -> (height, width) float32 depth in metres (0 = no return), checking the size."""
    w, h = int(frame.width), int(frame.height)
    if w > DEPTH_MAX_WIDTH_PX or h > DEPTH_MAX_HEIGHT_PX:
        raise DecodeError(f"DepthFrame: {w}x{h} is over the largest depth mode "
                          f"{DEPTH_MAX_WIDTH_PX}x{DEPTH_MAX_HEIGHT_PX} (DEPTH_MAX_WIDTH_PX/HEIGHT_PX)")
    if w <= 0 or h <= 0 or len(frame.data) != 2 * w * h:
        raise DecodeError(f"DepthFrame: {len(frame.data)} bytes for {w}x{h} uint16")
    raw = np.frombuffer(frame.data, dtype="<u2").reshape(h, w)
    return raw.astype(np.float32) * np.float32(frame.depth_scale_m)


@guarded(VoxelGrid, DecodeError)
def voxel_array(grid) -> np.ndarray:
    """VoxelGrid -> (nx, ny, nz) uint8, checking the size (any dims: recordings and tools; the bus keys
    accept only the workspace grid, see :func:`decode_stream`)."""
    dims = tuple(int(d) for d in grid.dims)
    # math.prod of Python ints: np.prod wraps around in int64, so (2**31, 2**31, 4) "holds" 0 bytes
    if len(dims) != 3 or min(dims) <= 0 or math.prod(dims) != len(grid.data):
        raise DecodeError(f"VoxelGrid: {len(grid.data)} bytes for dims {dims}")
    return np.frombuffer(grid.data, dtype=np.uint8).reshape(dims)


# ---------------------------------------------------------------- the bus streams, decoded and validated
def _finite_scalars(what: str, **values: float) -> None:
    for name, v in values.items():
        if not math.isfinite(v):
            raise DecodeError(f"{what}.{name}: non-finite value {v}")


def _check_joint_state(m) -> None:
    finite_vector(m.q_rad, 6, "JointState.q_rad")
    for name in ("qd_rad_s", "q_cmd_rad"):  # optional (a bridge may not send them), else (6,) finite
        if len(getattr(m, name)):
            finite_vector(getattr(m, name), 6, f"JointState.{name}")
    _finite_scalars("JointState", gripper_m=m.gripper_m, sim_time_s=m.sim_time_s)


def _check_joint_command(m) -> None:
    finite_vector(m.q_rad, 6, "JointCommand.q_rad")
    _finite_scalars(JointCommand, gripper_m=m.gripper_m)


POLICY_STEP_LIMIT_MAX_RAD = 0.5
"""The largest ``PolicyTarget.step_limit_rad`` accepted (a policy's is 0.1: action scale 0.05 x clip 2)."""


def _check_policy_target(m) -> None:
    """Exactly one of ``q_rad`` (an absolute target) and ``correction_rad`` (a correction on the nominal law's
    step, with its step limit in (0, POLICY_STEP_LIMIT_MAX_RAD]) holds 6 finite values."""
    if len(m.correction_rad) == 0:
        finite_vector(m.q_rad, 6, "PolicyTarget.q_rad")
        return
    if len(m.q_rad) or len(m.residual_rad):
        raise DecodeError("PolicyTarget: a correction (correction_rad) or a target (q_rad, residual_rad), not both")
    finite_vector(m.correction_rad, 6, "PolicyTarget.correction_rad")
    limit = m.step_limit_rad
    if not (math.isfinite(limit) and 0.0 < limit <= POLICY_STEP_LIMIT_MAX_RAD):
        raise DecodeError(f"PolicyTarget.step_limit_rad must be in (0, {POLICY_STEP_LIMIT_MAX_RAD}] with a "
                          f"correction, got {limit}")


def _check_critic(m) -> None:
    v = finite_vector([m.body, m.tool], 2, "Critic")
    if np.any(v < 0) or np.any(v > 1):
        raise DecodeError(f"Critic values must be in [0, 1], got {v.tolist()}")
    if m.unknown and not np.all(v == 1.0):
        raise DecodeError(f"Critic: an unknown critic reports body = tool = 1.0, got {v.tolist()}")


def _check_depth(m) -> None:
    depth_image(m)
    _finite_scalars(DepthFrame, fx=m.fx, fy=m.fy, cx=m.cx, cy=m.cy, depth_scale_m=m.depth_scale_m)


def _check_voxels(m) -> None:
    dims = tuple(int(d) for d in m.dims)
    if dims != VOXEL_DIMS:
        raise DecodeError(f"VoxelGrid: dims {list(dims)[:8]} are not the workspace grid {list(VOXEL_DIMS)} "
                          "(VOXEL_DIMS)")
    voxel_array(m)
    finite_vector(m.origin_m, 3, "VoxelGrid.origin_m")
    if not (math.isfinite(m.voxel_m) and m.voxel_m > 0):
        raise DecodeError(f"VoxelGrid.voxel_m must be > 0, got {m.voxel_m}")


def latent_values(m) -> np.ndarray:
    """Latent -> (n,) float32, 1 <= n <= ``LATENT_MAX_VALUES``, all finite."""
    a = np.asarray(m.values, dtype=np.float32)
    if not 1 <= a.size <= LATENT_MAX_VALUES:
        raise DecodeError(f"Latent: {a.size} values, expected 1 .. {LATENT_MAX_VALUES} (LATENT_MAX_VALUES)")
    if not np.all(np.isfinite(a)):
        raise DecodeError("Latent: non-finite value")
    return a


def obstacles_message(obstacles, sim_time_s: float = 0.0):
    """The sim's obstacles now (``scenario.Obstacle`` with ``position`` the current centre) -> ``Obstacles``
    (header left to :func:`stamp`)."""
    msg = Obstacles(sim_time_s=float(sim_time_s))
    for ob in obstacles:
        m = msg.obstacles.add(shape=ob.shape, yaw_rad=float(ob.yaw))
        m.size_m.extend(float(v) for v in ob.size)
        m.position_m.extend(float(v) for v in ob.position)
        m.velocity_m_s.extend(float(v) for v in ob.velocity)
    return msg


OBSTACLE_STREAM_MAX_M = 100.0  # |centre| bound on sim/obstacles: a moving obstacle may leave the scenario bounds


@guarded(Obstacles, DecodeError)
def obstacles_from_message(m) -> tuple:
    """``Obstacles`` -> tuple of ``scenario.Obstacle`` (``position``: the centre now). Shape, size and speed are
    checked as a scenario's; the centre only for finiteness and :data:`OBSTACLE_STREAM_MAX_M`, since a moving
    obstacle may have left the bounds a scenario starts within (``SimWorld.current_obstacles``)."""
    from cobotguard.scenario import Obstacle, ScenarioError

    if len(m.obstacles) > SCENARIO_MAX_OBSTACLES:
        raise DecodeError(f"Obstacles: {len(m.obstacles)} obstacles, at most {SCENARIO_MAX_OBSTACLES} "
                          "(SCENARIO_MAX_OBSTACLES)")
    _finite_scalars("Obstacles", sim_time_s=m.sim_time_s)
    out = []
    for i, o in enumerate(m.obstacles):
        where = f"Obstacles.obstacles[{i}]"
        p = finite_vector(o.position_m, 3, f"{where}.position_m")
        if float(np.max(np.abs(p))) > OBSTACLE_STREAM_MAX_M:
            raise DecodeError(f"{where}.position_m: {p.tolist()} is more than {OBSTACLE_STREAM_MAX_M} m from the base")
        v = finite_vector(o.velocity_m_s, 3, f"{where}.velocity_m_s")
        _finite_scalars(where, yaw_rad=o.yaw_rad)
        try:  # shape, size and speed as a scenario's, at the base; then the centre now
            ob = Obstacle(str(o.shape), tuple(float(s) for s in o.size_m), (0.0, 0.0, 0.0), tuple(v.tolist()),
                          float(o.yaw_rad))
        except ScenarioError as exc:
            raise DecodeError(f"{where}: {exc}") from None
        object.__setattr__(ob, "position", tuple(p.tolist()))
        out.append(ob)
    return tuple(out)


# stream key (Keys attribute) -> (message class, validator of the decoded message); a validator raises only
# DecodeError (guarded), whatever the message holds.
_STREAM_CHECKS = {
    attr: (cls, guarded(cls.DESCRIPTOR.name, DecodeError)(check))
    for attr, cls, check in (
        ("joint_state", JointState, _check_joint_state),
        ("joint_command", JointCommand, _check_joint_command),
        ("policy_target", PolicyTarget, _check_policy_target),
        ("critic", Critic, _check_critic),
        ("depth", DepthFrame, _check_depth),
        ("voxels", VoxelGrid, _check_voxels),
        ("occupancy", VoxelGrid, _check_voxels),
        ("latent", Latent, latent_values),
        ("sim_obstacles", Obstacles, obstacles_from_message),
    )
}


def decode_stream(attr: str, payload: bytes):
    """The one decoding path of the protobuf stream on key ``attr`` (``"joint_state"``, ``"depth"``, ...):
    size limit, parse, and the checks every consumer relies on (shapes, finiteness, ranges, the limits of
    ``keys``). Returns the message, or raises :class:`DecodeError` and nothing else."""
    cls, check = _STREAM_CHECKS[attr]
    msg = decode(cls, payload, attr)
    check(msg)
    return msg
