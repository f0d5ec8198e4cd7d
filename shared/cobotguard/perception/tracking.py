"""Tracking the convex hulls of :mod:`cobotguard.perception.hull` across frames: a constant-velocity Kalman filter
per track on the hull's centroid, gated nearest-neighbour association, and the rules that make and end tracks;
:class:`HullPerception` is the whole per-frame core (frame -> tracked hulls), pure and synchronous (time comes in).

Kalman filter (:class:`ConstantVelocityKalman`): state ``x = (p, v)`` (6,) [m, m/s], ``x' = F x`` with
``F = [[I, dt I], [0, I]]``; white-acceleration process noise of spectral density ``accel_std^2``:
``Q = accel_std^2 [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]``; the measurement is the centroid ``z = p + noise``
(``H = [I 0]``, ``R = meas_std^2 I``).

Association, per frame (:meth:`HullTracker.update`): every track is predicted to the frame's time; each pair
(track, measured centroid) with a squared Mahalanobis distance ``y^T S^-1 y`` under the gate (chi-square, 3 dof,
99 %: 11.34) and a Euclidean distance under ``max_jump_m`` is a candidate; the pairs are taken greedily in order of
distance, each track and each measurement at most once (global nearest neighbour).

Tracks: a measurement that no track takes **starts a track** at once (at rest, velocity variance
``init_speed_std^2``): an obstacle is avoided from the first frame it is seen in, with no confirmation delay. A
track that misses a frame **coasts** (predicted along its velocity, its last hull moved with it) and **ends**
after ``max_misses`` frames in a row without a measurement. A track's hull is its last measured hull, moved so
its centroid is the filter's position; its velocity is the filter's, capped at ``max_speed_m_s`` (a centroid that
jumps when the arm hides part of an obstacle must not become a fast obstacle).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cobotguard.interface.commands import Tool
from cobotguard.perception.frame import CameraFrame
from cobotguard.perception.hull import HullConfig, HullObstacle, RobotMask, frame_hulls
from cobotguard.robot.table import INDY7, RobotTable

GATE_CHI2_3DOF_99 = 11.345  # chi-square quantile, 3 degrees of freedom, 0.99


@dataclass(frozen=True)
class TrackerConfig:
    meas_std_m: float = 0.01  # centroid noise: the partial view moves it by about a centimetre frame to frame
    accel_std_m_s2: float = 1.0  # process noise: constant velocity up to this much acceleration
    init_speed_std_m_s: float = 0.5  # a new track's velocity uncertainty
    gate_chi2: float = GATE_CHI2_3DOF_99
    max_jump_m: float = 0.2  # and at most this far from the prediction
    max_misses: int = 3  # frames in a row without a measurement: the track ends (0.2 s at 15 Hz)
    max_speed_m_s: float = 1.0  # the reported velocity is capped here

    def __post_init__(self) -> None:
        for name in ("meas_std_m", "accel_std_m_s2", "init_speed_std_m_s", "gate_chi2", "max_jump_m",
                     "max_speed_m_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrackerConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.max_misses < 0:
            raise ValueError("TrackerConfig.max_misses must be >= 0")


class ConstantVelocityKalman:
    """One track's filter (module docstring): ``x`` (6,), ``P`` (6, 6), in base."""

    def __init__(self, p0_m: np.ndarray, cfg: TrackerConfig):
        self.cfg = cfg
        self.x = np.concatenate([np.asarray(p0_m, dtype=float), np.zeros(3)])
        self.P = np.diag([cfg.meas_std_m**2] * 3 + [cfg.init_speed_std_m_s**2] * 3)

    def predict(self, dt_s: float) -> None:
        I3 = np.eye(3)
        F = np.block([[I3, dt_s * I3], [np.zeros((3, 3)), I3]])
        q = self.cfg.accel_std_m_s2**2
        Q = q * np.block([[dt_s**3 / 3 * I3, dt_s**2 / 2 * I3], [dt_s**2 / 2 * I3, dt_s * I3]])
        self.x, self.P = F @ self.x, F @ self.P @ F.T + Q

    def innovation(self, z_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(y, S): the measurement's residual (3,) and its covariance (3, 3)."""
        return np.asarray(z_m, dtype=float) - self.x[:3], self.P[:3, :3] + self.cfg.meas_std_m**2 * np.eye(3)

    def mahalanobis2(self, z_m: np.ndarray) -> float:
        y, S = self.innovation(z_m)
        return float(y @ np.linalg.solve(S, y))

    def update(self, z_m: np.ndarray) -> None:
        y, S = self.innovation(z_m)
        K = np.linalg.solve(S, self.P[:3, :]).T  # P H^T S^-1 (S symmetric), (6, 3)
        self.x = self.x + K @ y
        self.P = (np.eye(6) - K[:, :3] @ np.eye(3, 6)) @ self.P
        self.P = (self.P + self.P.T) / 2.0  # keep it symmetric against round-off

    @property
    def position(self) -> np.ndarray:
        return self.x[:3]

    @property
    def velocity(self) -> np.ndarray:
        return self.x[3:]


@dataclass
class Track:
    track_id: int
    kf: ConstantVelocityKalman
    hull: HullObstacle  # the last measured hull (as measured: its own centroid, stamp)
    stamp_s: float  # the time the filter is at
    hits: int = 1
    misses: int = 0

    def obstacle(self, max_speed_m_s: float) -> HullObstacle:
        """The track's hull now: the last measured shape with its centroid at the filter's position."""
        v = self.kf.velocity
        speed = float(np.linalg.norm(v))
        v = v * min(1.0, max_speed_m_s / speed) if speed > 0 else v
        h = self.hull.moved(0.0, self.kf.position - self.hull.centroid)
        return HullObstacle(h.vertices, h.triangles, h.planes, v.copy(), self.stamp_s, self.track_id)


class HullTracker:
    """The tracks (module docstring): :meth:`update` once per frame with that frame's hulls."""

    def __init__(self, cfg: TrackerConfig | None = None):
        self.cfg = cfg or TrackerConfig()
        self.reset()

    def reset(self) -> None:
        self.tracks: list[Track] = []
        self.next_id = 0

    def update(self, hulls: list[HullObstacle], stamp_s: float) -> list[HullObstacle]:
        """This frame's measured hulls at ``stamp_s`` -> every live track's hull at ``stamp_s``."""
        cfg = self.cfg
        for t in self.tracks:
            t.kf.predict(max(0.0, stamp_s - t.stamp_s))
            t.stamp_s = stamp_s
        z = [h.centroid for h in hulls]
        pairs = []
        for i, t in enumerate(self.tracks):
            for j, zj in enumerate(z):
                d2 = t.kf.mahalanobis2(zj)
                if d2 < cfg.gate_chi2 and np.linalg.norm(zj - t.kf.position) < cfg.max_jump_m:
                    pairs.append((d2, i, j))
        taken_t, taken_m = set(), set()
        for _, i, j in sorted(pairs):
            if i in taken_t or j in taken_m:
                continue
            taken_t.add(i)
            taken_m.add(j)
            t = self.tracks[i]
            t.kf.update(z[j])
            t.hull, t.hits, t.misses = hulls[j], t.hits + 1, 0
        for i, t in enumerate(self.tracks):
            if i not in taken_t:
                t.misses += 1
        self.tracks = [t for t in self.tracks if t.misses <= cfg.max_misses]
        for j, h in enumerate(hulls):
            if j not in taken_m:
                self.tracks.append(Track(self.next_id, ConstantVelocityKalman(z[j], cfg), h, stamp_s))
                self.next_id += 1
        return [t.obstacle(cfg.max_speed_m_s) for t in self.tracks]


@dataclass(frozen=True)
class HullScene:
    """What the ``hull`` perception input carries: the tracked hulls at the frame's time ``stamp_s`` [s], or
    ``ok=False`` for a frame that could not be used (the baselines then hold)."""

    obstacles: tuple[HullObstacle, ...]
    stamp_s: float
    ok: bool = True
    points: int = 0  # obstacle points after filtering and downsampling (diagnostics)


@dataclass(frozen=True)
class HullPerceptionConfig:
    hull: HullConfig = field(default_factory=HullConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)


class HullPerception:
    """Frame -> tracked hulls: :func:`cobotguard.perception.hull.frame_hulls`, then :class:`HullTracker`."""

    def __init__(self, cfg: HullPerceptionConfig | None = None, robot: RobotTable = INDY7):
        self.cfg = cfg or HullPerceptionConfig()
        self.mask = RobotMask(robot)
        self.tracker = HullTracker(self.cfg.tracker)

    def reset(self) -> None:
        self.tracker.reset()

    def step(self, frame: CameraFrame, q_rad: np.ndarray, tool: Tool | None, stamp_s: float) -> HullScene:
        """One frame at sensor time ``stamp_s`` with the joint angles ``q_rad`` (6,) it was taken at and the
        command's tool box (removed from the cloud). An unusable frame leaves the tracks as they are."""
        hulls = frame_hulls(frame, q_rad, tool, stamp_s, self.cfg.hull, self.mask)
        if hulls is None or not all(h.finite() for h in hulls):
            return HullScene((), stamp_s, ok=False)
        return HullScene(tuple(self.tracker.update(hulls, stamp_s)), stamp_s)
