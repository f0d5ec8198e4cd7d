"""The one robot table: Neuromeka Indy7 + our two-finger gripper + table + fixed depth camera.

Every number here is a published fact (``docs/robot.md``) or a documented choice of ours. The URDF
(``gen.py`` -> ``assets/indy7.urdf``), the MJCF (``assets/indy7.xml``), the numpy kinematics
(``kinematics.py``) and the torch kinematics of the training simulator all derive from this module, so
they cannot drift; tests pin all of them to each other and to the published TCP checks.

Frames: ``base`` is the robot base on the table top (z up, x forward). Every revolute joint turns about
its local z axis. URDF ``rpy`` convention (fixed-axis roll-pitch-yaw, R = Rz(yaw) Ry(pitch) Rx(roll)).
Units: metres, radians, kilograms, seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

PI = math.pi


def _deg(x: float) -> float:
    return x * PI / 180.0


@dataclass(frozen=True)
class Primitive:
    """A collision/visual primitive in its link's frame.

    ``kind``: ``cylinder`` / ``capsule`` (``radius_m``, ``length_m`` along the primitive's local z; for a
    capsule ``length_m`` is the distance between the two hemisphere centres), ``sphere`` (``radius_m``),
    or ``box`` (``extents_m`` full sizes).
    """

    kind: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius_m: float = 0.0
    length_m: float = 0.0
    extents_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.kind not in ("cylinder", "capsule", "sphere", "box"):
            raise ValueError(f"unknown primitive kind {self.kind!r}")


@dataclass(frozen=True)
class Joint:
    """A revolute joint (about its local z) from ``parent`` to ``child`` with the published limits."""

    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    lower_rad: float
    upper_rad: float
    vmax_rad_s: float
    effort_nm: float


@dataclass(frozen=True)
class Link:
    name: str
    mass_kg: float
    primitives: tuple[Primitive, ...]


@dataclass(frozen=True)
class Gripper:
    """Our simple parallel gripper mounted on the ``tcp`` frame (z along the approach direction).

    A palm box and two fingers on slide joints along the tcp y axis (0 = closed, ``stroke_m`` = open).
    """

    palm_extents_m: tuple[float, float, float] = (0.05, 0.11, 0.03)
    palm_center_m: tuple[float, float, float] = (0.0, 0.0, 0.015)
    finger_extents_m: tuple[float, float, float] = (0.02, 0.012, 0.05)
    finger_z_m: float = 0.055  # finger pad centre along tcp z
    finger_gap_m: float = 0.006  # half-gap between pads when closed
    stroke_m: float = 0.04
    mass_kg: float = 0.6

    def bounds_m(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Axis-aligned box (lower, upper) in the tcp frame around the palm and the fully open fingers."""
        px, py, pz = (e / 2 for e in self.palm_extents_m)
        cx, cy, cz = self.palm_center_m
        fx, fy, fz = (e / 2 for e in self.finger_extents_m)
        y_finger = self.finger_gap_m + fy + self.stroke_m + fy  # outer face of an open finger
        lower = (min(cx - px, -fx), min(cy - py, -y_finger), min(cz - pz, self.finger_z_m - fz))
        upper = (max(cx + px, fx), max(cy + py, y_finger), max(cz + pz, self.finger_z_m + fz))
        return lower, upper


