"""Scenario files: what the MuJoCo sim and ``cobotguard eval`` run (YAML or JSON, one object).

Format (units: m, s, rad; frame: ``base``, origin at the robot base on the table top, z up)::

    name: crossing_0.2                 # required
    duration: 6.0                      # required, s
    mode: engage                       # engage | protective (default engage)
    tool: {size: [sx, sy, sz], offset: [ox, oy, oz]}   # tool box in the TCP frame (default Tool())
    robot: {q0: [6 joint angles]}      # rad (default: the robot table's home pose)
    goal_path:                         # required
      waypoints: [[x, y, z], ...]      # >= 1, each inside the robot table's goal box
      rpy: [r, p, y]                   # TCP orientation, default DEFAULT_RPY (tool z pointing down)
      speed: 0.25                      # m/s along the polyline from t = 0, then hold at the last waypoint
    obstacles:                         # default []
      - shape: box | cylinder
        size: [x, y, z] | [radius, height]   # box: full extents; cylinder: radius and height
        position: [x, y, z]            # centre at t = 0
        velocity: [vx, vy, vz]         # m/s, constant (default 0)
        yaw: 0.0                       # rad about z (boxes; default 0)
    success: {position_tol: 0.01}      # m, TCP distance to the final target at the end
    randomize:                         # per-seed trial variation, all default 0 (uniform +-)
      obstacle_position: 0.02          # m, each obstacle's x and y
      obstacle_speed: 0.1              # fraction of each moving obstacle's speed
      goal_position: 0.01              # m, one offset (x, y, z) for the whole goal path

Obstacles are 2.5D vertical extrusions (Section III-A): boxes rotate about z only, cylinders stand
upright. Left/right in scenario names are seen from behind the robot looking along +x: left = +y.
Unknown fields are errors, so a typo never silently falls back to a default. Bounds: at most
``SCENARIO_MAX_OBSTACLES`` obstacles and ``GOAL_PATH_MAX_WAYPOINTS`` waypoints (``interface.keys``), obstacle
sizes in (0, ``OBSTACLE_SIZE_MAX_M``], centres within +-``OBSTACLE_POSITION_MAX_M`` of the base.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from cobotguard.interface.commands import DEFAULT_RPY, MODES, Tool, tool_range_error
from cobotguard.interface.keys import GOAL_PATH_MAX_WAYPOINTS, SCENARIO_MAX_OBSTACLES
from cobotguard.interface.payload import brief, guarded, load_json
from cobotguard.robot.table import INDY7

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
SHAPES = ("box", "cylinder")
OBSTACLE_SPEED_MAX_M_S = 2.0
# An obstacle is something in the cell: a box the size of the cell spawned over the arm makes MuJoCo's
# contact solver fling the arm (a 1e6 m box: q0 at -27 rad after one step).
OBSTACLE_SIZE_MAX_M = 2.0
OBSTACLE_POSITION_MAX_M = 3.0
DURATION_MAX_S = 600.0


class ScenarioError(ValueError):
    """An invalid scenario; the message names the file (if any) and the field."""


def _num(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(f"{where}: expected a number, got {brief(v)}")
    if isinstance(v, int) and abs(v) > 1e300:  # math.isfinite would raise OverflowError
        raise ScenarioError(f"{where}: value too large for a float")
    if not math.isfinite(v):
        raise ScenarioError(f"{where}: non-finite value {v!r}")
    return float(v)


def _vec(v, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise ScenarioError(f"{where}: expected a list of {n} numbers, got {brief(v)}")
    return tuple(_num(x, f"{where}[{i}]") for i, x in enumerate(v))


def _obj(v, where: str, allowed: set[str], required: set[str] = frozenset()) -> dict:  # type: ignore[assignment]
    if not isinstance(v, dict):
        raise ScenarioError(f"{where}: expected a mapping, got {type(v).__name__}")
    unknown = set(v) - allowed
    if unknown:
        raise ScenarioError(f"{where}: unknown field(s) {sorted(unknown)}; allowed {sorted(allowed)}")
    missing = required - set(v)
    if missing:
        raise ScenarioError(f"{where}: missing field(s) {sorted(missing)}")
    return v


def _in_goal_box(p, where: str) -> None:
    lo, hi = INDY7.goal_lower_m, INDY7.goal_upper_m
    for i, axis in enumerate("xyz"):
        if not lo[i] <= p[i] <= hi[i]:
            raise ScenarioError(f"{where}: {axis}={p[i]:.3f} m is outside the goal box [{lo[i]:.2f}, {hi[i]:.2f}] m")


@dataclass(frozen=True)
class Obstacle:
    """A kinematic obstacle: ``shape`` box (``size`` = full extents (3,)) or cylinder (``size`` = (radius,
    height)); ``position`` = centre at t = 0 [m], ``velocity`` [m/s] constant, ``yaw`` [rad] about z."""

    shape: str
    size: tuple[float, ...]
    position: tuple[float, float, float]
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ScenarioError(f"obstacle shape {self.shape!r} unknown; expected one of {list(SHAPES)}")
        n = 3 if self.shape == "box" else 2
        if len(self.size) != n or not all(math.isfinite(s) and 0 < s <= OBSTACLE_SIZE_MAX_M for s in self.size):
            raise ScenarioError(f"{self.shape} size must be {n} numbers in (0, {OBSTACLE_SIZE_MAX_M}] m "
                                f"(OBSTACLE_SIZE_MAX_M), got {list(self.size)}")
        if not all(math.isfinite(x) and abs(x) <= OBSTACLE_POSITION_MAX_M for x in self.position):
            raise ScenarioError(f"obstacle position must be within +-{OBSTACLE_POSITION_MAX_M} m of the base "
                                f"(OBSTACLE_POSITION_MAX_M), got {list(self.position)}")
        if float(np.linalg.norm(self.velocity)) > OBSTACLE_SPEED_MAX_M_S:
            raise ScenarioError(f"obstacle speed {np.linalg.norm(self.velocity):.2f} m/s > {OBSTACLE_SPEED_MAX_M_S}")

    def position_at(self, t_s: float) -> np.ndarray:
        """Centre (3,) [m] at time ``t_s`` (constant velocity from ``position``)."""
        return np.asarray(self.position) + np.asarray(self.velocity) * float(t_s)

    @property
    def half_extents_m(self) -> np.ndarray:
        """(3,) half sizes of the bounding box in the obstacle frame (cylinder: r, r, h/2)."""
        if self.shape == "box":
            return np.asarray(self.size) / 2.0
        r, h = self.size
        return np.array([r, r, h / 2.0])

    @property
    def moving(self) -> bool:
        return any(v != 0.0 for v in self.velocity)

    def to_dict(self) -> dict:
        return {"shape": self.shape, "size": list(self.size), "position": list(self.position),
                "velocity": list(self.velocity), "yaw": self.yaw}


@dataclass(frozen=True)
class GoalPath:
    """TCP goal moving along ``waypoints`` (N, 3) [m] at ``speed_m_s`` from t = 0, then holding the last.
    ``rpy`` [rad] is constant along the path."""

    waypoints: tuple[tuple[float, float, float], ...]
    rpy: tuple[float, float, float] = DEFAULT_RPY
    speed_m_s: float = 0.25

    def __post_init__(self) -> None:
        if not 1 <= len(self.waypoints) <= GOAL_PATH_MAX_WAYPOINTS:
            raise ScenarioError(f"goal_path.waypoints: need 1 .. {GOAL_PATH_MAX_WAYPOINTS} waypoints "
                                f"(GOAL_PATH_MAX_WAYPOINTS), got {len(self.waypoints)}")
        if not (math.isfinite(self.speed_m_s) and self.speed_m_s > 0):
            raise ScenarioError(f"goal_path.speed must be > 0 m/s, got {self.speed_m_s}")

    @property
    def _cumlen(self) -> np.ndarray:
        w = np.asarray(self.waypoints, dtype=float)
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=1))])

    @property
    def length_m(self) -> float:
        return float(self._cumlen[-1])

    @property
    def travel_time_s(self) -> float:
        return self.length_m / self.speed_m_s

    def target_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,) [m], rpy (3,) [rad]) of the goal at time ``t_s`` (arc length s = speed * t)."""
        w = np.asarray(self.waypoints, dtype=float)
        cum = self._cumlen
        s = min(max(float(t_s), 0.0) * self.speed_m_s, cum[-1])
        i = int(np.searchsorted(cum, s, side="right")) - 1
        if i >= len(w) - 1:
            return w[-1].copy(), np.asarray(self.rpy, dtype=float)
        seg = cum[i + 1] - cum[i]
        a = 0.0 if seg <= 0 else (s - cum[i]) / seg
        return w[i] + a * (w[i + 1] - w[i]), np.asarray(self.rpy, dtype=float)

    def final_target(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.waypoints[-1], dtype=float), np.asarray(self.rpy, dtype=float)

    def to_dict(self) -> dict:
        return {"waypoints": [list(p) for p in self.waypoints], "rpy": list(self.rpy), "speed": self.speed_m_s}


