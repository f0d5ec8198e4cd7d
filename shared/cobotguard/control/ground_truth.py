"""What the obstacle baselines (``apf``, ``mppi``) check before they answer a tick: one definition, so that
both hold the arm on the same inputs (docs/baselines.md), whichever perception they read.

A baseline holds (no answer) without an obstacle sample, with one older than its ``max_age_s``, with a
non-finite obstacle, without a goal, or with a goal outside the robot table's goal box. Perception variants
(:data:`OBSTACLE_INPUTS`): ``ground_truth`` (the sim's obstacles, privileged), ``hull`` (tracked convex hulls
from the depth frames, :mod:`cobotguard.perception.tracking`) or ``sdf`` (tracked learned fields of the same
clusters, :mod:`cobotguard.perception.sdf`); the last two are also held on a frame that could not be used, and
moved along their Kalman velocity from the frame's time to now.
"""

from __future__ import annotations

import numpy as np

from cobotguard.control.observation import Observation
from cobotguard.geometry import make_T, rpy_to_matrix
from cobotguard.interface.commands import Goal
from cobotguard.perception.hull import HullObstacle
from cobotguard.perception.sdf import SdfObstacle
from cobotguard.robot.table import RobotTable
from cobotguard.scenario import Obstacle

OBSTACLE_INPUTS = ("ground_truth", "hull", "sdf")  # the perception inputs an obstacle baseline can read


def fresh_obstacles(obs: Observation, max_age_s: float) -> tuple[Obstacle, ...] | None:
    """The ground-truth obstacles of ``obs`` (as they are now), or None: none arrived, too old, one not finite,
    or no goal to go to."""
    gt = obs.input("ground_truth")
    if gt is None or gt.age_s(obs.now_s) > max_age_s or obs.command.goal is None:
        return None
    obstacles = tuple(gt.value)
    return obstacles if all(finite(ob) for ob in obstacles) else None


def fresh_tracked(obs: Observation, max_age_s: float, key: str = "hull"
                  ) -> tuple[HullObstacle, ...] | tuple[SdfObstacle, ...] | None:
    """The tracked obstacles of input ``key`` (``hull``: hulls, ``sdf``: learned fields) moved to now along their
    velocity, or None: none arrived, the newest frame could not be used, it is older than ``max_age_s``, one is
    not finite, or no goal to go to."""
    h = obs.input(key)
    if h is None or not h.value.ok or h.age_s(obs.now_s) > max_age_s or obs.command.goal is None:
        return None
    if not all(ob.finite() for ob in h.value.obstacles):
        return None
    return tuple(ob.moved(obs.now_s - ob.stamp_s) for ob in h.value.obstacles)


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
    """The shell the obstacle baselines share: their registry attributes (``needs``: the one perception input
    they read, ``requires_policy``), the checks above and a per-goal cache of the goal pose (:meth:`goal_value`
    turns it into what the subclass computes with)."""

    requires_policy = False

    def __init__(self, robot: RobotTable, perception: str = "ground_truth"):
        if perception not in OBSTACLE_INPUTS:
            raise ValueError(f"perception {perception!r} unknown; known: {list(OBSTACLE_INPUTS)}")
        self.robot, self.perception = robot, perception
        self.needs: frozenset[str] = frozenset({perception})
        self._goal: Goal | None = None
        self._goal_value = None

    def goal_value(self, T_goal: np.ndarray):
        """``T_base_goal`` (4, 4) -> the goal as the subclass uses it (default: itself)."""
        return T_goal

    def inputs(self, obs: Observation, max_age_s: float, hull_max_age_s: float | None = None
               ) -> tuple[tuple[Obstacle | HullObstacle | SdfObstacle, ...], object] | None:
        """(obstacles now, the goal's :meth:`goal_value`), or None when the baseline must hold this tick;
        ``hull_max_age_s``: the age limit of a hull frame (default ``max_age_s``)."""
        if self.perception in ("hull", "sdf"):
            obstacles = fresh_tracked(obs, max_age_s if hull_max_age_s is None else hull_max_age_s, self.perception)
        else:
            obstacles = fresh_obstacles(obs, max_age_s)
        if obstacles is None:
            return None
        goal = obs.command.goal
        if goal != self._goal:
            T = goal_pose(goal, self.robot)
            self._goal, self._goal_value = goal, None if T is None else self.goal_value(T)
        return None if self._goal_value is None else (obstacles, self._goal_value)
