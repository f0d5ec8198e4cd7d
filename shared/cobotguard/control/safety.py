"""The last line of defence before the robot: every joint command passes through :class:`SafetyFilter`.

Enforced per control tick (Table I limits; the robot table holds the numbers):
- joint positions inside the published limits minus a margin;
- joint speed <= 0.8 x the published limit: |q_t - q_{t-1}| <= 0.8 * qd_lim * dt, scaled uniformly so the
  direction of motion is kept;
- TCP speed <= 0.5 m/s: ||p(q_t) - p(q_{t-1})|| <= v_max * dt, by bisection on the same uniform scale
  (FK is nonlinear in the scale);
- a non-finite or wrong-shaped command is replaced by the previous one (hold).
The filter works on the *command stream* (q_{t-1} is the previous safe command), which is what a
position-controlled arm tracks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cobotguard.robot.table import INDY7, RobotTable

BISECTION_ITERS = 20  # halvings of the TCP-speed scale (resolution 1e-6 of the step)


@dataclass(frozen=True)
class SafetyLimits:
    lower_rad: np.ndarray  # (6,)
    upper_rad: np.ndarray  # (6,)
    joint_speed_max_rad_s: np.ndarray  # (6,)
    tcp_speed_max_m_s: float
    dt_s: float

    @staticmethod
    def from_robot(robot: RobotTable = INDY7, dt_s: float = 0.02) -> SafetyLimits:
        if dt_s <= 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        return SafetyLimits(
            lower_rad=robot.lower_rad + robot.joint_limit_margin_rad,
            upper_rad=robot.upper_rad - robot.joint_limit_margin_rad,
            joint_speed_max_rad_s=robot.joint_speed_fraction * robot.vmax_rad_s,
            tcp_speed_max_m_s=robot.tcp_speed_max_m_s,
            dt_s=dt_s,
        )


@dataclass(frozen=True)
class FilterReport:
    """What the filter changed this tick (all False = the command passed untouched)."""

    rejected: bool = False  # non-finite / wrong shape -> held
    position_clamped: bool = False
    joint_speed_scaled: bool = False
    tcp_speed_scaled: bool = False
    scale: float = 1.0


class SafetyFilter:
    def __init__(self, limits: SafetyLimits, tcp_position: Callable[[np.ndarray], np.ndarray]):
        self.limits = limits
        self._tcp = tcp_position

    def apply(self, q_prev_rad: np.ndarray, q_cmd_rad: np.ndarray) -> tuple[np.ndarray, FilterReport]:
        """(6,) previous safe command, (6,) requested command -> (6,) safe command and what was limited."""
        lim = self.limits
        q_prev = np.asarray(q_prev_rad, dtype=float)
        q = np.asarray(q_cmd_rad, dtype=float)
        if q.shape != q_prev.shape or not np.all(np.isfinite(q)):
            return q_prev.copy(), FilterReport(rejected=True, scale=0.0)
        q_clamped = np.clip(q, lim.lower_rad, lim.upper_rad)
        clamped = bool(np.any(q_clamped != q))
        dq = q_clamped - q_prev
        # Joint speed: the largest uniform scale s in [0, 1] with |s dq_i| <= vmax_i dt for all i.
        step_max = lim.joint_speed_max_rad_s * lim.dt_s
        with np.errstate(divide="ignore"):
            s_joint = float(np.min(np.where(np.abs(dq) > 0, step_max / np.abs(dq), np.inf)))
        s = min(1.0, s_joint)
        joint_scaled = s < 1.0
        # TCP speed: bisection on s so that ||p(q_prev + s dq) - p(q_prev)|| <= v dt.
        p0 = self._tcp(q_prev)
        dp_max = lim.tcp_speed_max_m_s * lim.dt_s

        def ok(scale: float) -> bool:
            return float(np.linalg.norm(self._tcp(q_prev + scale * dq) - p0)) <= dp_max

        tcp_scaled = False
        if not ok(s):
            tcp_scaled = True
            lo, hi = 0.0, s
            for _ in range(BISECTION_ITERS):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if ok(mid) else (lo, mid)
            s = lo
        q_safe = np.clip(q_prev + s * dq, lim.lower_rad, lim.upper_rad)
        return q_safe, FilterReport(False, clamped, joint_scaled, tcp_scaled, s)
