"""The IK service's pure core: nominal differential IK, policy switching, safety filter, hold logic.

One call per 50 Hz tick: ``IkCore.step(TickInputs) -> TickOutput``. No Zenoh, no clocks of its own
(time comes in the inputs), so it is tested with scripted inputs and reused by ``cobotguard eval``.

Control law (paper Section I-B, Fig. 2):
- the goal is approached along a straight Cartesian line at ``cartesian_speed_m_s`` (and a bounded
  angular speed): each tick an intermediate pose is solved by iterative DLS IK seeded with the previous
  command, converging to sub-millimetre at the goal;
- when a policy target and a critic value are fresh: critic V = max(V_body, V_tool) (Eq. 3) below
  ``critic_threshold`` (0.8) -> the policy target seeds the iterative IK; otherwise the policy target is
  passed through (reactive avoidance);
- every command passes the :class:`SafetyFilter`; stale joint state (> ``stale_ticks`` periods) or a stop
  command -> hold (the last safe command is repeated: a controlled stop of a position-controlled arm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cobotguard.control.kinematics import ArmKinematics
from cobotguard.control.safety import FilterReport, SafetyFilter, SafetyLimits
from cobotguard.geometry import make_T, matrix_to_rpy, rotation_error, rpy_to_matrix
from cobotguard.interface.commands import Goal
from cobotguard.robot.table import INDY7, RobotTable


@dataclass(frozen=True)
class IkConfig:
    rate_hz: float = 50.0
    cartesian_speed_m_s: float = 0.25  # nominal approach speed (Table I limit is 0.5)
    angular_speed_rad_s: float = 1.0
    critic_threshold: float = 0.8  # paper Section I-B
    stale_ticks: int = 2  # hold when no joint state for more than this many periods
    lost_after_s: float = 1.0  # then report the joint state as lost (an error) after this long
    policy_stale_ticks: int = 3
    resync_error_rad: float = 0.15  # re-seed from the measurement if the arm is this far from the command
    reach_tol_m: float = 1e-3  # a goal whose best IK solution misses by more is unreachable
    reach_tol_rad: float = 1e-2
    solve_iters: int = 30

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 1000.0:
            raise ValueError(f"rate_hz must be in [1, 1000], got {self.rate_hz}")
        if not 0.0 < self.cartesian_speed_m_s <= INDY7.tcp_speed_max_m_s:
            raise ValueError(f"cartesian_speed_m_s must be in (0, {INDY7.tcp_speed_max_m_s}] (Table I)")
        if not 0.0 < self.critic_threshold < 1.0:
            raise ValueError("critic_threshold must be in (0, 1)")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class TickInputs:
    now_s: float
    q_meas_rad: np.ndarray | None  # (6,) latest joint state, None if none received yet
    q_meas_stamp_s: float | None  # when it was received
    policy_q_rad: np.ndarray | None = None  # (6,) latest policy target
    policy_stamp_s: float | None = None
    critic: tuple[float, float] | None = None  # (V_body, V_tool)
    critic_stamp_s: float | None = None


@dataclass(frozen=True)
class TickOutput:
    q_cmd_rad: np.ndarray | None  # (6,) safe command to publish, None before the first joint state
    controller: str  # "ik" | "policy" | "hold"
    report: FilterReport = field(default_factory=FilterReport)
    events: tuple[tuple[str, str, str], ...] = ()  # (level, kind, message)


class IkCore:
    def __init__(self, cfg: IkConfig = IkConfig(), robot: RobotTable = INDY7, kin: ArmKinematics | None = None):
        self.cfg = cfg
        self.robot = robot
        self.kin = kin or ArmKinematics(robot=robot)
        self.filter = SafetyFilter(SafetyLimits.from_robot(robot, cfg.dt_s), self.kin.tcp_position)
        self.goal: Goal | None = None
        self._T_goal: np.ndarray | None = None
        self.stopped = False
        self.q_cmd: np.ndarray | None = None
        self.controller = "hold"
        self._stale = True
        self._stale_since: float | None = None

    # ----------------------------------------------------------------------------------- commands
    def check_goal(self, goal: Goal, q_seed: np.ndarray | None) -> str | None:
        """None if the goal is reachable, else the reason it is not (best of several IK seeds)."""
        T = make_T(rpy_to_matrix(goal.rpy), goal.position)
        seeds = [np.asarray(self.robot.q_home_rad)]
        if q_seed is not None:
            seeds.insert(0, np.asarray(q_seed))
        rng = np.random.default_rng(0)
        seeds += [rng.uniform(self.kin.lower, self.kin.upper) * 0.6 for _ in range(3)]
        r = self.kin.solve_global(seeds, T, max_iters=100, wrap=True)
        if not r.converged(self.cfg.reach_tol_m, self.cfg.reach_tol_rad):
            return (
                f"goal: position {[round(float(v), 3) for v in goal.position]} "
                f"rpy {[round(float(v), 3) for v in goal.rpy]} is "
                f"unreachable (best IK miss {r.position_error_m * 1000:.1f} mm, {r.rotation_error_rad:.3f} rad)"
            )
        return None

    def set_goal(self, goal: Goal) -> None:
        self.goal = goal
        self._T_goal = make_T(rpy_to_matrix(goal.rpy), goal.position)
        self.stopped = False

    def stop(self) -> None:
        self.stopped = True

    # ------------------------------------------------------------------------------------- tick
    def step(self, inp: TickInputs) -> TickOutput:
        cfg = self.cfg
        events: list[tuple[str, str, str]] = []
        fresh = inp.q_meas_rad is not None and inp.q_meas_stamp_s is not None and (
            inp.now_s - inp.q_meas_stamp_s <= cfg.stale_ticks * cfg.dt_s + 1e-6
        )
        if not fresh:
            if not self._stale and self.q_cmd is not None:
                events.append(("warn", "stale_joint_state", "no joint state for > 2 ticks: holding"))
                self._stale_since = inp.now_s
            elif self._stale and self._stale_since is not None and inp.now_s - self._stale_since > cfg.lost_after_s:
                events.append(("error", "joint_state_lost", f"no joint state for > {cfg.lost_after_s:.0f} s: "
                               "holding (is the sim / robot bridge running?)"))
                self._stale_since = None
            self._stale = True
            self.controller = "hold"
            return TickOutput(None if self.q_cmd is None else self.q_cmd.copy(), "hold", FilterReport(), tuple(events))
        q_meas = np.asarray(inp.q_meas_rad, dtype=float)
        if self.q_cmd is None or float(np.abs(q_meas - self.q_cmd).max()) > cfg.resync_error_rad:
            if self.q_cmd is not None:
                events.append(("warn", "resync", "command re-seeded from the measured joints"))
            self.q_cmd = q_meas.copy()
        if self._stale:
            self._stale = False
            events.append(("info", "joint_state_fresh", "joint state fresh: control active"))
        if self.stopped or self._T_goal is None:
            self.controller = "hold"
            return TickOutput(self.q_cmd.copy(), "hold", FilterReport(), tuple(events))

        T_step = self._intermediate_target(self.q_cmd)
        policy_fresh = (
            inp.policy_q_rad is not None
            and inp.critic is not None
            and inp.policy_stamp_s is not None
            and inp.critic_stamp_s is not None
            and inp.now_s - inp.policy_stamp_s <= cfg.policy_stale_ticks * cfg.dt_s
            and inp.now_s - inp.critic_stamp_s <= cfg.policy_stale_ticks * cfg.dt_s
        )
        if policy_fresh and max(inp.critic) >= cfg.critic_threshold:  # type: ignore[arg-type]
            controller, q_req = "policy", np.asarray(inp.policy_q_rad, dtype=float)
        else:
            seed = np.asarray(inp.policy_q_rad, dtype=float) if policy_fresh else self.q_cmd
            controller = "ik"
            q_req = self.kin.solve(seed, T_step, max_iters=cfg.solve_iters).q_rad
        q_safe, report = self.filter.apply(self.q_cmd, q_req)
        self.q_cmd = q_safe
        self.controller = controller
        return TickOutput(q_safe.copy(), controller, report, tuple(events))

    def _intermediate_target(self, q_ref: np.ndarray) -> np.ndarray:
        """Pose one tick along the straight line from FK(q_ref) to the goal, speed-limited."""
        assert self._T_goal is not None
        cfg = self.cfg
        T = self.kin.fk(q_ref)
        dp = self._T_goal[:3, 3] - T[:3, 3]
        n = float(np.linalg.norm(dp))
        step = cfg.cartesian_speed_m_s * cfg.dt_s
        p = self._T_goal[:3, 3] if n <= step else T[:3, 3] + dp * (step / n)
        w = rotation_error(self._T_goal[:3, :3], T[:3, :3])
        a = float(np.linalg.norm(w))
        a_step = cfg.angular_speed_rad_s * cfg.dt_s
        if a <= a_step:
            R = self._T_goal[:3, :3]
        else:
            R = _exp_so3(w * (a_step / a)) @ T[:3, :3]
        return make_T(R, p)

    # ----------------------------------------------------------------------------------- status
    def tcp(self, q_rad: np.ndarray) -> dict:
        T = self.kin.fk(q_rad)
        return {"position": T[:3, 3].tolist(), "rpy": matrix_to_rpy(T[:3, :3]).tolist()}


def _exp_so3(w: np.ndarray) -> np.ndarray:
    a = float(np.linalg.norm(w))
    if a < 1e-12:
        return np.eye(3)
    k = w / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K)