@dataclass(frozen=True)
class ToolRange:
    """The tool regions the learned models are trained on and the interface accepts (Section III-C-3: a box
    attached to the TCP, randomized per episode). A tool region contains the gripper, as a real one does,
    grown by up to ``grow_side_m`` on each side across the approach axis, ``grow_back_m`` behind the flange
    and ``grow_ahead_m`` beyond the fingertips (a held part or a longer tool). A tool outside this range is
    refused with the range named, never run out of the trained distribution."""

    grow_side_m: float = 0.08
    grow_back_m: float = 0.02
    grow_ahead_m: float = 0.15

    def box_limits_m(self, gripper: Gripper) -> tuple[tuple[tuple[float, float], ...], tuple[tuple[float, float], ...]]:
        """Per axis, the allowed (min, max) of the box's lower corner and of its upper corner [m, tcp frame]."""
        g_lo, g_hi = gripper.bounds_m()
        grow_lo = (self.grow_side_m, self.grow_side_m, self.grow_back_m)
        grow_hi = (self.grow_side_m, self.grow_side_m, self.grow_ahead_m)
        lower = tuple((g - d, g) for g, d in zip(g_lo, grow_lo))
        upper = tuple((g, g + d) for g, d in zip(g_hi, grow_hi))
        return lower, upper

    def check(self, size_m, offset_m, gripper: Gripper) -> str | None:
        """None if the tool box (full ``size_m``, centre ``offset_m``, tcp frame) is in range, else why not."""
        lower_lim, upper_lim = self.box_limits_m(gripper)
        for i, axis in enumerate("xyz"):
            lo = offset_m[i] - size_m[i] / 2
            hi = offset_m[i] + size_m[i] / 2
            (a, b), (c, d) = lower_lim[i], upper_lim[i]
            if not (a - 1e-9 <= lo <= b + 1e-9 and c - 1e-9 <= hi <= d + 1e-9):
                return (f"the tool box spans {axis} [{lo:.3f}, {hi:.3f}] m in the TCP frame; the trained range is "
                        f"lower {axis} in [{a:.3f}, {b:.3f}] and upper {axis} in [{c:.3f}, {d:.3f}] m (it must "
                        "contain the gripper and extend at most "
                        f"{self.grow_side_m} m sideways, {self.grow_back_m} m back, {self.grow_ahead_m} m ahead)")
        return None


