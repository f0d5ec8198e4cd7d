"""Convex-hull perception, the baselines' second perception variant (issue 12; the paper's Sections IV-E/IV-F):
depth frame -> points in base -> obstacle points -> Euclidean clusters -> one convex hull per cluster, for the
APF and MPPI baselines (:mod:`cobotguard.perception.tracking` then tracks the hulls' centroids with a Kalman
filter). Pure numpy + scipy; no torch, no Warp.

Per frame (:func:`obstacle_points`, :func:`clusters`, :func:`cluster_hull`), all in the base frame [m]:

1. **Points**: every pixel with a return in range, deprojected exactly as the voxelizers do
   (:func:`cobotguard.perception.reference.points`), optionally on a strided frame (``HullConfig.stride``).
2. **Crop** to the perception workspace (``INDY7.workspace``), and drop the **table**: points below
   ``table_clearance_m`` above its top (z = 0; the sensor noise at the table is ~2 mm at 1.2 m).
3. **Robot and tool removed by the known geometry**: points within ``robot_margin_m`` of a body collision sphere
   (:mod:`cobotguard.robot.spheres`, every link, at the joint angles of the frame) or inside the tool box
   (the command's, on the TCP) grown by ``tool_margin_m``. The margins cover the sphere model's misses at the
   cylinders' rims (0.12 r) and the depth noise.
4. **Voxel downsampling** to one point per ``downsample_m`` cube (the first in pixel order), so that the
   clustering cost depends on the occupied volume, not on the camera's resolution or distance.
5. **Euclidean clustering**: points closer than ``cluster_radius_m`` are linked (``cKDTree.query_pairs``), the
   clusters are the connected components (``scipy.sparse.csgraph``); fewer than ``min_cluster_points`` points is
   noise (a depth speckle, a sliver of the arm the margins missed).
6. **Hull** per cluster: the camera sees only an obstacle's front faces, so the visible surface is completed by
   two rules for objects that stand on the table, before ``scipy.spatial.ConvexHull``: each hull vertex is
   also pushed ``shadow_depth_m`` further along its camera ray (the hidden back), and all are projected onto the
   table top (the space under what is seen). A cluster whose completed hull is still degenerate (qhull fails:
   all points on a plane) becomes its bounding box grown by half the cluster radius. The hull is kept as
   vertices, triangles and the triangles' half-spaces ``n . x + d <= 0`` (unit outward ``n``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from cobotguard.interface.commands import Tool
from cobotguard.perception.frame import CameraFrame
from cobotguard.perception.reference import points as frame_points
from cobotguard.robot.kinematics import link_transforms
from cobotguard.robot.spheres import link_spheres
from cobotguard.robot.table import INDY7, RobotTable


@dataclass(frozen=True)
class HullConfig:
    """The per-frame steps' parameters (module docstring), lengths in metres."""

    stride: int = 1  # pixel stride of the frame before deprojection (1: every pixel)
    table_clearance_m: float = 0.01  # points below this height above the table top are the table
    robot_margin_m: float = 0.03  # around each body collision sphere
    tool_margin_m: float = 0.02  # around the tool box
    downsample_m: float = 0.01  # one point per cube of this size
    cluster_radius_m: float = 0.03  # the Euclidean clustering's link distance (the usual 2-5 cm)
    min_cluster_points: int = 10  # after downsampling: ~10 cm^2 of surface at 1 cm (an obstacle the arm hides)
    shadow_depth_m: float = 0.03  # the hidden back: each vertex also this far further along its camera ray
    extrude_to_table: bool = True  # the hull reaches down to the table top
    min_return_fraction: float = 0.05  # a frame with fewer returns is a blind camera, not an empty scene

    def __post_init__(self) -> None:
        if self.stride < 1 or self.min_cluster_points < 4:
            raise ValueError("HullConfig.stride must be >= 1 and min_cluster_points >= 4 (a hull needs 4)")
        for name in ("downsample_m", "cluster_radius_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"HullConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("table_clearance_m", "robot_margin_m", "tool_margin_m", "shadow_depth_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"HullConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.min_return_fraction < 1:
            raise ValueError("HullConfig.min_return_fraction must be in [0, 1)")


@dataclass(frozen=True)
class HullObstacle:
    """A convex obstacle in base at time ``stamp_s``: ``vertices`` (V, 3) [m], ``triangles`` (T, 3) indices into
    them, ``planes`` (T, 4): per triangle ``(n, d)`` with ``n . x + d <= 0`` inside (unit outward n);
    ``velocity`` (3,) [m/s] (the track's Kalman estimate; zero for a single frame's hull); ``track_id`` (-1:
    untracked)."""

    vertices: np.ndarray
    triangles: np.ndarray
    planes: np.ndarray
    velocity: np.ndarray
    stamp_s: float
    track_id: int = -1

    @property
    def centroid(self) -> np.ndarray:
        """(3,) the mean of the vertices."""
        return self.vertices.mean(axis=0)

    def moved(self, dt_s: float, offset_m: np.ndarray | None = None) -> HullObstacle:
        """The hull translated by ``velocity * dt_s`` (plus ``offset_m`` (3,)), stamped ``stamp_s + dt_s``."""
        shift = self.velocity * dt_s + (0.0 if offset_m is None else np.asarray(offset_m, dtype=float))
        planes = self.planes.copy()
        planes[:, 3] -= planes[:, :3] @ shift  # n . (x - s) + d = n . x + (d - n . s)
        return replace(self, vertices=self.vertices + shift, planes=planes, stamp_s=self.stamp_s + dt_s)

    def finite(self) -> bool:
        return bool(np.isfinite(self.vertices).all() and np.isfinite(self.planes).all()
                    and np.isfinite(self.velocity).all() and np.isfinite(self.stamp_s))


class RobotMask:
    """The robot's own geometry in the point cloud: every link's collision spheres and the tool box."""

    def __init__(self, robot: RobotTable = INDY7):
        self.robot = robot
        self.links, self.local, self.radius = link_spheres(robot, tuple(link.name for link in robot.links))

    def keep(self, p: np.ndarray, q_rad: np.ndarray, tool: Tool | None, cfg: HullConfig) -> np.ndarray:
        """(N,) bool: points ``p`` (N, 3) in base that are not the robot at ``q_rad`` (6,) or the tool box."""
        T = link_transforms(q_rad, self.robot)
        R = np.stack([T[n][:3, :3] for n in self.links])
        centres = np.einsum("sij,sj->si", R, self.local) + np.stack([T[n][:3, 3] for n in self.links])
        reach = (self.radius + cfg.robot_margin_m) ** 2
        keep = np.ones(len(p), dtype=bool)
        for c, r2 in zip(centres, reach):  # 50-odd spheres: a loop keeps the temporaries at (N,)
            keep &= np.sum((p - c) ** 2, axis=1) > r2
        if tool is not None:
            T_tcp = T["tcp"]
            local = (p - T_tcp[:3, 3]) @ T_tcp[:3, :3] - np.asarray(tool.offset)
            half = np.asarray(tool.size) / 2.0 + cfg.tool_margin_m
            keep &= ~(np.abs(local) <= half).all(axis=1)
        return keep


def obstacle_points(frame: CameraFrame, q_rad: np.ndarray, tool: Tool | None, cfg: HullConfig, mask: RobotMask
                    ) -> np.ndarray | None:
    """Steps 1-4: the frame's obstacle points (N, 3) float64 in base, or None for a frame that cannot be used:
    non-finite points or joint angles, or fewer returns than ``min_return_fraction`` of its pixels."""
    if cfg.stride > 1:
        frame = frame.strided(cfg.stride)
    p = frame_points(frame).astype(np.float64)
    q = np.asarray(q_rad, dtype=float)
    blind = len(p) < cfg.min_return_fraction * frame.depth_raw.size
    if blind or not (np.isfinite(p).all() and np.isfinite(q).all()):
        return None
    ws = mask.robot.workspace
    lo, hi = np.asarray(ws.lower_m), np.asarray(ws.upper_m)
    lo = np.maximum(lo, [-np.inf, -np.inf, mask.robot.table.upper_m[2] + cfg.table_clearance_m])
    p = p[((p >= lo) & (p <= hi)).all(axis=1)]
    p = p[mask.keep(p, q, tool, cfg)]
    if len(p) == 0:
        return p
    _, first = np.unique(np.floor(p / cfg.downsample_m).astype(np.int64), axis=0, return_index=True)
    return p[np.sort(first)]


def clusters(p: np.ndarray, cfg: HullConfig) -> list[np.ndarray]:
    """Step 5: points (N, 3) -> the clusters' points [(n_i, 3)], each >= ``min_cluster_points``, largest first."""
    if len(p) < cfg.min_cluster_points:
        return []
    pairs = cKDTree(p).query_pairs(cfg.cluster_radius_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs), dtype=bool), (pairs[:, 0], pairs[:, 1])), shape=(len(p), len(p)))
    _, label = connected_components(graph, directed=False)
    sizes = np.bincount(label)
    keep = [k for k in np.argsort(-sizes, kind="stable") if sizes[k] >= cfg.min_cluster_points]
    return [p[label == k] for k in keep]


