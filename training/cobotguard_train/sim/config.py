"""Typed task configuration of the batched training simulator (Section III-D-2 of the paper).

A :class:`TaskConfig` is a training *distribution* (workspace, target and tool ranges, random obstacles), sampled
per episode; it is not a :class:`cobotguard.scenario.Scenario`, which is one scripted MuJoCo evaluation run.

"To define a new setup, users have to specify the workspace dimensions (x, y, z), grid resolution, sampling
ranges for target EE poses, and a range of tool region parameters, including size and offsets." Those are the
fields of :class:`TaskConfig`; the obstacle, camera-noise and control fields are our choices, documented
where they are defined. Every config is a frozen dataclass that validates itself in ``__post_init__``.
Frames: all positions are in the robot base frame (z up, table top at z = 0). Units: m, rad, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from cobotguard.robot.table import INDY7, ToolRange

from .dynamics import JointDynamicsConfig

Vec3 = tuple[float, float, float]


def _check_range(name: str, lo, hi, min_value: float | None = None) -> None:
    lo_t, hi_t = (tuple(lo), tuple(hi)) if isinstance(lo, tuple) else ((lo,), (hi,))
    for a, b in zip(lo_t, hi_t):
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ValueError(f"{name}: bounds must be finite, got {lo} .. {hi}")
        if a > b:
            raise ValueError(f"{name}: lower bound {lo} exceeds upper bound {hi}")
        if min_value is not None and a < min_value:
            raise ValueError(f"{name}: values must be >= {min_value}, got {lo}")


@dataclass(frozen=True)
class ObstacleConfig:
    """Random 2.5D obstacles standing on the table: yawed boxes and vertical cylinders (Section III-A).

    ``*_count``: (min, max) per episode; slots above the drawn count are parked far below the table.
    A slot moves with probability ``moving_prob`` at a constant planar speed drawn from ``speed_m_s`` and
    bounces off the workspace's xy bounds; the paper evaluates 0.2 and 0.4 m/s (Table II), so the default
    range reaches 0.5 m/s.
    """

    box_count: tuple[int, int] = (0, 4)
    cylinder_count: tuple[int, int] = (0, 3)
    box_half_xy_m: tuple[float, float] = (0.02, 0.12)
    cylinder_radius_m: tuple[float, float] = (0.02, 0.10)
    height_m: tuple[float, float] = (0.05, 0.6)
    moving_prob: float = 0.3
    speed_m_s: tuple[float, float] = (0.05, 0.5)

    def __post_init__(self) -> None:
        for name in ("box_count", "cylinder_count"):
            lo, hi = getattr(self, name)
            if lo < 0 or lo > hi:
                raise ValueError(f"obstacles.{name}: need 0 <= min <= max, got {(lo, hi)}")
        for name in ("box_half_xy_m", "cylinder_radius_m", "height_m", "speed_m_s"):
            _check_range(f"obstacles.{name}", *getattr(self, name), min_value=0.0)
        if self.box_half_xy_m[0] <= 0 or self.cylinder_radius_m[0] <= 0 or self.height_m[0] <= 0:
            raise ValueError("obstacles: sizes must be positive")
        if not 0.0 <= self.moving_prob <= 1.0:
            raise ValueError(f"obstacles.moving_prob must be in [0, 1], got {self.moving_prob}")

    @property
    def max_boxes(self) -> int:
        return self.box_count[1]

    @property
    def max_cylinders(self) -> int:
        return self.cylinder_count[1]


@dataclass(frozen=True)
class CameraConfig:
    """The fixed D435-like depth camera of :class:`cobotguard.robot.table.Camera`, plus sensor effects.

    ``stride``: cast one ray every ``stride`` pixels of the 424 x 240 image (a float). The default 1.5
    (282 x 160 rays, ~26 k of them cast) with a frame every ``period_steps = 3`` ticks (16.7 Hz, the
    deployed camera's ~15 Hz) gives voxels with IoU >= 0.9 against the MuJoCo sim's full frames on the same
    scenes; stride 2 gives ~0.88, stride 4 ~0.8 (thin slices of surface that few pixels see are missed;
    docs/training_sim.md). Rays are the simulator's main cost, so the two are chosen together.
    Sensor model, drawn per episode (``cam_noise`` of the state), each uniform in its (low, high) range:
    depth noise std ``noise_base_m + noise_quad_per_m * z^2`` [m] and ``dropout``, the chance that a pixel
    returns no depth. The ranges cover the deployed sim camera's model (``cobotguard.sim.camera.DepthNoise``:
    0.001 + 0.002 z^2, 1 %) and a RealSense D435's published depth RMS error (<= 2 % at 2 m, i.e. up to
    0.01 z^2; docs/training_sim.md). ``jitter_*``: per-episode error of the camera pose (calibration error):
    rays are cast from the jittered pose but the point cloud is built with the nominal one.
    """

    stride: float = 1.5
    noise_base_m: tuple[float, float] = (0.0, 0.002)
    noise_quad_per_m: tuple[float, float] = (0.002, 0.01)
    dropout: tuple[float, float] = (0.005, 0.03)
    depth_quantum_m: float = 0.001
    jitter_pos_m: float = 0.01
    jitter_rot_rad: float = 0.01
    env_chunk: int = 512  # envs ray-cast at once (bounds memory: chunk * rays * primitives floats)
    cull_margin_m: float | None = 0.1  # cast only rays crossing the workspace grown by this; None: all rays
    period_steps: int = 3  # render every n-th control step (3 = 16.7 Hz, the deployed camera's ~15 Hz); between
    # frames the observation keeps the last frame, as perception does with a real camera
    latency_steps: int = 0
    """ticks from a frame's render to its delivery in ``voxels`` (< period_steps): the deployed stack's frame ->
    latent takes ~2.3 ticks on 2 cores (render, transit, perception's tick; docs/benchmarks.md). 0 = delivered at
    once, what every model so far was trained with"""

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ValueError(f"camera.stride must be >= 1, got {self.stride}")
        if self.cull_margin_m is not None and self.cull_margin_m < 0:
            raise ValueError(f"camera.cull_margin_m must be >= 0 or None, got {self.cull_margin_m}")
        if self.env_chunk < 1:
            raise ValueError(f"camera.env_chunk must be >= 1, got {self.env_chunk}")
        if self.period_steps < 1:
            raise ValueError(f"camera.period_steps must be >= 1, got {self.period_steps}")
        if not 0 <= self.latency_steps < self.period_steps:
            raise ValueError(f"camera.latency_steps must be in [0, period_steps = {self.period_steps}), got "
                             f"{self.latency_steps}")
        for name in ("depth_quantum_m", "jitter_pos_m", "jitter_rot_rad"):
            if getattr(self, name) < 0:
                raise ValueError(f"camera.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("noise_base_m", "noise_quad_per_m", "dropout"):
            _check_range(f"camera.{name}", *getattr(self, name), min_value=0.0)
        if self.dropout[1] >= 1.0:
            raise ValueError(f"camera.dropout must lie in [0, 1), got {self.dropout}")


@dataclass(frozen=True)
class RewardScales:
    """Scales of the Table I reward terms (the terms themselves are returned unscaled)."""

    position_tracking: float = 1.0
    orientation_tracking: float = 1.0
    smoothness_1: float = -1.0e-3
    smoothness_2: float = -1.0e-4
    position_fine: float = 0.0
    """ours, not Table I's: weight of ``1 - tanh(|dp| / position_fine_std_m)`` (0: Table I exactly)"""
    position_fine_std_m: float = 0.1
    """the length scale of ``position_fine`` [m] (a parameter, not a term: ``total_reward`` skips it)"""


@dataclass(frozen=True)
class TaskConfig:
    """One training setup. Defaults: the paper's workspace (0.6 x 1.0 x 0.6 m, 0.05 m voxels -> 12 x 20 x 12).

    ``target_*``: TCP target position box and roll-pitch-yaw ranges (URDF rpy; roll ~ pi = tool pointing down);
    targets are re-drawn every ``target_hold_s`` (two waypoints per 10 s episode, each held 5 s) and only
    where the scene's ESDF exceeds ``target_min_esdf_m`` at the TCP and at the 8 corners of the tool box
    (Section IV-G: waypoints from free space, ESDF > 0.1 m). With probability ``moving_target_prob`` an episode's
    target moves along a horizontal line at ``target_speed_m_s`` (Table II's moving waypoint), bouncing in the
    target box. ``tool_range``: the tool boxes drawn (the robot table's one definition, which the interface
    also enforces): each contains the gripper, grown per side by a uniform amount up to the range.
    ``tool_fill``: range of the per-episode fraction of rays that stop inside the tool box (a real tool
    fills its region only partly, a tool region may be empty space). ``dynamics``: the joint physics
    (MuJoCo's, randomized per episode) behind the deployed safety filter. ``protective_prob``: chance an
    episode is in Protective mode (else Engage). ``crossing_prob``: chance that one obstacle of an episode
    is a Table II crossing obstacle (spawned at a side of the workspace, moving toward the target at a
    speed from ``crossing_speed_m_s``). The first reset starts each env at a random point of its episode,
    so that envs reset one by one afterwards, not in lockstep.
    """

    workspace_lower_m: Vec3 = INDY7.workspace.lower_m
    workspace_upper_m: Vec3 = INDY7.workspace.upper_m
    voxel_m: float = INDY7.workspace.voxel_m
    target_lower_m: Vec3 = (0.3, -0.45, 0.1)
    target_upper_m: Vec3 = (0.75, 0.45, 0.55)
    target_rpy_lower: Vec3 = (math.pi - 0.4, -0.4, -math.pi)
    target_rpy_upper: Vec3 = (math.pi + 0.4, 0.4, math.pi)
    target_min_esdf_m: float = 0.1
    target_hold_s: float = 5.0
    moving_target_prob: float = 0.25
    target_speed_m_s: float = 0.25
    tool_range: ToolRange = INDY7.tool_range
    tool_fill: tuple[float, float] = (0.0, 1.0)
    crossing_prob: float = 0.25
    crossing_speed_m_s: tuple[float, float] = (0.0, 0.5)
    dynamics: JointDynamicsConfig = field(default_factory=JointDynamicsConfig)
    obstacles: ObstacleConfig = field(default_factory=ObstacleConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    rewards: RewardScales = field(default_factory=RewardScales)
    control_dt_s: float = 0.02  # 50 Hz (Section IV-C)
    episode_s: float = 10.0  # Section IV-G: each episode runs for 10 s
    init_q_noise_rad: float = 0.3
    protective_prob: float = 0.5
    finger_open_m: float = 0.02

    def __post_init__(self) -> None:
        _check_range("workspace", self.workspace_lower_m, self.workspace_upper_m)
        if self.voxel_m <= 0:
            raise ValueError(f"voxel_m must be positive, got {self.voxel_m}")
        for lo, hi in zip(self.workspace_lower_m, self.workspace_upper_m):
            n = (hi - lo) / self.voxel_m
            if abs(n - round(n)) > 1e-6 or round(n) < 1:
                raise ValueError(f"workspace extent {hi - lo:.3f} m is not a whole number of {self.voxel_m} m voxels")
        _check_range("target position", self.target_lower_m, self.target_upper_m)
        _check_range("target rpy", self.target_rpy_lower, self.target_rpy_upper)
        for name in ("moving_target_prob", "crossing_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        _check_range("crossing_speed_m_s", *self.crossing_speed_m_s, min_value=0.0)
        if self.target_speed_m_s < 0:
            raise ValueError("target_speed_m_s must be >= 0")
        _check_range("tool_fill", *self.tool_fill, min_value=0.0)
        if self.tool_fill[1] > 1.0:
            raise ValueError(f"tool_fill must lie in [0, 1], got {self.tool_fill}")
        for name in ("control_dt_s", "episode_s", "target_hold_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.episode_s < self.control_dt_s:
            raise ValueError("episode_s must cover at least one control step")
        if not 0.0 <= self.protective_prob <= 1.0:
            raise ValueError(f"protective_prob must be in [0, 1], got {self.protective_prob}")
        if not 0.0 <= self.finger_open_m <= INDY7.gripper.stroke_m:
            raise ValueError(f"finger_open_m must be in [0, {INDY7.gripper.stroke_m}] m")

    @property
    def grid_dims(self) -> tuple[int, int, int]:
        """(X, Y, Z) voxel counts of the workspace grid."""
        return tuple(  # type: ignore[return-value]
            int(round((hi - lo) / self.voxel_m)) for lo, hi in zip(self.workspace_lower_m, self.workspace_upper_m)
        )

    @property
    def episode_steps(self) -> int:
        return int(round(self.episode_s / self.control_dt_s))

    @property
    def target_hold_steps(self) -> int:
        return max(1, int(round(self.target_hold_s / self.control_dt_s)))


# Registered setups: every one is built, reset and stepped by the parameterised test.
TASKS: dict[str, TaskConfig] = {
    "default": TaskConfig(),
    "static": TaskConfig(obstacles=ObstacleConfig(moving_prob=0.0)),
    "dynamic": TaskConfig(obstacles=ObstacleConfig(box_count=(1, 3), cylinder_count=(1, 2), moving_prob=1.0,
                                                   speed_m_s=(0.2, 0.5))),
    "empty": TaskConfig(obstacles=ObstacleConfig(box_count=(0, 0), cylinder_count=(0, 0))),
    "protective": TaskConfig(protective_prob=1.0),
    # default's scenes with Table II's crossing obstacle in 60 % of them (default: 25 %), where the teachers
    # collide most (docs/policy.md, "Where the collisions come from")
    "crossing": TaskConfig(crossing_prob=0.6),
    "clean_camera": TaskConfig(camera=CameraConfig(noise_base_m=(0.0, 0.0), noise_quad_per_m=(0.0, 0.0),
                                                   dropout=(0.0, 0.0), depth_quantum_m=0.0,
                                                   jitter_pos_m=0.0, jitter_rot_rad=0.0)),
    "fine_grid": TaskConfig(voxel_m=0.025, camera=CameraConfig(stride=2)),
    "uncull": TaskConfig(camera=CameraConfig(stride=8, cull_margin_m=None)),
}