@dataclass(frozen=True)
class Randomize:
    """Per-seed variation (uniform in +-value): ``obstacle_position_m`` (x, y of each obstacle),
    ``obstacle_speed_frac`` (relative speed of moving obstacles), ``goal_position_m`` (one x, y, z offset
    of the whole goal path, clipped to the goal box)."""

    obstacle_position_m: float = 0.0
    obstacle_speed_frac: float = 0.0
    goal_position_m: float = 0.0

    def __post_init__(self) -> None:
        for name, v, hi in (("obstacle_position", self.obstacle_position_m, 0.2),
                            ("obstacle_speed", self.obstacle_speed_frac, 0.9),
                            ("goal_position", self.goal_position_m, 0.1)):
            if not (math.isfinite(v) and 0.0 <= v <= hi):
                raise ScenarioError(f"randomize.{name} must be in [0, {hi}], got {v}")

    def to_dict(self) -> dict:
        return {"obstacle_position": self.obstacle_position_m, "obstacle_speed": self.obstacle_speed_frac,
                "goal_position": self.goal_position_m}


@dataclass(frozen=True)
class Scenario:
    """One validated scenario (see the module docstring for the file format)."""

    name: str
    duration_s: float
    goal_path: GoalPath
    mode: str = "engage"
    tool: Tool = field(default_factory=Tool)
    q0_rad: tuple[float, ...] = INDY7.q_home_rad
    obstacles: tuple[Obstacle, ...] = ()
    position_tol_m: float = 0.01
    randomize: Randomize = field(default_factory=Randomize)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and 0 < self.duration_s <= DURATION_MAX_S):
            raise ScenarioError(f"duration must be in (0, {DURATION_MAX_S}] s, got {self.duration_s}")
        if self.mode not in MODES:
            raise ScenarioError(f"mode {self.mode!r} unknown; expected one of {list(MODES)}")
        q = np.asarray(self.q0_rad, dtype=float)
        if q.shape != (INDY7.dof,):
            raise ScenarioError(f"robot.q0 must hold {INDY7.dof} joint angles, got {len(q)}")
        if np.any(q < INDY7.lower_rad) or np.any(q > INDY7.upper_rad):
            raise ScenarioError(f"robot.q0 {q.round(3).tolist()} is outside the joint limits")
        if not (math.isfinite(self.position_tol_m) and 0 < self.position_tol_m <= 0.2):
            raise ScenarioError(f"success.position_tol must be in (0, 0.2] m, got {self.position_tol_m}")
        for i, p in enumerate(self.goal_path.waypoints):
            _in_goal_box(p, f"goal_path.waypoints[{i}]")
        _check_obstacle_count(len(self.obstacles), "obstacles")

    def randomized(self, seed: int) -> Scenario:
        """This scenario with the ``randomize`` jitter drawn from ``seed`` applied (same seed, same trial).
        The result has no ``randomize`` left, so it is not jittered twice."""
        r = self.randomize
        rng = np.random.default_rng(seed)
        obstacles = []
        for ob in self.obstacles:
            dxy = rng.uniform(-r.obstacle_position_m, r.obstacle_position_m, size=2)
            scale = 1.0 + rng.uniform(-r.obstacle_speed_frac, r.obstacle_speed_frac)
            pos = (float(ob.position[0] + dxy[0]), float(ob.position[1] + dxy[1]), ob.position[2])
            obstacles.append(replace(ob, position=pos, velocity=tuple(float(v * scale) for v in ob.velocity)))
        off = rng.uniform(-r.goal_position_m, r.goal_position_m, size=3)
        lo, hi = np.asarray(INDY7.goal_lower_m), np.asarray(INDY7.goal_upper_m)
        wps = tuple(tuple(np.clip(np.asarray(p) + off, lo, hi).tolist()) for p in self.goal_path.waypoints)
        return replace(self, obstacles=tuple(obstacles), goal_path=replace(self.goal_path, waypoints=wps),
                       randomize=Randomize())

    def to_dict(self) -> dict:
        """The file format (``parse_scenario(s.to_dict()) == s``), e.g. to send it on ``sim/scenario``."""
        return {
            "name": self.name, "duration": self.duration_s, "mode": self.mode, "tool": asdict(self.tool),
            "robot": {"q0": list(self.q0_rad)}, "goal_path": self.goal_path.to_dict(),
            "obstacles": [o.to_dict() for o in self.obstacles], "success": {"position_tol": self.position_tol_m},
            "randomize": self.randomize.to_dict(),
        }


