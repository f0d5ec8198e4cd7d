"""JSON commands (any Zenoh client can operate the system) and their validation.

Every parser takes raw bytes and returns a frozen value or raises :class:`CommandError` with a reason
a user can act on, and nothing else: the payload size is checked first (``keys.PAYLOAD_MAX_BYTES``) and
whatever a hostile payload makes Python raise becomes a :class:`CommandError` (``interface.payload``).
Nothing downstream sees an unvalidated command. Reachability of a goal is checked by
the IK service (it needs the kinematics); everything that can be checked from the message alone is here.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

from cobotguard.interface.keys import EVENT_MESSAGE_MAX_CHARS
from cobotguard.interface.payload import brief, guarded, json_object
from cobotguard.robot.table import INDY7, RobotTable

MODES = ("engage", "protective")


class CommandError(ValueError):
    """A rejected command; ``str(err)`` is the reason published on ``events`` and kept in ``last_error``."""


def _load(payload: bytes | str, what: str, attr: str | None = None) -> dict:
    """The JSON object of a command on key ``attr`` (default: the key named ``what``), size-checked first."""
    return json_object(payload, attr or what, CommandError, what)


def _vec(obj: dict, field: str, n: int, what: str, default=None) -> tuple[float, ...]:
    if field not in obj:
        if default is not None:
            return tuple(default)
        raise CommandError(f"{what}: missing field {field!r}")
    v = obj[field]
    if not isinstance(v, list) or len(v) != n:
        raise CommandError(f"{what}: {field!r} must be a list of {n} numbers, got {brief(v)}")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise CommandError(f"{what}: {field!r} must hold numbers, got {brief(x)}")
        if isinstance(x, int) and abs(x) > 1e300:  # a 4000-digit integer: math.isfinite raises OverflowError
            raise CommandError(f"{what}: {field!r} has a value too large for a float")
        if not math.isfinite(x):
            raise CommandError(f"{what}: {field!r} has a non-finite value {x!r}")
        out.append(float(x))
    return tuple(out)


@dataclass(frozen=True)
class Goal:
    """TCP target in the base frame: ``position`` [m], ``rpy`` [rad] (URDF convention)."""

    position: tuple[float, float, float]
    rpy: tuple[float, float, float]

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Tool:
    """Tool box in the TCP frame: full ``size`` [m] and centre ``offset`` [m]."""

    size: tuple[float, float, float] = (0.08, 0.14, 0.10)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.05)

    def to_json(self) -> dict:
        return asdict(self)


def tool_range_error(size, offset, robot: RobotTable = INDY7) -> str | None:
    """None if a tool box is inside the trained range (``RobotTable.tool_range``, the one definition the
    training distribution is drawn from), else the reason naming the range."""
    if any(s <= 0.0 for s in size):
        return f"each size must be > 0 m, got {list(size)}"
    return robot.tool_range.check(size, offset, robot.gripper)


# Default orientation = the home pose's: tool z down, yaw pi (keeps joint5 near 0, far from its +-215 deg limits).
DEFAULT_RPY = (math.pi, 0.0, math.pi)


@guarded("goal", CommandError)
def parse_goal(payload: bytes | str, robot: RobotTable = INDY7) -> Goal:
    obj = _load(payload, "goal")
    unknown = set(obj) - {"position", "rpy"}
    if unknown:
        raise CommandError(f"goal: unknown field(s) {sorted(unknown)}")
    pos = _vec(obj, "position", 3, "goal")
    rpy = _vec(obj, "rpy", 3, "goal", default=DEFAULT_RPY)
    lo, hi = robot.goal_lower_m, robot.goal_upper_m
    for i, axis in enumerate("xyz"):
        if not lo[i] <= pos[i] <= hi[i]:
            raise CommandError(
                f"goal: position {axis}={pos[i]:.3f} m is outside the workspace [{lo[i]:.2f}, {hi[i]:.2f}] m"
            )
    return Goal(pos, rpy)  # type: ignore[arg-type]


@guarded("mode", CommandError)
def parse_mode(payload: bytes | str) -> str:
    obj = _load(payload, "mode")
    mode = obj.get("mode")
    if not isinstance(mode, str) or mode not in MODES:
        raise CommandError(f"mode: unknown mode {brief(mode)}; expected one of {list(MODES)}")
    return mode


@guarded("tool", CommandError)
def parse_tool(payload: bytes | str) -> Tool:
    obj = _load(payload, "tool")
    unknown = set(obj) - {"size", "offset"}
    if unknown:
        raise CommandError(f"tool: unknown field(s) {sorted(unknown)}")
    size = _vec(obj, "size", 3, "tool")
    # Without an offset the box starts at the flange and extends along the approach axis.
    offset = _vec(obj, "offset", 3, "tool", default=(0.0, 0.0, size[2] / 2))
    reason = tool_range_error(size, offset)
    if reason:
        raise CommandError(f"tool: {reason}")
    return Tool(size, offset)  # type: ignore[arg-type]


@guarded("stop", CommandError)
def parse_stop(payload: bytes | str) -> None:
    if payload in (b"", ""):
        return None
    _load(payload, "stop")
    return None


@guarded("command_state", CommandError)
def command_state_json(payload: bytes | str) -> dict:
    """``state/command`` (ik's accepted goal/mode/tool/stop), validated like the commands themselves and
    normalised: ``{"goal": {"position": [3], "rpy": [3]} | None, "mode": str | None,
    "tool": {"size": [3], "offset": [3]} | None, "stopped": bool}`` (absent fields are None / False)."""
    obj = _load(payload, "command_state")
    goal = obj.get("goal")
    if goal is not None:
        g = parse_goal(json.dumps(goal))
        goal = {"position": list(g.position), "rpy": list(g.rpy)}
    mode = parse_mode(json.dumps({"mode": obj["mode"]})) if obj.get("mode") is not None else None
    tool = obj.get("tool")
    if tool is not None:
        t = parse_tool(json.dumps(tool))
        tool = {"size": list(t.size), "offset": list(t.offset)}
    stopped = obj.get("stopped", False)
    if not isinstance(stopped, bool):
        raise CommandError(f"command_state: 'stopped' must be true or false, got {brief(stopped)}")
    return {"goal": goal, "mode": mode, "tool": tool, "stopped": stopped}


def parse_command_state(payload: bytes | str) -> tuple[str | None, Tool | None]:
    """``state/command`` -> (mode, tool), each None when absent (what the sim follows)."""
    cs = command_state_json(payload)
    tool = cs["tool"]
    return cs["mode"], None if tool is None else Tool(tuple(tool["size"]), tuple(tool["offset"]))  # type: ignore[arg-type]


EVENT_LEVELS = ("info", "warn", "error")


@guarded("events", CommandError)
def parse_event(payload: bytes | str) -> dict:
    """An ``events`` message read from the bus, where any client may publish: ``level`` one of
    ``EVENT_LEVELS``; ``service``, ``kind``, ``message`` strings (the message cut to EVENT_MESSAGE_MAX_CHARS);
    ``stamp_ns`` an int64 >= 0; ``key`` a string and ``suppressed_before`` an int >= 0 where present.
    Other fields are passed on as they are. :class:`CommandError` otherwise."""
    ev = _load(payload, "events")
    if not isinstance(ev.get("level"), str) or ev["level"] not in EVENT_LEVELS:
        raise CommandError(f"events: level must be one of {list(EVENT_LEVELS)}, got {brief(ev.get('level'))}")
    for name in ("service", "kind", "message") + (("key",) if "key" in ev else ()):
        if not isinstance(ev.get(name), str):
            raise CommandError(f"events: {name!r} must be a string, got {brief(ev.get(name))}")
    for name, hi in (("stamp_ns", 2**63), ("suppressed_before", 2**63)):
        v = ev.get(name, 0)
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < hi:
            raise CommandError(f"events: {name!r} must be an integer >= 0, got {brief(v)}")
    ev.setdefault("stamp_ns", 0)
    ev["message"] = ev["message"][:EVENT_MESSAGE_MAX_CHARS]
    return ev


def event(service: str, level: str, kind: str, message: str, **extra) -> bytes:
    """An ``events`` message: ``{"service", "level" (info|warn|error), "kind", "message", "stamp_ns", ...}``;
    the message is cut to ``EVENT_MESSAGE_MAX_CHARS`` (it may quote hostile input)."""
    import time

    if len(message) > EVENT_MESSAGE_MAX_CHARS:
        message = message[: EVENT_MESSAGE_MAX_CHARS - 3] + "..."
    return json.dumps(
        {"service": service, "level": level, "kind": kind, "message": message, "stamp_ns": time.time_ns(), **extra}
    ).encode()
