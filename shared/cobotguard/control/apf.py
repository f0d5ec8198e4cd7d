"""APF baseline (Khatib 1986, *Real-time obstacle avoidance for manipulators and mobile robots*), at velocity
level, as the registry controller ``apf`` (issue 12, Section IV-E of the paper).

Per tick of ``dt`` with the previous safe command ``q`` (what the arm tracks):

- **attractive**, in task space toward the goal pose: ``v = sat(k_p (p_goal - p), v_max)``,
  ``w = sat(k_r log3(R_goal R^T), w_max)``, mapped by the tcp Jacobian's damped pseudo-inverse
  ``qd_att = J^T (J J^T + lambda^2 I)^-1 [v; w]``;
- **repulsive** (FIRAS), at control points on the robot's collision geometry (the body's collision spheres,
  :mod:`cobotguard.robot.spheres`, links 1-6; in Protective mode also the tool box's corners, edge midpoints
  and face centres, as spheres of the tool margin), for each shape (obstacle or table top) with clearance
  ``rho`` (distance minus the sphere's radius, clamped at ``rho_min``) inside the influence distance ``rho0``:
  ``U = 1/2 eta (1/rho - 1/rho0)^2``, ``F = -grad U = eta (1/rho - 1/rho0) / rho^2 n`` (``n``: outward normal
  of the shape at the point), saturated at ``max_repulsive_m_s``, mapped by the point's Jacobian transpose:
  ``qd_rep = sum_i J_i^T F_i``;
- **local minima** (the goal behind an obstacle, where ``F`` cancels the attraction): a *tangential*
  perturbation. Each active ``F_i`` gets a component ``min(kappa |F_i|, t_max) t_i`` along the obstacle's
  surface, in the direction the attraction moves the point, ``t_i ~ v_i - (v_i . n) n`` with
  ``v_i = J_i qd_att`` (up, ``z`` projected on the surface, when the attraction pushes straight in), so the
  point slides around the obstacle instead of stopping in front of it. It is deterministic (no random walk),
  needs no state (unlike an integral term) and vanishes where no obstacle is within ``rho0``; its cap keeps
  the normal term the larger near contact (uncapped, the tool slid along a box top into it in ``clutter``);
- ``qd = qd_att + qd_rep``, scaled uniformly so that every joint stays within ``joint_speed_fraction`` of its
  limit (the direction is kept), and the target is ``q + qd dt``. The pipeline's safety filter follows, as for
  every controller.

Perception: ground truth (``needs={"ground_truth"}``: the sim's obstacle poses and shapes, privileged), with
analytic distances (:mod:`cobotguard.control.distance`), or ``perception="hull"`` (``needs={"hull"}``: tracked
convex hulls from the depth frames, exact distances to their triangles). No answer (the arm holds) without an
obstacle sample, with a stale one, a non-finite obstacle, or a goal outside the robot table's goal box.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cobotguard.control.distance import scene_distances
from cobotguard.control.ground_truth import GroundTruthBaseline
from cobotguard.control.observation import Observation
from cobotguard.interface.commands import Tool
from cobotguard.perception.hull import HullObstacle
from cobotguard.robot.spheres import link_spheres
from cobotguard.robot.table import INDY7, RobotTable
from cobotguard.scenario import Obstacle

if TYPE_CHECKING:
    from cobotguard.control.kinematics import ArmKinematics
    from cobotguard.control.nominal import NominalIk


@dataclass(frozen=True)
class ApfConfig:
    """Gains and limits of the APF baseline (tuned on the MuJoCo scenarios: docs/baselines.md)."""

    k_position_1_s: float = 20.0  # attractive gain on the position error [1/s]
    k_rotation_1_s: float = 3.0  # on the rotation error [1/s]
    max_speed_m_s: float = 0.25  # attractive TCP speed saturation (the nominal law's approach speed)
    max_angular_speed_rad_s: float = 1.0
    eta: float = 2e-4  # FIRAS gain [m^3/s]: F = eta (1/rho - 1/rho0) / rho^2 (a point velocity, m/s)
    rho0_m: float = 0.10  # influence distance
    rho_min_m: float = 0.005  # clearances below this count as this (F stays finite in contact)
    max_repulsive_m_s: float = 2.0  # saturation of one point's FIRAS term |F| (per shape)
    tangential_gain: float = 1.0  # kappa: the local-minimum perturbation, a fraction of |F|
    max_tangential_m_s: float = 0.25  # ... capped here, so that near contact the normal term dominates
    pinv_damping: float = 1e-2  # lambda^2 of the attractive pseudo-inverse
    joint_speed_fraction: float = 0.8  # uniform scaling of qd to this fraction of each joint's limit
    ground_truth_max_age_s: float = 0.1  # an older ground-truth sample is stale: hold
    hull_max_age_s: float = 0.2  # an older hull frame is stale: hold (3 frame periods at 15 Hz)
    table: bool = True  # repel from the table top too

    def __post_init__(self) -> None:
        for name in ("k_position_1_s", "k_rotation_1_s", "max_speed_m_s", "max_angular_speed_rad_s", "eta",
                     "rho0_m", "rho_min_m", "max_repulsive_m_s", "max_tangential_m_s", "pinv_damping",
                     "ground_truth_max_age_s", "hull_max_age_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ApfConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.rho_min_m < self.rho0_m:
            raise ValueError("ApfConfig.rho_min_m must be < rho0_m")
        if self.tangential_gain < 0:
            raise ValueError("ApfConfig.tangential_gain must be >= 0")
        if not 0 < self.joint_speed_fraction <= INDY7.joint_speed_fraction:
            raise ValueError(f"ApfConfig.joint_speed_fraction must be in (0, {INDY7.joint_speed_fraction}]")


def firas(rho_m: np.ndarray, eta: float, rho0_m: float, rho_min_m: float) -> np.ndarray:
    """FIRAS magnitude ``-dU/drho = eta (1/rho - 1/rho0) / rho^2`` (same shape as ``rho``), zero at and beyond
    ``rho0``; ``rho`` is clamped at ``rho_min`` (contact or penetration gives the largest value)."""
    rho = np.maximum(np.asarray(rho_m, dtype=float), rho_min_m)
    return np.where(rho < rho0_m, eta * (1.0 / rho - 1.0 / rho0_m) / rho**2, 0.0)


def point_jacobians(J_links: np.ndarray, T_links: np.ndarray, link_idx: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Linear Jacobians (S, 3, dof) of points ``p`` (S, 3) in base fixed to links ``link_idx`` (S,), from the
    links' Jacobians at their origins ``J_links`` (L, 6, dof) (LOCAL_WORLD_ALIGNED) and ``T_links`` (L, 4, 4):
    ``v_p = v_o + w x (p - o)``."""
    J = J_links[link_idx]  # (S, 6, dof)
    r = p - T_links[link_idx, :3, 3]  # (S, 3)
    return J[:, :3] + np.cross(J[:, 3:].transpose(0, 2, 1), r[:, None, :]).transpose(0, 2, 1)