def parse_obstacle(obj, where: str = "obstacle") -> Obstacle:
    o = _obj(obj, where, {"shape", "size", "position", "velocity", "yaw"}, {"shape", "size", "position"})
    shape = o["shape"]
    if shape not in SHAPES:
        raise ScenarioError(f"{where}.shape: unknown shape {shape!r}; expected one of {list(SHAPES)}")
    n = 3 if shape == "box" else 2
    size = _vec(o["size"], n, f"{where}.size ({'[x, y, z]' if n == 3 else '[radius, height]'})")
    try:
        return Obstacle(shape, size, _vec(o["position"], 3, f"{where}.position"),  # type: ignore[arg-type]
                        _vec(o.get("velocity", [0, 0, 0]), 3, f"{where}.velocity"),  # type: ignore[arg-type]
                        _num(o.get("yaw", 0.0), f"{where}.yaw"))
    except ScenarioError as exc:
        if str(exc).startswith(where):
            raise
        raise ScenarioError(f"{where}: {exc}") from None


def _check_obstacle_count(n: int, where: str) -> None:
    if n > SCENARIO_MAX_OBSTACLES:
        raise ScenarioError(f"{where}: {n} obstacles, over the limit of {SCENARIO_MAX_OBSTACLES} per scenario "
                            "(SCENARIO_MAX_OBSTACLES)")


