"""MPPI baseline in the style of STORM (Bhardwaj et al. 2022, NVlabs/storm), as the registry controller ``mppi``
(issue 12, Section IV-E of the paper): the paper's MPPI with a 0.5 s horizon and 4000 samples, on ground-truth
obstacles.

Per 50 Hz tick, from the state ``(q0, qd0)`` (the previous safe command and its rate, what the arm tracks):

1. **samples**: ``u_i = clamp(mean + sigma eps_i, -a_max, a_max)`` (N, H, dof) joint accelerations; ``eps`` is a
   fixed bank drawn once (STORM's ``fixed_samples``): scrambled Sobol points mapped to normals at ``H //
   knot_scale`` knots per joint, smoothed over the horizon by a quadratic B-spline (STORM's "halton-knot"
   samples; torch's Sobol engine stands in for Halton, both low-discrepancy); three rows are not noise: the
   mean itself, the null action (keep the velocity) and a brake to rest;
2. **rollout**: ``qd_{t+1} = qd_t + u_t dt``, ``q_{t+1} = q_t + qd_{t+1} dt``; batched FK
   (:class:`cobotguard.robot.torch_fk.TorchArm`) gives the TCP pose and the collision spheres of links 1-6 (and in
   Protective mode the tool box's corners, edge midpoints and face centres, as spheres of the tool margin);
3. **costs** (:mod:`cobotguard.control.mppi_costs`, STORM's forms and weights): goal position and orientation,
   collision of the spheres against every obstacle (moved along its ground-truth velocity to each step's time)
   and the table top, joint position and speed bounds, and the stop cost; summed per step, then the discounted
   cost-to-go ``C_i = sum_t gamma^t c_t``;
4. **update**: softmax weights ``w = softmax(-C / beta)`` and ``mean <- (1 - alpha) mean + alpha sum_i w_i u_i``;
5. **command**: the first step of the new mean, integrated: ``q1 = q0 + (qd0 + u_0 dt) dt``; the mean is then
   shifted one step for the next tick (warm start; the last step repeated, STORM's ``base_action: repeat``).

Perception: ground truth (``needs={"ground_truth"}``, privileged: the sim's obstacle poses, shapes and
velocities), re-read every tick; or ``perception="hull"`` (``needs={"hull"}``): tracked convex hulls from the
depth frames, each as its bounding 26-DOP moved along its Kalman velocity (:mod:`cobotguard.control.distance_torch`);
or ``perception="sdf"``: the learned fields of the same clusters, each baked once per code on a 3 cm grid and looked
up trilinearly.
No answer (the arm holds) without a ground-truth sample, with a stale one, a
non-finite obstacle, or a goal outside the robot table's goal box. Not in STORM's list here: manipulability and
self-collision (the sim does not score self-contact; the Indy7's joint limits keep the links apart).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from cobotguard.control import mppi_costs as costs
from cobotguard.control.apf import tool_points
from cobotguard.control.distance_torch import SceneTensors, scene_min_sdf, scene_tensors
from cobotguard.control.ground_truth import GroundTruthBaseline
from cobotguard.control.observation import Observation
from cobotguard.interface.commands import Tool
from cobotguard.perception.hull import HullObstacle
from cobotguard.perception.sdf import SdfObstacle, bake_fields
from cobotguard.robot.table import INDY7, RobotTable
from cobotguard.robot.torch_fk import TorchArm
from cobotguard.scenario import Obstacle

if TYPE_CHECKING:
    from cobotguard.control.nominal import NominalIk

TERMS = ("goal_position", "goal_orientation", "collision", "joint_bounds", "stop")


@dataclass(frozen=True)
class MppiWeights:
    """Weights of the unscaled cost terms (STORM's ``franka_reacher``; manipulability 30 left out)."""

    goal_position: float = 100.0
    goal_orientation: float = 15.0
    collision: float = 5000.0
    joint_bounds: float = 1000.0
    stop: float = 100.0

    def __post_init__(self) -> None:
        for name in TERMS:
            if not getattr(self, name) >= 0:
                raise ValueError(f"MppiWeights.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class MppiConfig:
    """The MPPI baseline's hyper-parameters. Defaults: the paper's 4000 samples and 0.5 s horizon, the rest
    STORM's, but for the sampling spread and the stop cost's deceleration (below; docs/baselines.md says how they
    were chosen)."""

    samples: int = 4000  # N, rows of the fixed bank plus the mean, null and brake rows
    horizon_s: float = 0.5  # H = horizon_s / step_s steps (STORM: 30 steps of 0.02 .. 0.2 s)
    step_s: float = 0.02  # the control period: the first step is the command
    max_accel_rad_s2: float = 5.0  # |u| clamp (STORM: max_acc 5, squash_fn clamp)
    noise_std_rad_s2: float = 0.5  # sigma of the knots' noise (STORM: init_cov 0.005, i.e. sigma 0.07)
    knot_scale: int = 4  # knots per joint = H // knot_scale (STORM: knot_scale 4)
    beta: float = 1.0  # softmax temperature, in cost units
    gamma: float = 0.98  # discount of the cost-to-go
    mean_step: float = 0.98  # alpha, the step of the mean toward the weighted samples
    weights: MppiWeights = field(default_factory=MppiWeights)
    collision_threshold_m: float = 0.05  # clearance below which the collision term counts (STORM 0.05)
    bound_band: float = 0.05  # the bound term starts this fraction of each half-range inside the limit
    stop_decel_rad_s2: float = 5.0  # the stop cost's deceleration: max_accel (STORM: max_nlimit 1.5, on a longer
    # horizon; at 1.5 a 0.5 s plan may not pass 0.75 rad/s, and from rest the arm did not start toward a goal)
    joint_speed_fraction: float = 0.8  # speed bounds: this fraction of each joint's limit (Table I)
    predict_obstacle_motion: bool = True  # move obstacles along their ground-truth velocity over the horizon
    table: bool = True  # the table top is a collision shape (not for link1, whose height never changes)
    device: str = "cpu"  # cpu, cuda, cuda:N
    dtype: str = "float32"
    threads: int = 0  # torch.set_num_threads(threads) when > 0 (process-wide); 0 leaves torch's default
    seed: int = 0  # of the sample bank
    ground_truth_max_age_s: float = 0.1  # an older ground-truth sample is stale: hold
    hull_max_age_s: float = 0.2  # an older hull frame is stale: hold (3 frame periods at 15 Hz)

    def __post_init__(self) -> None:
        if self.samples < 8:
            raise ValueError(f"MppiConfig.samples must be >= 8, got {self.samples}")
        for name in ("horizon_s", "step_s", "max_accel_rad_s2", "beta", "collision_threshold_m",
                     "stop_decel_rad_s2", "ground_truth_max_age_s", "hull_max_age_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MppiConfig.{name} must be > 0, got {getattr(self, name)}")
        steps = self.horizon_s / self.step_s
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 2:
            raise ValueError(f"MppiConfig.horizon_s ({self.horizon_s}) must be a whole number >= 2 of step_s "
                             f"({self.step_s})")
        if self.noise_std_rad_s2 < 0:
            raise ValueError("MppiConfig.noise_std_rad_s2 must be >= 0")
        if not 1 <= self.knot_scale <= self.steps // 2:
            raise ValueError(f"MppiConfig.knot_scale must be in [1, {self.steps // 2}] (at least 2 knots)")
        if not 0 < self.gamma <= 1 or not 0 < self.mean_step <= 1:
            raise ValueError("MppiConfig.gamma and mean_step must be in (0, 1]")
        if not 0 <= self.bound_band < 1:
            raise ValueError("MppiConfig.bound_band must be in [0, 1)")
        if not 0 < self.joint_speed_fraction <= INDY7.joint_speed_fraction:
            raise ValueError(f"MppiConfig.joint_speed_fraction must be in (0, {INDY7.joint_speed_fraction}]")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"MppiConfig.dtype must be float32 or float64, got {self.dtype!r}")
        if not (self.device == "cpu" or self.device == "cuda" or self.device.startswith("cuda:")):
            raise ValueError(f"MppiConfig.device must be cpu, cuda or cuda:N, got {self.device!r}")
        if self.threads < 0:
            raise ValueError("MppiConfig.threads must be >= 0")

    @property
    def steps(self) -> int:
        return int(round(self.horizon_s / self.step_s))


# STORM's particle count, for CPUs: docs/baselines.md measures both on the 2-core machine.
STORM_PARTICLES = MppiConfig(samples=500)


def bspline_basis(n_out: int, n_knots: int, degree: int = 2) -> np.ndarray:
    """(n_out, n_knots): the clamped uniform B-spline of ``degree`` with ``n_knots`` control points, evaluated at
    ``n_out`` evenly spaced points of [0, 1] (Cox-de Boor). Rows sum to 1; the first and last rows pick the first
    and last control point."""
    k = min(degree, n_knots - 1)
    inner = np.linspace(0.0, 1.0, n_knots - k + 1)
    t = np.concatenate([np.zeros(k), inner, np.ones(k)])  # n_knots + k + 1 knots
    x = np.linspace(0.0, 1.0, n_out)
    # degree 0: the half-open spans, the last one closed at 1
    B = np.array([[(t[i] <= xi < t[i + 1]) or (xi == 1.0 and t[i] < t[i + 1] == 1.0) for i in range(len(t) - 1)]
                  for xi in x], dtype=float)
    for d in range(1, k + 1):
        nxt = np.zeros((n_out, len(t) - 1 - d))
        for i in range(nxt.shape[1]):
            a = (x - t[i]) / (t[i + d] - t[i]) if t[i + d] > t[i] else 0.0
            b = (t[i + d + 1] - x) / (t[i + d + 1] - t[i + 1]) if t[i + d + 1] > t[i + 1] else 0.0
            nxt[:, i] = a * B[:, i] + b * B[:, i + 1]
        B = nxt
    return B


def sample_bank(n: int, steps: int, dof: int, knot_scale: int, seed: int) -> torch.Tensor:
    """The fixed noise bank (n, steps, dof), float64 on the CPU: scrambled Sobol points (n, knots * dof) mapped
    to standard normals, one row of knots per joint, smoothed over the horizon by :func:`bspline_basis`."""
    knots = max(2, steps // knot_scale)
    sobol = torch.quasirandom.SobolEngine(knots * dof, scramble=True, seed=seed)
    u = sobol.draw(n, dtype=torch.float64).clamp(1e-6, 1 - 1e-6)
    eps = torch.special.ndtri(u).view(n, dof, knots)
    B = torch.tensor(bspline_basis(steps, knots), dtype=torch.float64)  # (steps, knots)
    return torch.einsum("hk,njk->nhj", B, eps)


@dataclass(frozen=True)
class MppiDiagnostics:
    """One MPPI step's figures (Python floats): the smallest sample cost, the cost of the previous mean's
    rollout, the effective sample size ``1 / sum w^2``, the best sample's unscaled terms summed over the
    horizon, and its smallest sphere clearance [m] (inf without shapes)."""

    cost_min: float
    cost_mean_row: float
    effective_samples: float
    best_terms: dict
    best_min_clearance_m: float


@dataclass(frozen=True)
class MppiStep:
    """The result of :meth:`Mppi.step`: the updated mean (H, dof) (not yet shifted), the command's state
    ``q_next`` / ``qd_next`` (dof,) and the diagnostics."""

    mean: torch.Tensor
    q_next: torch.Tensor
    qd_next: torch.Tensor
    diagnostics: MppiDiagnostics


class Mppi:
    """The sampler and its constant tensors on one device: pure (``step`` reads its arguments, returns the next
    mean; nothing is kept between calls)."""

    def __init__(self, cfg: MppiConfig, robot: RobotTable = INDY7):
        self.cfg, self.robot = cfg, robot
        self.dtype = getattr(torch, cfg.dtype)
        self.device = torch.device(cfg.device)
        kw = dict(device=self.device, dtype=self.dtype)
        self.arm = TorchArm(robot, self.device, self.dtype)
        H, dof = cfg.steps, robot.dof
        self.bank = sample_bank(cfg.samples - 3, H, dof, cfg.knot_scale, cfg.seed).to(**kw)  # (N - 3, H, dof)
        self.dt = torch.full((H,), cfg.step_s, **kw)
        self.t = self.dt.cumsum(0)  # the time of each rolled-out state [s from now]
        self.v_stop = costs.stop_speeds(self.dt, cfg.stop_decel_rad_s2)
        self.lower = torch.tensor(robot.lower_rad, **kw)
        self.upper = torch.tensor(robot.upper_rad, **kw)
        self.vmax = torch.tensor(robot.vmax_rad_s * cfg.joint_speed_fraction, **kw)
        # the table counts for spheres that can move up or down: not link1's (joint0 turns about z)
        self.table_mask_body = self.arm.sphere_link > 0
        self._grids: dict[tuple[int, bytes], np.ndarray] = {}  # baked learned fields by (track, code)

    def zero_mean(self) -> torch.Tensor:
        return torch.zeros(self.cfg.steps, self.robot.dof, device=self.device, dtype=self.dtype)

    def scene(self, obstacles: tuple[Obstacle | HullObstacle | SdfObstacle, ...]) -> SceneTensors:
        return scene_tensors(obstacles, self.robot.table if self.cfg.table else None, self.device, self.dtype,
                             self.cfg.predict_obstacle_motion, self._bake)

    def _bake(self, fields: list[SdfObstacle]) -> np.ndarray:
        """The baked grids of ``fields``, each baked once per (track, code): a field's code changes only on a frame
        that re-encodes its cluster (15 Hz), and between frames moving it only moves its origin, so the net runs
        once per new code, not once per tick."""
        keys = [(ob.track_id, ob.code.tobytes()) for ob in fields]
        new = {k: ob for k, ob in zip(keys, fields) if k not in self._grids}
        if new:
            self._grids.update(zip(new, bake_fields(list(new.values()))))
        self._grids = {k: self._grids[k] for k in keys}  # forget the fields no longer in the scene
        return np.stack([self._grids[k] for k in keys])

    def tool(self, tool: Tool | None) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The tool box's control points (26, 3) in the tcp frame and their radii (26,) (the tool margin)."""
        if tool is None:
            return None
        local, radius = tool_points(tool, self.robot.tool_margin_m)
        kw = dict(device=self.device, dtype=self.dtype)
        return torch.tensor(local, **kw), torch.tensor(radius, **kw)

    def _brake(self, qd0: torch.Tensor) -> torch.Tensor:
        """(H, dof) accelerations that bring ``qd0`` to rest as fast as ``max_accel`` allows, then hold."""
        out, v = [], qd0
        a, dt = self.cfg.max_accel_rad_s2, self.cfg.step_s
        for _ in range(self.cfg.steps):
            u = (-v / dt).clamp(-a, a)
            v = v + u * dt
            out.append(u)
        return torch.stack(out)

    def controls(self, mean: torch.Tensor, qd0: torch.Tensor) -> torch.Tensor:
        """The (N, H, dof) clamped accelerations of this tick: the mean, the null action, the brake, then the bank
        around the mean."""
        a = self.cfg.max_accel_rad_s2
        noisy = mean + self.cfg.noise_std_rad_s2 * self.bank
        fixed = torch.stack([mean, torch.zeros_like(mean), self._brake(qd0)])
        return torch.cat([fixed, noisy]).clamp(-a, a)

    def rollout(self, q0: torch.Tensor, qd0: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Accelerations (N, H, dof) from ``(q0, qd0)`` (dof,) -> angles and speeds (N, H, dof) after each step
        (semi-implicit Euler, as the command is executed)."""
        qd = qd0 + (u * self.dt[:, None]).cumsum(1)
        return q0 + (qd * self.dt[:, None]).cumsum(1), qd

    def terms(self, q: torch.Tensor, qd: torch.Tensor, p_goal: torch.Tensor, R_goal: torch.Tensor,
              scene: SceneTensors, tool: tuple[torch.Tensor, torch.Tensor] | None
              ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Rolled-out states (N, H, dof) -> the unscaled cost terms {name: (N, H)} and each state's smallest sphere
        clearance (N, H) [m]."""
        N, H, dof = q.shape
        R_l, p_l = self.arm.links(q.reshape(N * H, dof))
        R_tcp, p_tcp = self.arm.tcp(R_l, p_l)
        points, radius, mask = self.arm.spheres(R_l, p_l), self.arm.sphere_radius, self.table_mask_body
        if tool is not None:
            points = torch.cat([points, self.arm.points_on_tcp(R_tcp, p_tcp, tool[0])], dim=1)
            radius = torch.cat([radius, tool[1]])
            mask = torch.cat([mask, torch.ones(len(tool[1]), dtype=torch.bool, device=self.device)])
        P = points.shape[1]
        clearance = scene_min_sdf(points.view(N, H, P, 3), scene, self.t, mask) - radius
        out = {
            "goal_position": costs.goal_position(p_tcp.view(N, H, 3), p_goal),
            "goal_orientation": costs.goal_orientation(R_tcp.view(N, H, 3, 3), R_goal),
            "collision": costs.collision(clearance, self.cfg.collision_threshold_m),
            "joint_bounds": costs.joint_bounds(q, qd, self.lower, self.upper, self.vmax, self.cfg.bound_band),
            "stop": costs.stop(qd, self.v_stop),
        }
        return out, clearance.amin(dim=-1)

    def step(self, mean: torch.Tensor, q0: torch.Tensor, qd0: torch.Tensor, p_goal: torch.Tensor,
             R_goal: torch.Tensor, scene: SceneTensors, tool: tuple[torch.Tensor, torch.Tensor] | None = None
             ) -> MppiStep:
        """One MPPI iteration from the mean (H, dof) and the state ``(q0, qd0)`` (dof,) toward the goal
        (``p_goal`` (3,), ``R_goal`` (3, 3), base) among ``scene``; ``tool``: :meth:`tool` (Protective mode)."""
        cfg, w = self.cfg, self.cfg.weights
        u = self.controls(mean, qd0)
        q, qd = self.rollout(q0, qd0, u)
        terms, min_clearance = self.terms(q, qd, p_goal, R_goal, scene, tool)
        cost = sum(getattr(w, name) * terms[name] for name in TERMS)  # (N, H)
        total = costs.discounted_cost_to_go(cost, cfg.gamma)[:, 0]  # (N,)
        weights = costs.softmax_weights(total, cfg.beta)
        new_mean = (1.0 - cfg.mean_step) * mean + cfg.mean_step * torch.einsum("n,nhj->hj", weights, u)
        qd1 = qd0 + new_mean[0] * cfg.step_s
        best = int(torch.argmin(total))
        diag = MppiDiagnostics(
            cost_min=float(total[best]), cost_mean_row=float(total[0]),
            effective_samples=float(1.0 / weights.square().sum()),
            best_terms={k: float(v[best].sum()) for k, v in terms.items()},
            best_min_clearance_m=float(min_clearance[best].min()))
        return MppiStep(new_mean, q0 + qd1 * cfg.step_s, qd1, diag)


def shift(mean: torch.Tensor) -> torch.Tensor:
    """Warm start: the mean (H, dof) one step on, its last step repeated (STORM's ``base_action: repeat``)."""
    return torch.cat([mean[1:], mean[-1:]])


class MppiController(GroundTruthBaseline):
    """Registry entry ``mppi``: the MPPI baseline on ground-truth obstacles, or on tracked hulls
    (``perception="hull"``) or learned fields (``perception="sdf"``)."""

    name = "mppi"
    active = "mppi"  # the name reported as the active controller while this one drives the arm

    def __init__(self, nominal: NominalIk, cfg: MppiConfig | None = None, perception: str = "ground_truth"):
        super().__init__(nominal.robot, perception)
        self.cfg = cfg or MppiConfig()
        if abs(self.cfg.step_s - nominal.dt_s) > 1e-9:
            raise ValueError(f"MppiConfig.step_s {self.cfg.step_s} must be the control period {nominal.dt_s}")
        if self.cfg.threads > 0:
            torch.set_num_threads(self.cfg.threads)
        self.mppi = Mppi(self.cfg, nominal.robot)
        self.reset()

    def reset(self) -> None:
        self.mean = self.mppi.zero_mean()
        self._last: tuple[float, np.ndarray] | None = None  # (time, q_ref) of the previous answer
        self.last: MppiDiagnostics | None = None

    def goal_value(self, T_goal: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(p_goal (3,), R_goal (3, 3)) on the device."""
        kw = dict(device=self.mppi.device, dtype=self.mppi.dtype)
        return torch.tensor(T_goal[:3, 3], **kw), torch.tensor(T_goal[:3, :3], **kw)

    def _state(self, now_s: float, q_ref: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(q0, qd0): the command the arm tracks and its rate over the last tick (zero after a gap: a held arm
        is at rest)."""
        qd = np.zeros_like(q_ref)
        if self._last is not None and abs(now_s - self._last[0] - self.cfg.step_s) < 0.5 * self.cfg.step_s:
            qd = (q_ref - self._last[1]) / self.cfg.step_s
        kw = dict(device=self.mppi.device, dtype=self.mppi.dtype)
        return torch.tensor(q_ref, **kw), torch.tensor(qd, **kw)

    def act(self, obs: Observation, q_ref_rad: np.ndarray) -> np.ndarray | None:
        inputs = self.inputs(obs, self.cfg.ground_truth_max_age_s, self.cfg.hull_max_age_s)
        if inputs is None:
            return None
        obstacles, goal = inputs
        q_ref = np.asarray(q_ref_rad, dtype=float)
        q0, qd0 = self._state(obs.now_s, q_ref)
        tool = self.mppi.tool(obs.command.tool if obs.command.mode == "protective" else None)
        with torch.no_grad():
            out = self.mppi.step(self.mean, q0, qd0, *goal, self.mppi.scene(obstacles), tool)
        q_next = out.q_next.cpu().numpy().astype(float)
        if not np.all(np.isfinite(q_next)) or not torch.isfinite(out.mean).all():
            self.reset()
            return None
        self.mean, self.last = shift(out.mean), out.diagnostics
        self._last = (obs.now_s, q_ref)
        return q_next

