"""What the ground-truth baselines (``apf``, ``mppi``) check before they answer a tick: one definition, so that
both hold the arm on the same inputs (docs/baselines.md).

A baseline holds (no answer) without a ground-truth sample, with one older than its ``max_age_s``, with a
non-finite obstacle, without a goal, or with a goal outside the robot table's goal box.
"""

from __future__ import annotations

import numpy as np

from cobotguard.control.observation import Observation
from cobotguard.geometry import make_T, rpy_to_matrix
from cobotguard.interface.commands import Goal
from cobotguard.robot.table import RobotTable
from cobotguard.scenario import Obstacle


def fresh_obstacles(obs: Observation, max_age_s: float) -> tuple[Obstacle, ...] | None:
    """The ground-truth obstacles of ``obs`` (as they are now), or None: none arrived, too old, one not finite,
    or no goal to go to."""
    gt = obs.input("ground_truth")
    if gt is None or gt.age_s(obs.now_s) > max_age_s or obs.command.goal is None:
        return None
    obstacles = tuple(gt.value)
    return obstacles if all(finite(ob) for ob in obstacles) else None


def finite(ob: Obstacle) -> bool:
    return bool(np.all(np.isfinite(ob.position)) and np.all(np.isfinite(ob.size)) and np.isfinite(ob.yaw)
                and np.all(np.isfinite(ob.velocity)))


def goal_pose(goal: Goal, robot: RobotTable) -> np.ndarray | None:
    """``T_base_goal`` (4, 4), or None for a non-finite goal or one outside the robot table's goal box."""
    p, rpy = np.asarray(goal.position, dtype=float), np.asarray(goal.rpy, dtype=float)
    lo, hi = np.asarray(robot.goal_lower_m), np.asarray(robot.goal_upper_m)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(rpy)) and np.all((lo <= p) & (p <= hi))):
        return None
    return make_T(rpy_to_matrix(rpy), p)


class GroundTruthBaseline:
    """The shell the ground-truth baselines share: their registry attributes (``needs``, ``requires_policy``),
    the checks above and a per-goal cache of the goal pose (:meth:`goal_value` turns it into what the subclass
    computes with)."""

    needs: frozenset[str] = frozenset({"ground_truth"})
    requires_policy = False

    def __init__(self, robot: RobotTable):
        self.robot = robot
        self._goal: Goal | None = None
        self._goal_value = None

    def goal_value(self, T_goal: np.ndarray):
        """``T_base_goal`` (4, 4) -> the goal as the subclass uses it (default: itself)."""
        return T_goal

    def inputs(self, obs: Observation, max_age_s: float) -> tuple[tuple[Obstacle, ...], object] | None:
        """(obstacles now, the goal's :meth:`goal_value`), or None when the baseline must hold this tick."""
        obstacles = fresh_obstacles(obs, max_age_s)
        if obstacles is None:
            return None
        goal = obs.command.goal
        if goal != self._goal:
            T = goal_pose(goal, self.robot)
            self._goal, self._goal_value = goal, None if T is None else self.goal_value(T)
        return None if self._goal_value is None else (obstacles, self._goal_value)