def _box_hull(p: np.ndarray, pad_m: float) -> ConvexHull:
    lo, hi = p.min(axis=0) - pad_m, p.max(axis=0) + pad_m
    return ConvexHull(np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]))


def hull_obstacle(hull: ConvexHull, stamp_s: float, velocity=(0.0, 0.0, 0.0), track_id: int = -1) -> HullObstacle:
    """A scipy ``ConvexHull`` -> :class:`HullObstacle`: its vertices re-indexed, each triangle turned
    counter-clockwise about its outward normal (qhull's facet equations are unit-normal and outward, its simplices'
    order is not), which the distance's in-face test relies on."""
    index = np.full(len(hull.points), -1)
    index[hull.vertices] = np.arange(len(hull.vertices))
    V, tri = np.asarray(hull.points[hull.vertices], dtype=float), index[hull.simplices]
    planes = np.asarray(hull.equations, dtype=float)
    a, b, c = V[tri[:, 0]], V[tri[:, 1]], V[tri[:, 2]]
    flip = np.einsum("tk,tk->t", np.cross(b - a, c - a), planes[:, :3]) < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return HullObstacle(V, tri, planes, np.asarray(velocity, dtype=float), float(stamp_s), track_id)


def cluster_hull(p: np.ndarray, camera_m: np.ndarray, cfg: HullConfig, table_z_m: float = 0.0) -> ConvexHull:
    """Step 6: one cluster's points (n, 3) seen from ``camera_m`` (3,) -> its completed convex hull."""
    try:
        v = p[ConvexHull(p).vertices]
    except QhullError:  # flat (one face seen head-on) or collinear: the completion below may give it volume
        v = p
    ray = v - camera_m
    back = v + cfg.shadow_depth_m * ray / np.linalg.norm(ray, axis=1, keepdims=True)
    back[:, 2] = np.maximum(back[:, 2], table_z_m)  # a ray that goes on down ends at the table
    parts = [v, back]
    if cfg.extrude_to_table:
        floor = np.concatenate(parts)
        floor[:, 2] = table_z_m
        parts.append(floor)
    try:
        return ConvexHull(np.concatenate(parts))
    except QhullError:  # still flat
        return _box_hull(p, cfg.cluster_radius_m / 2.0)


def frame_hulls(frame: CameraFrame, q_rad: np.ndarray, tool: Tool | None, stamp_s: float, cfg: HullConfig,
                mask: RobotMask) -> list[HullObstacle] | None:
    """Steps 1-6 on one frame: untracked hulls (velocity zero), largest cluster first; None: an unusable frame."""
    p = obstacle_points(frame, q_rad, tool, cfg, mask)
    if p is None:
        return None
    cam, z0 = np.asarray(frame.p_base_cam_m, dtype=float), float(mask.robot.table.upper_m[2])
    return [hull_obstacle(cluster_hull(c, cam, cfg, z0), stamp_s) for c in clusters(p, cfg)]