@dataclass(frozen=True)
class Camera:
    """The fixed depth camera (D435-like) on the side of the table, in the base frame.

    Optical convention: the camera looks along its +z, x right, y down (OpenCV). ``hfov/vfov`` are the
    D435 depth field of view; 424x240 is one of the D435's native depth modes (16:9, like its FOV).
    """

    position_m: tuple[float, float, float] = (0.55, -1.15, 0.75)
    look_at_m: tuple[float, float, float] = (0.5, 0.0, 0.2)
    width_px: int = 424
    height_px: int = 240
    hfov_deg: float = 87.0
    vfov_deg: float = 58.0
    min_range_m: float = 0.3
    max_range_m: float = 3.0

    @property
    def fx(self) -> float:
        return (self.width_px / 2.0) / math.tan(_deg(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        return (self.height_px / 2.0) / math.tan(_deg(self.vfov_deg) / 2.0)

    @property
    def cx(self) -> float:
        return (self.width_px - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height_px - 1) / 2.0

    def R_base_cam(self) -> np.ndarray:
        """Rotation (3, 3) whose columns are the optical x (right), y (down), z (forward) axes in base."""
        p = np.asarray(self.position_m)
        z = np.asarray(self.look_at_m) - p
        z = z / np.linalg.norm(z)
        x = np.cross(z, np.array([0.0, 0.0, 1.0]))
        x = x / np.linalg.norm(x)
        y = np.cross(z, x)
        return np.stack([x, y, z], axis=1)


@dataclass(frozen=True)
class Workspace:
    """The perception workspace (Section IV-A: 0.6 x 1.0 x 0.6 m, 0.05 m voxels -> 12 x 20 x 12)."""

    lower_m: tuple[float, float, float] = (0.2, -0.5, 0.0)
    upper_m: tuple[float, float, float] = (0.8, 0.5, 0.6)
    voxel_m: float = 0.05

    @property
    def dims(self) -> tuple[int, int, int]:
        return tuple(int(round((u - lo) / self.voxel_m)) for lo, u in zip(self.lower_m, self.upper_m))  # type: ignore[return-value]


@dataclass(frozen=True)
class TableTop:
    """The table the robot stands on; its top surface is the base frame's z = 0."""

    lower_m: tuple[float, float, float] = (-0.45, -0.9, -0.04)
    upper_m: tuple[float, float, float] = (1.1, 0.9, 0.0)


@dataclass(frozen=True)
class RobotTable:
    name: str
    joints: tuple[Joint, ...]
    links: tuple[Link, ...]
    tcp_parent: str
    tcp_xyz: tuple[float, float, float]
    q_home_rad: tuple[float, ...]
    gripper: Gripper = field(default_factory=Gripper)
    tool_range: ToolRange = field(default_factory=ToolRange)
    camera: Camera = field(default_factory=Camera)
    workspace: Workspace = field(default_factory=Workspace)
    table: TableTop = field(default_factory=TableTop)
    # Goals are accepted inside this box (base frame) and only if IK reaches them; it contains the
    # perception workspace with a margin and stays above the table.
    goal_lower_m: tuple[float, float, float] = (-0.2, -0.75, 0.02)
    goal_upper_m: tuple[float, float, float] = (0.95, 0.75, 1.0)
    # Table I of the paper, defined only here: the safety filter enforces the two speed limits before the robot;
    # the training sim's cost indicators and the MuJoCo sim's ground truth test all three.
    joint_speed_fraction: float = 0.8  # |qdot_i| <= 0.8 * vmax_i
    tcp_speed_max_m_s: float = 0.5  # EE (TCP) speed
    tool_margin_m: float = 0.025  # tool-region cost: scene ESDF at a tool-box corner below half a 0.05 m voxel
    joint_limit_margin_rad: float = _deg(1.0)

    @property
    def dof(self) -> int:
        return len(self.joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def lower_rad(self) -> np.ndarray:
        return np.array([j.lower_rad for j in self.joints])

    @property
    def upper_rad(self) -> np.ndarray:
        return np.array([j.upper_rad for j in self.joints])

    @property
    def vmax_rad_s(self) -> np.ndarray:
        return np.array([j.vmax_rad_s for j in self.joints])

    def link(self, name: str) -> Link:
        for lk in self.links:
            if lk.name == name:
                return lk
        raise KeyError(name)


def _indy7() -> RobotTable:
    a175, a215 = _deg(175.0), _deg(215.0)
    v150, v180 = _deg(150.0), _deg(180.0)
    h = PI / 2
    joints = (
        Joint("joint0", "link0", "link1", (0.0, 0.0, 0.0775), (0.0, 0.0, 0.0), -a175, a175, v150, 431.97),
        Joint("joint1", "link1", "link2", (0.0, -0.109, 0.222), (h, h, 0.0), -a175, a175, v150, 431.97),
        Joint("joint2", "link2", "link3", (-0.45, 0.0, -0.0305), (0.0, 0.0, 0.0), -a175, a175, v150, 197.23),
        Joint("joint3", "link3", "link4", (-0.267, 0.0, -0.075), (-h, 0.0, h), -a175, a175, v180, 79.79),
        Joint("joint4", "link4", "link5", (0.0, -0.114, 0.083), (h, h, 0.0), -a175, a175, v180, 79.79),
        Joint("joint5", "link5", "link6", (-0.168, 0.0, 0.069), (-h, 0.0, h), -a215, a215, v180, 79.79),
    )
    P = Primitive
    links = (
        Link("link0", 1.670, (P("cylinder", (0.0, 0.0, 0.0385), radius_m=0.11, length_m=0.077),)),
        Link(
            "link1",
            11.444,
            (
                P("cylinder", (0.0, 0.0, 0.075), radius_m=0.075, length_m=0.15),
                P("capsule", (0.0, 0.0, 0.225), (h, 0.0, 0.0), radius_m=0.075, length_m=0.09),
            ),
        ),
        Link("link2", 5.848, (P("capsule", (-0.21, 0.0, 0.075), (0.0, h, 0.0), radius_m=0.075, length_m=0.35),)),
        Link(
            "link3",
            2.682,
            (
                P("cylinder", (0.0, 0.0, 0.0), radius_m=0.05, length_m=0.05),
                P("capsule", (-0.15, 0.0, -0.075), (0.0, h, 0.0), radius_m=0.05, length_m=0.18),
            ),
        ),
        Link("link4", 2.130, (P("cylinder", (0.0, -0.04, 0.08), (h, 0.0, 0.0), radius_m=0.05, length_m=0.15),)),
        Link("link5", 2.224, (P("cylinder", (-0.06, 0.0, 0.07), (0.0, h, 0.0), radius_m=0.05, length_m=0.2),)),
        Link("link6", 0.383, (P("cylinder", (0.0, 0.0, 0.03), radius_m=0.05, length_m=0.06),)),
    )
    return RobotTable(
        name="indy7",
        joints=joints,
        links=links,
        tcp_parent="link6",
        tcp_xyz=(0.0, 0.0, 0.06),
        q_home_rad=(0.0, 0.0, -h, 0.0, -h, 0.0),
    )


INDY7: RobotTable = _indy7()

# Published checks (docs/robot.md), used by tests of every kinematics implementation.
TCP_CHECKS: tuple[tuple[tuple[float, ...], tuple[float, float, float]], ...] = (
    ((0.0,) * 6, (0.0, -0.1865, 1.3275)),
    (INDY7.q_home_rad, (0.350, -0.1865, 0.5215)),
)