def tool_points(tool: Tool, margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The tool box's 8 corners, 12 edge midpoints and 6 face centres (26, 3) in the tcp frame, each a sphere
    of ``margin_m`` (the sim's tool rule: a corner within the margin of the scene is a violation; the edges'
    midpoints keep a thin cylinder from slipping between two corners)."""
    s = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if (x, y, z) != (0, 0, 0)],
                 dtype=float)
    return np.asarray(tool.offset) + s * np.asarray(tool.size) / 2.0, np.full(len(s), margin_m)


@dataclass(frozen=True)
class ApfTerms:
    """One evaluation of the field (for tests and diagnostics): joint velocities [rad/s] and the clearances."""

    qd_rad_s: np.ndarray  # (6,) after the uniform saturation
    qd_attractive: np.ndarray  # (6,)
    qd_repulsive: np.ndarray  # (6,), tangential perturbation included
    min_clearance_m: float  # smallest control-point clearance to any shape (inf: none)
    active_points: int  # control-point / shape pairs inside rho0


class Apf:
    """The field on one robot: pure (numpy + the Pinocchio kinematics); not thread-safe (Pinocchio data)."""

    def __init__(self, cfg: ApfConfig, kin: ArmKinematics, robot: RobotTable = INDY7):
        self.cfg, self.kin, self.robot = cfg, kin, robot
        names, self.sphere_local, self.sphere_radius = link_spheres(robot)
        self.sphere_link = np.array([kin.link_names.index(n) for n in names])
        self.qd_max = cfg.joint_speed_fraction * robot.vmax_rad_s

    def control_points(self, T_links: np.ndarray, T_tcp: np.ndarray, tool: Tool | None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Control points in base (S, 3), their radii (S,) and links (S,); ``tool``: add the tool box's."""
        T = T_links[self.sphere_link]
        p = np.einsum("sij,sj->si", T[:, :3, :3], self.sphere_local) + T[:, :3, 3]
        if tool is None:
            return p, self.sphere_radius, self.sphere_link
        local, rad = tool_points(tool, self.robot.tool_margin_m)
        pt = local @ T_tcp[:3, :3].T + T_tcp[:3, 3]
        tcp_link = np.full(len(pt), len(T_links) - 1)  # the tcp rides on link6
        return (np.concatenate([p, pt]), np.concatenate([self.sphere_radius, rad]),
                np.concatenate([self.sphere_link, tcp_link]))

    def terms(self, q_rad: np.ndarray, T_goal: np.ndarray, obstacles: tuple[Obstacle | HullObstacle, ...],
              tool: Tool | None = None) -> ApfTerms:
        """The field at ``q`` (6,) toward ``T_goal`` (4, 4) among ``obstacles`` (as they are now)."""
        cfg = self.cfg
        T_links, J_links, T_tcp, J_tcp = self.kin.link_jacobians(q_rad)
        # attractive twist, saturated, through the damped pseudo-inverse
        import pinocchio as pin  # the kinematics already loaded it

        e_p = T_goal[:3, 3] - T_tcp[:3, 3]
        e_r = pin.log3(T_goal[:3, :3] @ T_tcp[:3, :3].T)
        v, w = cfg.k_position_1_s * e_p, cfg.k_rotation_1_s * e_r
        v *= min(1.0, cfg.max_speed_m_s / max(float(np.linalg.norm(v)), 1e-12))
        w *= min(1.0, cfg.max_angular_speed_rad_s / max(float(np.linalg.norm(w)), 1e-12))
        twist = np.concatenate([v, w])
        qd_att = J_tcp.T @ np.linalg.solve(J_tcp @ J_tcp.T + cfg.pinv_damping * np.eye(6), twist)
        # repulsive FIRAS terms at the control points, per shape
        p, radius, link = self.control_points(T_links, T_tcp, tool)
        dist, normal = scene_distances(p, obstacles, self.robot.table if cfg.table else None)  # (M, S), (M, S, 3)
        rho = dist - radius[None]
        mag = np.minimum(firas(rho, cfg.eta, cfg.rho0_m, cfg.rho_min_m), cfg.max_repulsive_m_s)  # (M, S)
        active = mag > 0
        qd_rep = np.zeros(self.robot.dof)
        if active.any():
            m_idx, s_idx = np.nonzero(active)
            Jp = point_jacobians(J_links, T_links, link[s_idx], p[s_idx])  # (A, 3, dof)
            n = normal[m_idx, s_idx]  # (A, 3)
            f = mag[m_idx, s_idx][:, None] * n
            if cfg.tangential_gain > 0:
                t_mag = np.minimum(cfg.tangential_gain * mag[m_idx, s_idx], cfg.max_tangential_m_s)
                f += t_mag[:, None] * _tangents(Jp @ qd_att, n)
            qd_rep = np.einsum("aij,ai->j", Jp, f)  # sum_i J_i^T F_i
        qd = qd_att + qd_rep
        qd *= min(1.0, float(np.min(self.qd_max / np.maximum(np.abs(qd), 1e-12))))
        return ApfTerms(qd, qd_att, qd_rep, float(rho.min()) if rho.size else float("inf"), int(active.sum()))


def _tangents(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Unit directions (A, 3) along the surface with normal ``n`` (A, 3), toward where ``v`` (A, 3) moves the
    point: ``v`` minus its normal part; where ``v`` pushes (almost) straight in, up (``z`` on the surface);
    zero where neither is defined (a point right above a top face, moving straight down)."""
    t = v - np.sum(v * n, axis=1, keepdims=True) * n
    up = np.array([0.0, 0.0, 1.0]) - n[:, 2:3] * n
    weak = np.linalg.norm(t, axis=1) < 0.2 * np.linalg.norm(v, axis=1)
    t = np.where(weak[:, None], up, t)
    norm = np.linalg.norm(t, axis=1, keepdims=True)
    return np.where(norm > 1e-9, t / np.maximum(norm, 1e-9), 0.0)


class ApfController(GroundTruthBaseline):
    """Registry entry ``apf``: the APF baseline on ground-truth obstacles, or on tracked hulls
    (``perception="hull"``)."""

    name = "apf"
    active = "apf"  # the name reported as the active controller while this one drives the arm

    def __init__(self, nominal: NominalIk, cfg: ApfConfig | None = None, perception: str = "ground_truth"):
        super().__init__(nominal.robot, perception)
        self.cfg = cfg or ApfConfig()
        self.dt_s = nominal.dt_s
        self.apf = Apf(self.cfg, nominal.kin, nominal.robot)
        self.last: ApfTerms | None = None

    def reset(self) -> None:
        self.last = None

    def act(self, obs: Observation, q_ref_rad: np.ndarray) -> np.ndarray | None:
        inputs = self.inputs(obs, self.cfg.ground_truth_max_age_s, self.cfg.hull_max_age_s)
        if inputs is None:
            return None
        obstacles, T_goal = inputs
        tool = obs.command.tool if obs.command.mode == "protective" else None
        self.last = self.apf.terms(q_ref_rad, T_goal, obstacles, tool)
        if not np.all(np.isfinite(self.last.qd_rad_s)):
            return None
        return np.asarray(q_ref_rad, dtype=float) + self.last.qd_rad_s * self.dt_s