def parse_obstacles(items, where: str = "obstacles") -> tuple[Obstacle, ...]:
    if not isinstance(items, list):
        raise ScenarioError(f"{where}: expected a list, got {type(items).__name__}")
    _check_obstacle_count(len(items), where)  # before parsing any of them
    return tuple(parse_obstacle(o, f"{where}[{i}]") for i, o in enumerate(items))


def _tool(obj) -> Tool:
    t = _obj(obj, "tool", {"size", "offset"}, {"size"})
    size = _vec(t["size"], 3, "tool.size")
    offset = _vec(t.get("offset", [0, 0, size[2] / 2]), 3, "tool.offset")  # default: the box starts at the flange
    reason = tool_range_error(size, offset)
    if reason:
        raise ScenarioError(f"tool.size/offset: {reason}")
    return Tool(size, offset)  # type: ignore[arg-type]


@guarded("scenario", ScenarioError)
def parse_scenario(obj) -> Scenario:
    """A scenario mapping (the file format) -> :class:`Scenario`, or :class:`ScenarioError` with the field."""
    top = {"name", "duration", "mode", "tool", "robot", "goal_path", "obstacles", "success", "randomize"}
    s = _obj(obj, "scenario", top, {"name", "duration", "goal_path"})
    if not isinstance(s["name"], str) or not s["name"]:
        raise ScenarioError(f"name: expected a non-empty string, got {brief(s['name'])}")
    g = _obj(s["goal_path"], "goal_path", {"waypoints", "rpy", "speed"}, {"waypoints"})
    if not isinstance(g["waypoints"], list) or not g["waypoints"]:
        raise ScenarioError("goal_path.waypoints: expected a non-empty list of [x, y, z]")
    if len(g["waypoints"]) > GOAL_PATH_MAX_WAYPOINTS:  # before parsing any of them
        raise ScenarioError(f"goal_path.waypoints: {len(g['waypoints'])} waypoints, over the limit of "
                            f"{GOAL_PATH_MAX_WAYPOINTS} (GOAL_PATH_MAX_WAYPOINTS)")
    wps = tuple(_vec(p, 3, f"goal_path.waypoints[{i}]") for i, p in enumerate(g["waypoints"]))
    speed = _num(g.get("speed", 0.25), "goal_path.speed")
    if speed <= 0:
        raise ScenarioError(f"goal_path.speed: must be > 0 m/s, got {speed}")
    path = GoalPath(wps, _vec(g.get("rpy", list(DEFAULT_RPY)), 3, "goal_path.rpy"), speed)  # type: ignore[arg-type]
    robot = _obj(s.get("robot", {}), "robot", {"q0"})
    q0 = _vec(robot.get("q0", list(INDY7.q_home_rad)), INDY7.dof, "robot.q0")
    success = _obj(s.get("success", {}), "success", {"position_tol"})
    rnd = _obj(s.get("randomize", {}), "randomize", {"obstacle_position", "obstacle_speed", "goal_position"})
    randomize = Randomize(*(_num(rnd.get(k, 0.0), f"randomize.{k}")
                            for k in ("obstacle_position", "obstacle_speed", "goal_position")))
    mode = s.get("mode", "engage")
    if not isinstance(mode, str) or mode not in MODES:
        raise ScenarioError(f"mode: unknown mode {brief(mode)}; expected one of {list(MODES)}")
    return Scenario(
        name=s["name"],
        duration_s=_num(s["duration"], "duration"),
        goal_path=path,
        mode=mode,
        tool=_tool(s["tool"]) if "tool" in s else Tool(),
        q0_rad=q0,
        obstacles=parse_obstacles(s.get("obstacles", [])),
        position_tol_m=_num(success.get("position_tol", 0.01), "success.position_tol"),
        randomize=randomize,
    )


