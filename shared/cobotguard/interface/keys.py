"""Every Zenoh key expression of cobotguard, in one place (``docs/interface.md`` is generated from it).

All keys live under ``cobotguard/<robot>/``; ``<robot>`` defaults to ``indy7`` (env ``COBOTGUARD_ROBOT``).
Services import :class:`Keys`; nobody spells a key string elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass

from cobotguard.robot.table import INDY7

DEFAULT_ROBOT = "indy7"

# Nominal rates (Hz) of the streams; services take their own configurable rates, these are defaults.
RATE_JOINT_STATE_HZ = 50.0
RATE_CONTROL_HZ = 50.0
RATE_DEPTH_HZ = 15.0

# (attribute, relative key, kind, encoding, producer, consumers, description).
# kind: stream | command | query | event | token. producer / consumers: nodes of the process graph
# (``cobotguard.graph``, which tests/test_graph.py holds these two columns to), "any client", "every service";
# ", " lists, " / " alternatives. The recorder, which records every key, is not listed as a consumer.
TABLE: tuple[tuple[str, str, str, str, str, str, str], ...] = (
    ("joint_state", "state/joints", "stream", "JointState", "sim / indy7_bridge", "ik, perception, policy, dashboard",
     "measured joints, 50 Hz"),
    ("depth", "sensor/depth", "stream", "DepthFrame", "sim / fake_indy7 / realsense_bridge",
     "perception, ik, dashboard",
     "depth frames, >= 15 Hz"),
    ("joint_command", "control/joint_command", "stream", "JointCommand", "ik", "sim / indy7_bridge, dashboard",
     "safe joint targets, 50 Hz"),
    ("command_state", "state/command", "stream", "json", "ik", "sim, fake_indy7, perception, policy, dashboard",
     "accepted goal/mode/tool/stop (on change + 2 Hz)"),
    ("voxels", "perception/voxels", "stream", "VoxelGrid", "perception", "dashboard", "measured occupancy input grid"),
    ("occupancy", "perception/occupancy", "stream", "VoxelGrid", "perception", "dashboard, policy",
     "predicted collidable occupancy (an occupancy policy's input)"),
    ("latent", "perception/latent", "stream", "Latent", "perception", "policy", "encoder latent for the policy"),
    ("critic", "perception/critic", "stream", "Critic", "perception", "ik, dashboard",
     "safety critic (body, tool; unknown without depth)"),
    ("policy_target", "policy/target", "stream", "PolicyTarget", "policy", "ik, dashboard",
     "policy joint target, 50 Hz"),
    ("goal", "cmd/goal", "command", "json", "dashboard, any client", "ik, indy7_bridge",
     '{"position": [x,y,z], "rpy": [r,p,y]}'),
    ("mode", "cmd/mode", "command", "json", "dashboard, any client", "ik", '{"mode": "engage" | "protective"}'),
    ("tool", "cmd/tool", "command", "json", "dashboard, any client", "ik",
     '{"size": [sx,sy,sz], "offset": [ox,oy,oz]}'),
    ("stop", "cmd/stop", "command", "json", "dashboard, any client", "ik",
     "{} controlled stop, holds until the next goal"),
    ("scenario", "sim/scenario", "command", "json", "dashboard, any client", "sim, fake_indy7",
     "sim only: scenario or {\"obstacles\": [...]}"),
    ("status", "status", "query", "json", "ik", "dashboard, any client", "system status"),
    ("sim_status", "sim/status", "query", "json", "sim / fake_indy7", "dashboard, any client",
     "sim time, obstacles, collision counts"),
    ("sim_obstacles", "sim/obstacles", "stream", "Obstacles", "sim / fake_indy7", "ik",
     "sim only, privileged: the obstacles now (shape, size, centre, velocity, yaw), 50 Hz; for a baseline on "
     "ground truth"),
    ("bridge_status", "bridge/status", "query", "json", "indy7_bridge", "any client",
     "Indy7 bridge: state (idle / streaming / faulted), armed, fault, counts"),
    ("camera_status", "camera/bridge/status", "query", "json", "realsense_bridge", "any client",
     "RealSense bridge: state, source, depth mode, extrinsics, counts (frames, dropped, timeouts, restarts)"),
    ("recorder_start", "recorder/start", "query", "json", "recorder", "dashboard, any client",
     'start MCAP recording {"key_expr", "name", ...}'),
    ("recorder_stop", "recorder/stop", "query", "json", "recorder", "dashboard, any client",
     "stop recording, finish the file (index)"),
    ("recorder_status", "recorder/status", "query", "json", "recorder", "dashboard, any client",
     "recording?, files, messages per key"),
    ("events", "events", "event", "json", "every service", "ik, dashboard, any client",
     "errors and notable events"),
    ("alive", "alive", "token", "-", "every service", "ik, indy7_bridge, realsense_bridge, dashboard, any client",
     "liveliness tokens alive/<service>, held while the service works"),
)

# ---------------------------------------------------------------- limits (docs/interface.md, "Limits")
# What a service accepts from the bus. The payload size of a key is checked before anything is parsed
# (``interface.payload``); the counts when the payload is validated. Over a limit: refused, with a reason
# naming the limit. Each size is the largest valid message of its key plus headroom, so JSON commands stay
# three orders of magnitude below a depth frame.
DEPTH_MAX_WIDTH_PX = 1280  # the largest depth mode of the D435 (1280 x 720); the sim publishes 424 x 240
DEPTH_MAX_HEIGHT_PX = 720
VOXEL_DIMS: tuple[int, int, int] = INDY7.workspace.dims  # the one workspace grid (Section IV-A): 12 x 20 x 12
LATENT_MAX_VALUES = 1024  # no encoder is deployed yet; the paper's latent is far smaller
SCENARIO_MAX_OBSTACLES = 32  # the sim steps 32 mocap obstacles in ~1 ms of its 4 ms tick (512: 14 ms)
GOAL_PATH_MAX_WAYPOINTS = 256
EVENT_MESSAGE_MAX_CHARS = 1000  # an event's message is cut to this, so every event fits the events limit
_HEADROOM = 1024  # bytes for a protobuf message's header, scalars and short repeated fields

# TABLE attribute -> the most bytes of one payload on that key (a put, a query's payload or its reply).
PAYLOAD_MAX_BYTES: dict[str, int] = {
    "joint_state": 1024,
    "depth": 2 * DEPTH_MAX_WIDTH_PX * DEPTH_MAX_HEIGHT_PX + _HEADROOM,
    "joint_command": 1024,
    "command_state": 4096,
    "voxels": VOXEL_DIMS[0] * VOXEL_DIMS[1] * VOXEL_DIMS[2] + _HEADROOM,
    "occupancy": VOXEL_DIMS[0] * VOXEL_DIMS[1] * VOXEL_DIMS[2] + _HEADROOM,
    "latent": 4 * LATENT_MAX_VALUES + _HEADROOM,
    "critic": 1024,
    "policy_target": 1024,
    "goal": 1024,
    "mode": 1024,
    "tool": 1024,
    "stop": 1024,
    "scenario": 64 * 1024,
    "status": 64 * 1024,
    "sim_status": 64 * 1024,
    "sim_obstacles": SCENARIO_MAX_OBSTACLES * 128 + _HEADROOM,
    "bridge_status": 64 * 1024,
    "camera_status": 64 * 1024,
    "recorder_start": 64 * 1024,
    "recorder_stop": 64 * 1024,
    "recorder_status": 64 * 1024,
    "events": 16 * 1024,
}

# (limit, value, where it is enforced) for the docs; the payload sizes are listed per key.
COUNT_LIMITS: tuple[tuple[str, str, str], ...] = (
    ("depth frame size", f"<= {DEPTH_MAX_WIDTH_PX} x {DEPTH_MAX_HEIGHT_PX} px (uint16)", "`sensor/depth`"),
    ("voxel grid dims", f"== {' x '.join(map(str, VOXEL_DIMS))} (the robot table's workspace grid)",
     "`perception/voxels`, `perception/occupancy`"),
    ("latent length", f"1 .. {LATENT_MAX_VALUES} values", "`perception/latent`"),
    ("obstacles per scenario", f"<= {SCENARIO_MAX_OBSTACLES}", "`sim/scenario` (and scenario files), "
     "`sim/obstacles`"),
    ("waypoints per goal path", f"<= {GOAL_PATH_MAX_WAYPOINTS}", "`sim/scenario` (and scenario files)"),
    ("event message", f"<= {EVENT_MESSAGE_MAX_CHARS} characters (longer ones are cut)", "`events`"),
)


@dataclass(frozen=True)
class Keys:
    """Key expressions for one robot. ``Keys("indy7").joint_state == "cobotguard/indy7/state/joints"``."""

    robot: str = DEFAULT_ROBOT

    def __post_init__(self) -> None:
        if not self.robot or any(c in self.robot for c in "/*$?# "):
            raise ValueError(f"robot name {self.robot!r} must be a single key chunk")

    @property
    def prefix(self) -> str:
        return f"cobotguard/{self.robot}"

    def key(self, relative: str) -> str:
        return f"{self.prefix}/{relative}"

    def alive_token(self, service: str) -> str:
        return f"{self.prefix}/alive/{service}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/*"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    def __getattr__(self, name: str) -> str:
        for attr, rel, *_ in TABLE:
            if attr == name:
                return self.key(rel)
        raise AttributeError(name)


def markdown_table(robot: str = DEFAULT_ROBOT) -> str:
    k = Keys(robot)
    rows = ["| key | kind | encoding | producer | consumers | what |", "|---|---|---|---|---|---|"]
    for _attr, rel, kind, enc, producer, consumers, desc in TABLE:
        key = k.key(rel) + ("/<service>" if kind == "token" else "")
        cell = desc.replace("|", "\\|")
        rows.append(f"| `{key}` | {kind} | {enc} | {producer} | {consumers} | {cell} |")
    return "\n".join(rows) + "\n"


def attr_of(key: str) -> str | None:
    """The TABLE attribute of a full key (``cobotguard/<robot>/<relative>``, any robot), or None."""
    parts = key.split("/", 2)
    if len(parts) != 3 or parts[0] != "cobotguard":
        return None
    rel = parts[2]
    for attr, r, kind, *_ in TABLE:
        if rel == r or (kind == "token" and rel.startswith(r + "/")):
            return attr
    return None


def limits_markdown_table(robot: str = DEFAULT_ROBOT) -> str:
    """The limits of ``docs/interface.md``: the payload size of every key, then the counts."""
    k = Keys(robot)
    rows = ["| key | payload at most |", "|---|---|"]
    for attr, rel, *_ in TABLE:
        if attr in PAYLOAD_MAX_BYTES:
            rows.append(f"| `{k.key(rel)}` | {PAYLOAD_MAX_BYTES[attr]} bytes |")
    rows += ["", "| limit | value | on |", "|---|---|---|"]
    rows += [f"| {name} | {value} | {where} |" for name, value, where in COUNT_LIMITS]
    return "\n".join(rows) + "\n"
