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

import time

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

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
        ("data", "bytes", False),  # nx*ny*nz uint8 (C order, x slowest); occupancy in [0, 255]
    ],
    "Latent": [("header", "Header", False), ("values", "float", True)],
    "Critic": [
        ("header", "Header", False),
        ("body", "double", False),  # V_C_body in [0, 1]
        ("tool", "double", False),  # V_C_tool in [0, 1]
    ],
    "PolicyTarget": [
        ("header", "Header", False),
        ("q_rad", "double", True),  # (6,) q_t + a_t, the policy's joint target
        ("residual_rad", "double", True),  # (6,) a_t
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


def decode(cls, payload: bytes):
    """Parse ``payload`` as ``cls``; raise :class:`DecodeError` with a reason instead of protobuf's errors."""
    msg = cls()
    try:
        msg.ParseFromString(payload)
    except Exception as exc:  # protobuf raises DecodeError / RuntimeWarning subclasses
        raise DecodeError(f"undecodable {cls.DESCRIPTOR.name}: {exc}") from None
    return msg


def finite_vector(values, n: int, what: str) -> np.ndarray:
    """Repeated field -> (n,) float64 array, or :class:`DecodeError` if the shape is wrong or values not finite."""
    a = np.asarray(values, dtype=np.float64)
    if a.shape != (n,):
        raise DecodeError(f"{what}: expected {n} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise DecodeError(f"{what}: non-finite value in {a.tolist()}")
    return a


def depth_image(frame) -> np.ndarray:
    """DepthFrame -> (height, width) float32 depth in metres (0 = no return), checking the size."""
    w, h = int(frame.width), int(frame.height)
    if w <= 0 or h <= 0 or len(frame.data) != 2 * w * h:
        raise DecodeError(f"DepthFrame: {len(frame.data)} bytes for {w}x{h} uint16")
    raw = np.frombuffer(frame.data, dtype="<u2").reshape(h, w)
    return raw.astype(np.float32) * np.float32(frame.depth_scale_m)


def voxel_array(grid) -> np.ndarray:
    """VoxelGrid -> (nx, ny, nz) uint8, checking the size."""
    dims = tuple(int(d) for d in grid.dims)
    if len(dims) != 3 or int(np.prod(dims)) != len(grid.data) or min(dims) <= 0:
        raise DecodeError(f"VoxelGrid: {len(grid.data)} bytes for dims {dims}")
    return np.frombuffer(grid.data, dtype=np.uint8).reshape(dims)