@guarded("scenario", ScenarioError)
def parse_scenario_payload(payload: bytes | str, seed: int = 0) -> tuple[tuple[Obstacle, ...] | None,
                                                                        Scenario | None]:
    """A ``sim/scenario`` payload -> (obstacles, None) for ``{"obstacles": [...]}``, else (None, the scenario
    with its ``randomize`` jitter for ``seed`` applied). Size limit first; :class:`ScenarioError`, nothing else."""
    obj = load_json(payload, "scenario", ScenarioError)
    if isinstance(obj, dict) and set(obj) == {"obstacles"}:
        return parse_obstacles(obj["obstacles"]), None
    return None, parse_scenario(obj).randomized(seed)


def _resolve(path_or_name: str | Path) -> Path:
    p = Path(path_or_name)
    if p.suffix in (".yaml", ".yml", ".json") or p.exists():
        return p
    return SCENARIO_DIR / f"{p.name}.yaml"


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Load a scenario file (YAML or JSON), or a packaged one by bare name (``"crossing_0.2"``)."""
    import yaml

    path = _resolve(path_or_name)
    if not path.exists():
        raise ScenarioError(f"{path}: no such scenario file (packaged: {', '.join(list_scenarios())})")
    try:
        text = path.read_text()
        obj = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise ScenarioError(f"{path}: unreadable ({exc})") from None
    try:
        return parse_scenario(obj)
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None


def list_scenarios() -> list[str]:
    """Names of the packaged scenarios (``shared/cobotguard/scenarios/*.yaml``)."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def random_upright_obstacles(n: int, rng: np.random.Generator) -> tuple[Obstacle, ...]:
    """``n`` upright boxes and cylinders on the table inside the workspace (footprints: circles of radius 3-6 cm,
    at least 6 cm apart; heights 15-35 cm): the scenes of bench/hull_timing.py, bench/suite.py's scalability part
    and the learned SDF's training data (``cobotguard train sdf``)."""
    out: list[tuple[Obstacle, float]] = []
    for _ in range(100_000):
        if len(out) == n:
            return tuple(o for o, _ in out)
        h = rng.uniform(0.15, 0.35)
        p = (rng.uniform(0.3, 0.75), rng.uniform(-0.42, 0.42), h / 2)
        r = rng.uniform(0.03, 0.06)
        if any(np.hypot(p[0] - o.position[0], p[1] - o.position[1]) < r + ro + 0.06 for o, ro in out):
            continue
        if rng.random() < 0.5:  # a box inside the circle: sides r sqrt(2) at most
            ob = Obstacle("box", (1.4 * r, rng.uniform(0.7, 1.4) * r, h), p, yaw=float(rng.uniform(-0.8, 0.8)))
        else:
            ob = Obstacle("cylinder", (r, h), p)
        out.append((ob, r))
    raise RuntimeError(f"could not place {n} obstacles")
