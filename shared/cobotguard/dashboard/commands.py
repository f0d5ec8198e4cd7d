"""GUI values -> the documented JSON commands, validated before they are published.

Each builder returns an :class:`Outgoing` (key attribute of :class:`~cobotguard.interface.keys.Keys` + JSON
payload) whose payload has passed the same parser the receiving service uses
(``cobotguard.interface.commands`` / ``cobotguard.scenario``), or raises :class:`CommandError` with the
reason shown on the page. What only the system can check (goal reachability) is reported back on ``events``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from cobotguard.interface.commands import CommandError, parse_goal, parse_mode, parse_stop, parse_tool
from cobotguard.robot.table import INDY7, RobotTable
from cobotguard.scenario import ScenarioError, load_scenario, parse_obstacles, parse_scenario

# GUI floats (0.30000000000000004) are rounded to 0.1 mm / 0.1 mrad: exact enough, readable on the bus.
DECIMALS = 4


@dataclass(frozen=True)
class Outgoing:
    """A command to publish: ``attr`` names the key (``Keys.goal`` ...), ``payload`` is JSON bytes."""

    attr: str
    payload: bytes

    @property
    def obj(self):
        return json.loads(self.payload)


def _r(values) -> list[float]:
    return [round(float(v), DECIMALS) + 0.0 for v in values]  # + 0.0 turns -0.0 into 0.0


def _dump(obj) -> bytes:
    return json.dumps(obj).encode()


def goal_command(position_m, rpy_rad) -> Outgoing:
    """TCP goal in base: position (3,) [m], URDF rpy (3,) [rad]. Rejects what is outside the goal box."""
    payload = _dump({"position": _r(position_m), "rpy": _r(rpy_rad)})
    parse_goal(payload)
    return Outgoing("goal", payload)


def mode_command(mode: str) -> Outgoing:
    payload = _dump({"mode": str(mode).strip().lower()})
    parse_mode(payload)
    return Outgoing("mode", payload)


def tool_command(size_m, offset_m) -> Outgoing:
    """Tool box in the TCP frame: full sizes (3,) [m], centre offset (3,) [m]."""
    payload = _dump({"size": _r(size_m), "offset": _r(offset_m)})
    parse_tool(payload)
    return Outgoing("tool", payload)


def stop_command() -> Outgoing:
    parse_stop(b"{}")
    return Outgoing("stop", b"{}")


def scenario_command(name_or_path: str) -> Outgoing:
    """A packaged scenario (``list_scenarios()``) or a file, validated and sent as JSON on ``sim/scenario``."""
    try:
        scenario = load_scenario(name_or_path)
        obj = scenario.to_dict()
        parse_scenario(obj)  # what the sim will parse
    except ScenarioError as exc:
        raise CommandError(f"scenario: {exc}") from None
    return Outgoing("scenario", _dump(obj))


def obstacles_command(obstacles: list[dict]) -> Outgoing:
    """Replace the sim's obstacles (``{"obstacles": [...]}``, the scenario format's obstacle entries)."""
    try:
        parse_obstacles(obstacles)
    except ScenarioError as exc:
        raise CommandError(f"obstacles: {exc}") from None
    return Outgoing("scenario", _dump({"obstacles": obstacles}))


def add_obstacle_command(current: list[dict], shape: str, size_m, position_m) -> Outgoing:
    """The current obstacles (``sim/status`` ``obstacles``, positions now) plus one static obstacle.

    ``size_m``: box full extents (3,), or cylinder (radius, height)."""
    size = _r(size_m)[: 3 if shape == "box" else 2]
    new = {"shape": shape, "size": size, "position": _r(position_m)}
    kept = [{k: ob[k] for k in ("shape", "size", "position", "velocity", "yaw") if k in ob} for ob in current]
    return obstacles_command([*kept, new])


def clear_obstacles_command() -> Outgoing:
    return obstacles_command([])


def recorder_start_command(name: str) -> Outgoing:
    """``recorder/start`` request (a queryable, not a put): validated with the recorder's own parser."""
    from cobotguard.record.control import parse_start

    payload = _dump({"name": name.strip()} if name.strip() else {})
    parse_start(payload, "cobotguard/**")
    return Outgoing("recorder_start", payload)


def recorder_stop_command() -> Outgoing:
    return Outgoing("recorder_stop", b"")


def tool_slider_ranges(robot: RobotTable = INDY7) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """Per axis (min, max) of the tool box's size and offset sliders, spanning the trained tool range
    (``RobotTable.tool_range``); combinations outside it are still refused by ``parse_tool`` with the reason."""
    lower, upper = robot.tool_range.box_limits_m(robot.gripper)
    size = [(round(u[0] - lo[1], 3), round(u[1] - lo[0], 3)) for lo, u in zip(lower, upper)]
    offset = [(round((lo[0] + u[0]) / 2, 3), round((lo[1] + u[1]) / 2, 3)) for lo, u in zip(lower, upper)]
    return size, offset
