"""Learned-SDF perception, the baselines' third variant (issue 12; the paper's Table II "Learned SDF [18]" rows):
depth frame -> obstacle points -> Euclidean clusters (the convex-hull pipeline's steps 1-5,
:mod:`cobotguard.perception.hull`) -> per cluster, a ReDSDF code from its points (:mod:`cobotguard.learn.sdf`),
tracked across frames by the hull tracker's constant-velocity Kalman filter on the cluster's hull
(:mod:`cobotguard.perception.tracking`). The obstacle is then its learned field, queried for distance and normal
(:func:`sdf_distances`) instead of the hull's exact one.

Per frame (:meth:`SdfPerception.step`): each cluster is encoded once, as measured (``sample_cluster``: its
points relative to their mean, the field's origin ``x_c``); its hull goes to the tracker, and a track that took
the cluster this frame takes its code and the offset from the hull's centroid to ``x_c``. A track coasting
through a frame keeps its last code. An obstacle's origin now is its track's hull centroid plus that offset, so
it moves with the filter's velocity between frames (:meth:`SdfObstacle.moved`).

Torch is imported where the model is called, not at import: :class:`SdfObstacle` is a plain value that the
controllers' distance code (:mod:`cobotguard.control.distance`) dispatches on without loading torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from cobotguard.interface.commands import Tool
from cobotguard.perception.frame import CameraFrame
from cobotguard.perception.hull import RobotMask, cluster_hull, clusters, hull_obstacle, obstacle_points
from cobotguard.perception.tracking import HullPerceptionConfig, HullTracker
from cobotguard.robot.table import INDY7, RobotTable


@dataclass(frozen=True)
class SdfObstacle:
    """One obstacle as its learned field: ``origin`` (3,) [m] the field's x_c at ``stamp_s`` [s], ``code``
    (C,) float32 the encoder's code of its points, ``velocity`` (3,) [m/s] (its track's), ``net`` the model that
    answers for it (:class:`cobotguard.learn.sdf.RedSdfNet`)."""

    origin: np.ndarray
    code: np.ndarray
    velocity: np.ndarray
    stamp_s: float
    track_id: int = -1
    net: object = field(default=None, compare=False, repr=False)

    def moved(self, dt_s: float) -> SdfObstacle:
        """The field translated by ``velocity * dt_s``, stamped ``stamp_s + dt_s``."""
        return replace(self, origin=self.origin + self.velocity * dt_s, stamp_s=self.stamp_s + dt_s)

    def finite(self) -> bool:
        return bool(np.isfinite(self.origin).all() and np.isfinite(self.code).all()
                    and np.isfinite(self.velocity).all() and np.isfinite(self.stamp_s))


@dataclass(frozen=True)
class SdfScene:
    """What the ``sdf`` perception input carries: the tracked fields at the frame's time ``stamp_s``, or
    ``ok=False`` for a frame that could not be used (the baselines then hold)."""

    obstacles: tuple[SdfObstacle, ...]
    stamp_s: float
    ok: bool = True
    points: int = 0


def sdf_distances(points: np.ndarray, obstacles: list[SdfObstacle]) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points [m] -> signed distances (M, N) and unit outward normals (M, N, 3) to the M fields, in one
    call of each obstacle's model (the obstacles of one scene share it)."""
    x = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if not obstacles:
        return np.zeros((0, len(x))), np.zeros((0, len(x), 3))
    net = obstacles[0].net
    if any(ob.net is not net for ob in obstacles):
        raise ValueError("sdf_distances: the obstacles come from different models")
    import torch

    origins = np.stack([ob.origin for ob in obstacles]).astype(np.float32)  # (M, 3)
    rel = torch.from_numpy(x[None] - origins[:, None])  # (M, N, 3)
    code = torch.from_numpy(np.stack([ob.code for ob in obstacles]).astype(np.float32))
    d, n = net.distance_normal(rel, code)  # grad inside, detached out
    return d.double().numpy(), n.double().numpy()


FIELD_GRID_HALF_M = 0.45  # half the side of the cube a field is baked on, about its origin x_c
FIELD_GRID_CELL_M = 0.03  # its spacing: 31 samples a side, 29 791 queries a field


