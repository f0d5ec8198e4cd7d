"""Every Zenoh key expression of cobotguard, in one place (``docs/interface.md`` is generated from it).

All keys live under ``cobotguard/<robot>/``; ``<robot>`` defaults to ``indy7`` (env ``COBOTGUARD_ROBOT``).
Services import :class:`Keys`; nobody spells a key string elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_ROBOT = "indy7"

# Nominal rates (Hz) of the streams; services take their own configurable rates, these are defaults.
RATE_JOINT_STATE_HZ = 50.0
RATE_CONTROL_HZ = 50.0
RATE_DEPTH_HZ = 15.0

# (attribute, relative key, kind, encoding, producer, description). kind: stream | command | query | event | token
TABLE: tuple[tuple[str, str, str, str, str, str], ...] = (
    ("joint_state", "state/joints", "stream", "JointState", "sim / bridge", "measured joints, 50 Hz"),
    ("depth", "sensor/depth", "stream", "DepthFrame", "sim / bridge", "depth frames, >= 15 Hz"),
    ("joint_command", "control/joint_command", "stream", "JointCommand", "ik", "safe joint targets, 50 Hz"),
    ("command_state", "state/command", "stream", "json", "ik", "accepted goal/mode/tool/stop (on change + 2 Hz)"),
    ("voxels", "perception/voxels", "stream", "VoxelGrid", "perception", "measured occupancy input grid"),
    ("occupancy", "perception/occupancy", "stream", "VoxelGrid", "perception", "predicted collidable occupancy"),
    ("latent", "perception/latent", "stream", "Latent", "perception", "encoder latent for the policy"),
    ("critic", "perception/critic", "stream", "Critic", "perception", "safety critic (body, tool)"),
    ("policy_target", "policy/target", "stream", "PolicyTarget", "policy", "policy joint target, 50 Hz"),
    ("goal", "cmd/goal", "command", "json", "any client", '{"position": [x,y,z], "rpy": [r,p,y]}'),
    ("mode", "cmd/mode", "command", "json", "any client", '{"mode": "engage" | "protective"}'),
    ("tool", "cmd/tool", "command", "json", "any client", '{"size": [sx,sy,sz], "offset": [ox,oy,oz]}'),
    ("stop", "cmd/stop", "command", "json", "any client", "{} controlled stop, holds until the next goal"),
    ("scenario", "sim/scenario", "command", "json", "any client", "sim only: scenario or {\"obstacles\": [...]}"),
    ("status", "status", "query", "json", "ik", "system status"),
    ("sim_status", "sim/status", "query", "json", "sim", "sim time, obstacles, collision counts"),
    ("recorder_start", "recorder/start", "query", "json", "recorder", 'start MCAP recording {"key_expr", "name", ...}'),
    ("recorder_stop", "recorder/stop", "query", "json", "recorder", "stop recording, finish the file (index)"),
    ("recorder_status", "recorder/status", "query", "json", "recorder", "recording?, files, messages per key"),
    ("events", "events", "event", "json", "every service", "errors and notable events"),
    ("alive", "alive", "token", "-", "every service", "liveliness tokens alive/<service>"),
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
    rows = ["| key | kind | encoding | producer | what |", "|---|---|---|---|---|"]
    for _attr, rel, kind, enc, producer, desc in TABLE:
        key = k.key(rel) + ("/<service>" if kind == "token" else "")
        cell = desc.replace("|", "\\|")
        rows.append(f"| `{key}` | {kind} | {enc} | {producer} | {cell} |")
    return "\n".join(rows) + "\n"
