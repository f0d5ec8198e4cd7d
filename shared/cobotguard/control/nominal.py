"""The nominal controller of the paper (Section I-B): differential IK toward the goal, with iterative
refinement to sub-millimetre precision. It is also the arbiter's *IK refiner* (Fig. 2): seeded with the
policy's target when the critic says the state is safe.

Law, per tick of ``dt_s``: an intermediate pose one step along the straight Cartesian line from FK(q_ref)
to the goal (at most ``cartesian_speed_m_s``, and ``angular_speed_rad_s`` along the geodesic), solved by
iterative damped-least-squares IK from a seed (the previous command, or the policy target). ``q_ref`` is
the previous *safe* command: what a position-controlled arm tracks. The training simulator's batched
torch controller must implement this same law (train-deploy parity).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cobotguard.control.observation import Observation
from cobotguard.geometry import make_T, rotation_error, rpy_to_matrix
from cobotguard.interface.commands import Goal
from cobotguard.robot.table import INDY7, RobotTable

if TYPE_CHECKING:  # Pinocchio is imported when a NominalIk is built: the config stays importable without it
    from cobotguard.control.kinematics import ArmKinematics


@dataclass(frozen=True)
class NominalConfig:
    cartesian_speed_m_s: float = 0.25  # approach speed along the line (the Table I limit is 0.5)
    angular_speed_rad_s: float = 1.0
    solve_iters: int = 30  # DLS iterations per tick (at most: a solve stops once within the tolerances)
    dls_damping: float = 1e-3  # lambda^2 = dls_damping + 1e-2 ||e||^2 (ArmKinematics.solve)
    dls_max_step_rad: float = 0.2  # largest joint change of one DLS iteration
    solve_tol_m: float = 1e-5  # a solve stops when within these of the intermediate pose
    solve_tol_rad: float = 1e-4
    reach_tol_m: float = 1e-3  # a goal whose best IK solution misses by more is unreachable
    reach_tol_rad: float = 1e-2

    def __post_init__(self) -> None:
        if not 0.0 < self.cartesian_speed_m_s <= INDY7.tcp_speed_max_m_s:
            raise ValueError(f"cartesian_speed_m_s must be in (0, {INDY7.tcp_speed_max_m_s}] (Table I)")
        if self.angular_speed_rad_s <= 0:
            raise ValueError("angular_speed_rad_s must be > 0")
        if self.solve_iters < 1:
            raise ValueError("solve_iters must be >= 1")


class NominalIk:
    """The law itself, on one goal. Not thread-safe (Pinocchio data): one instance per thread."""

    def __init__(self, cfg: NominalConfig, dt_s: float, kin: ArmKinematics | None = None,
                 robot: RobotTable = INDY7):
        self.cfg, self.dt_s, self.robot = cfg, dt_s, robot
        if kin is None:
            from cobotguard.control.kinematics import ArmKinematics

            kin = ArmKinematics(robot=robot)
        self.kin = kin
        self.goal: Goal | None = None
        self._T_goal: np.ndarray | None = None

    def set_goal(self, goal: Goal | None) -> None:
        if goal != self.goal:
            self.goal = goal
            self._T_goal = None if goal is None else make_T(rpy_to_matrix(goal.rpy), goal.position)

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

    def intermediate_target(self, q_ref: np.ndarray) -> np.ndarray:
        """(4, 4) pose one tick along the straight line from FK(q_ref) to the goal, speed-limited."""
        if self._T_goal is None:
            raise RuntimeError("no goal set")
        cfg = self.cfg
        T = self.kin.fk(q_ref)
        dp = self._T_goal[:3, 3] - T[:3, 3]
        n = float(np.linalg.norm(dp))
        step = cfg.cartesian_speed_m_s * self.dt_s
        p = self._T_goal[:3, 3] if n <= step else T[:3, 3] + dp * (step / n)
        w = rotation_error(self._T_goal[:3, :3], T[:3, :3])
        a = float(np.linalg.norm(w))
        a_step = cfg.angular_speed_rad_s * self.dt_s
        R = self._T_goal[:3, :3] if a <= a_step else exp_so3(w * (a_step / a)) @ T[:3, :3]
        return make_T(R, p)

    def solve(self, seed_rad: np.ndarray, q_ref_rad: np.ndarray) -> np.ndarray:
        """(6,) joints reaching this tick's intermediate pose (from ``q_ref``), iterated from ``seed``."""
        T_step = self.intermediate_target(q_ref_rad)
        c = self.cfg
        return self.kin.solve(np.asarray(seed_rad, dtype=float), T_step, max_iters=c.solve_iters,
                              pos_tol_m=c.solve_tol_m, rot_tol_rad=c.solve_tol_rad, damping=c.dls_damping,
                              max_step_rad=c.dls_max_step_rad).q_rad


class NominalController:
    """Registry entry ``nominal``: the nominal law alone (no perception)."""

    name = "nominal"
    active = "ik"  # the name reported as the active controller while this one drives the arm
    needs: frozenset[str] = frozenset()
    requires_policy = False  # without a policy it drives the nominal law itself

    def __init__(self, nominal: NominalIk):
        self.nominal = nominal

    def reset(self) -> None:
        pass

    def act(self, obs: Observation, q_ref_rad: np.ndarray) -> np.ndarray | None:
        return self.nominal.solve(q_ref_rad, q_ref_rad)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: (3,) rotation vector -> (3, 3) rotation matrix."""
    a = float(np.linalg.norm(w))
    if a < 1e-12:
        return np.eye(3)
    k = w / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K)