def bake_fields(obstacles: list[SdfObstacle], half_m: float = FIELD_GRID_HALF_M, cell_m: float = FIELD_GRID_CELL_M
                ) -> np.ndarray:
    """The fields of ``obstacles`` sampled on a cube grid about each origin, for a sampling controller whose
    rollouts query millions of points a tick (MPPI; STORM precomputes its world SDF the same way): (M, D, D, D)
    float32 with D = 2 half / cell + 1, indexed [z, y, x] from ``origin - half`` (torch's ``grid_sample`` order),
    in one call of the shared model. The grid moves with the origin (:meth:`SdfObstacle.moved`); what lies
    outside it is left to the caller (``control.distance_torch``: the border value plus the distance to the
    cube)."""
    n = int(round(2.0 * half_m / cell_m)) + 1
    if n < 2 or abs((n - 1) * cell_m - 2.0 * half_m) > 1e-9:
        raise ValueError(f"half_m {half_m} must be a whole number of cells {cell_m} from the origin")
    if not obstacles:
        return np.zeros((0, n, n, n), dtype=np.float32)
    net = obstacles[0].net
    if any(ob.net is not net for ob in obstacles):
        raise ValueError("bake_fields: the obstacles come from different models")
    import torch

    axis = np.linspace(-half_m, half_m, n, dtype=np.float32)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    rel = torch.from_numpy(np.stack([x, y, z], axis=-1).reshape(1, -1, 3)).expand(len(obstacles), -1, -1)
    code = torch.from_numpy(np.stack([ob.code for ob in obstacles]).astype(np.float32))
    with torch.inference_mode():
        d = net(rel.contiguous(), code)
    return d.reshape(len(obstacles), n, n, n).numpy()


@dataclass(frozen=True)
class SdfPerceptionConfig:
    """The hull pipeline's steps and tracker (the same clusters, the same tracks) plus the encoder's sampling."""

    hull: HullPerceptionConfig = field(default_factory=HullPerceptionConfig)
    seed: int = 0
    """Seeds the draw of each cluster's ``SDF_POINTS`` points (reset per trial)."""


class SdfPerception:
    """Frame -> tracked learned fields (module docstring); pure and synchronous (time comes in)."""

    def __init__(self, net, cfg: SdfPerceptionConfig | None = None, robot: RobotTable = INDY7):
        self.net, self.cfg = net, cfg or SdfPerceptionConfig()
        self.mask = RobotMask(robot)
        self.tracker = HullTracker(self.cfg.hull.tracker)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.tracker.reset()
        self.rng = np.random.default_rng([self.cfg.seed if seed is None else seed, 5])
        self.fields: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # track id -> (code, origin - hull centroid)

    def encode(self, cluster_points: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Clusters [(n_i, 3)] -> origins (K, 3) and codes (K, C), one encoder call."""
        import torch

        from cobotguard.learn.sdf import SDF_POINTS, sample_cluster

        drawn = [sample_cluster(c, SDF_POINTS, self.rng) for c in cluster_points]
        origins = np.stack([o for o, _ in drawn])
        rel = torch.from_numpy(np.stack([r for _, r in drawn]).astype(np.float32))
        with torch.inference_mode():
            return origins, self.net.encode(rel).numpy()

    def step(self, frame: CameraFrame, q_rad: np.ndarray, tool: Tool | None, stamp_s: float) -> SdfScene:
        """One frame at sensor time ``stamp_s`` with the joints ``q_rad`` (6,) it was taken at and the command's
        tool box (removed from the cloud). An unusable frame leaves the tracks as they are."""
        hcfg = self.cfg.hull.hull
        p = obstacle_points(frame, q_rad, tool, hcfg, self.mask)
        if p is None:
            return SdfScene((), stamp_s, ok=False)
        cl = clusters(p, hcfg)
        cam, z0 = np.asarray(frame.p_base_cam_m, dtype=float), float(self.mask.robot.table.upper_m[2])
        hulls = [hull_obstacle(cluster_hull(c, cam, hcfg, z0), stamp_s) for c in cl]
        if not all(h.finite() for h in hulls):
            return SdfScene((), stamp_s, ok=False)
        tracked = self.tracker.update(hulls, stamp_s)
        if cl:
            origins, codes = self.encode(cl)
            index = {id(h): j for j, h in enumerate(hulls)}
            for t in self.tracker.tracks:
                j = index.get(id(t.hull)) if t.misses == 0 else None
                if j is not None:  # the track took cluster j this frame
                    self.fields[t.track_id] = (codes[j], origins[j] - hulls[j].centroid)
        live = {t.track_id for t in self.tracker.tracks}
        self.fields = {k: v for k, v in self.fields.items() if k in live}
        out = []
        for h in tracked:
            code, offset = self.fields[h.track_id]
            out.append(SdfObstacle(h.centroid + offset, code, h.velocity, stamp_s, h.track_id, self.net))
        return SdfScene(tuple(out), stamp_s, points=len(p))
