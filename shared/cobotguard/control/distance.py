"""Analytic distance and outward normal from points to the sim's obstacle shapes (numpy, vectorized): for the
APF baseline's repulsive terms (:mod:`cobotguard.control.apf`), which need the gradient of the distance as well
as its value.

Signed like :mod:`cobotguard.sim.esdf` (the reference the tests pin these to): negative inside, the exact
Euclidean distance outside, the depth to the nearest face inside. The normal ``n`` (unit, (N, 3), base frame)
points from the shape toward the point (the direction the point must move to get away: grad of the distance).
Obstacles are taken as they are now (``SimWorld.current_obstacles``: ``position`` is the current centre), or
are convex hulls from the point cloud (:class:`cobotguard.perception.hull.HullObstacle`, moved to now): exact
distances to their triangles (:func:`hull_distance`), or learned fields (:class:`cobotguard.perception.sdf.
SdfObstacle`): their model's distance and normal (:func:`cobotguard.perception.sdf.sdf_distances`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cobotguard.perception.hull import HullObstacle
from cobotguard.perception.sdf import SdfObstacle, sdf_distances
from cobotguard.robot.table import INDY7, TableTop
from cobotguard.scenario import Obstacle

_EPS = 1e-12


def _unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Rows of ``v`` (N, k) normalised; rows of (near) zero length get ``fallback`` (k,)."""
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return np.where(n > _EPS, v / np.maximum(n, _EPS), fallback)


def box_distance(points: np.ndarray, center, half_extents, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points [m] -> signed distance (N,) and outward normal (N, 3) of a box (centre (3,), half sizes
    (3,), rotated ``yaw`` rad about z)."""
    d = np.asarray(points, dtype=float).reshape(-1, 3) - np.asarray(center, dtype=float)
    h = np.asarray(half_extents, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)  # R_z(-yaw) d
    q = np.abs(local) - h
    outside = (q > 0).any(axis=1)
    diff = local - np.clip(local, -h, h)  # point minus its closest point on the box (zero inside)
    dist = np.where(outside, np.linalg.norm(diff, axis=1), q.max(axis=1))
    # inside: out through the nearest face (the axis of least depth)
    k = q.argmax(axis=1)
    face = np.zeros_like(local)
    face[np.arange(len(local)), k] = np.where(local[np.arange(len(local)), k] >= 0, 1.0, -1.0)
    n_local = np.where(outside[:, None], _unit(diff, np.array([0.0, 0.0, 1.0])), face)
    n = np.stack([c * n_local[:, 0] - s * n_local[:, 1], s * n_local[:, 0] + c * n_local[:, 1], n_local[:, 2]],
                 axis=1)  # R_z(yaw) n_local
    return dist, n


def cylinder_distance(points: np.ndarray, center, radius: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points [m] -> signed distance (N,) and outward normal (N, 3) of an upright cylinder (centre (3,),
    radius, full height): the box case in the (radial, z) half-plane."""
    d = np.asarray(points, dtype=float).reshape(-1, 3) - np.asarray(center, dtype=float)
    rho = np.hypot(d[:, 0], d[:, 1])
    u = _unit(d[:, :2], np.array([1.0, 0.0]))  # radial direction (any on the axis)
    q = np.stack([rho - radius, np.abs(d[:, 2]) - height / 2.0], axis=1)
    outside = (q > 0).any(axis=1)
    diff = np.stack([np.maximum(q[:, 0], 0.0), d[:, 2] - np.clip(d[:, 2], -height / 2.0, height / 2.0)], axis=1)
    dist = np.where(outside, np.linalg.norm(diff, axis=1), q.max(axis=1))
    side = q[:, 0] >= q[:, 1]
    n2 = np.where(outside[:, None], _unit(diff, np.array([0.0, 1.0])),
                  np.where(side[:, None], np.array([1.0, 0.0]), np.stack([np.zeros_like(rho),
                                                                            np.sign(d[:, 2]) + (d[:, 2] == 0)], 1)))
    n = np.concatenate([n2[:, :1] * u, n2[:, 1:]], axis=1)
    return dist, n


def _segment_closest(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Points (N, 3), segments (E, 3) -> (N, E, 3) the closest point of each segment to each point."""
    ab = b - a
    t = np.einsum("nek,ek->ne", x[:, None] - a[None], ab) / np.maximum(np.sum(ab * ab, axis=1), _EPS)
    return a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]


def hull_distance(points: np.ndarray, hull: HullObstacle) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points [m] -> signed distance (N,) and outward normal (N, 3) of a convex hull, exact.

    Inside (every half-space holds): the largest ``n . x + d`` (the nearest face plane, which for a convex body
    is the distance to its boundary) and that face's normal. Outside: the closest point of the boundary lies in
    a face the point is in front of (its projection inside that triangle) or on an edge, so the distance is the
    smallest of those; the normal points from the closest point to the point."""
    x = np.asarray(points, dtype=float).reshape(-1, 3)
    n, d = hull.planes[:, :3], hull.planes[:, 3]
    s = x @ n.T + d  # (N, T) signed plane distances
    inside = (s <= 0).all(axis=1)
    V = hull.vertices
    A, B, C = (V[hull.triangles[:, k]] for k in range(3))  # (T, 3) each
    proj = x[:, None] - s[..., None] * n[None]  # (N, T, 3) onto each face plane
    # barycentric inside test of the projection: on the inner side of each edge, within the face's plane
    in_face = s > 0
    for P, Q in ((A, B), (B, C), (C, A)):
        in_face &= np.einsum("ntk,tk->nt", np.cross(Q - P, proj - P[None]), n) >= -1e-12
    face_d = np.where(in_face, s, np.inf)
    edges = np.unique(np.sort(np.concatenate([hull.triangles[:, [0, 1]], hull.triangles[:, [1, 2]],
                                              hull.triangles[:, [2, 0]]]), axis=1), axis=0)
    closest_e = _segment_closest(x, V[edges[:, 0]], V[edges[:, 1]])  # (N, E, 3)
    edge_d = np.linalg.norm(x[:, None] - closest_e, axis=2)
    k_face, k_edge = face_d.argmin(axis=1), edge_d.argmin(axis=1)
    rows = np.arange(len(x))
    use_face = face_d[rows, k_face] <= edge_d[rows, k_edge]
    closest = np.where(use_face[:, None], proj[rows, k_face], closest_e[rows, k_edge])
    out_d = np.minimum(face_d[rows, k_face], edge_d[rows, k_edge])
    out_n = _unit(x - closest, np.array([0.0, 0.0, 1.0]))
    out_n = np.where(use_face[:, None], n[k_face], out_n)  # exact on a face (no division by a small distance)
    k_in = s.argmax(axis=1)
    dist = np.where(inside, s[rows, k_in], out_d)
    normal = np.where(inside[:, None], n[k_in], out_n)
    return dist, normal


def obstacle_distance(points: np.ndarray, obstacle: Obstacle | HullObstacle) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) -> distance (N,) and normal (N, 3) of one obstacle at its ``position`` (its centre now), or of a
    convex hull where it is."""
    if isinstance(obstacle, HullObstacle):
        return hull_distance(points, obstacle)
    c = np.asarray(obstacle.position, dtype=float)
    if obstacle.shape == "box":
        return box_distance(points, c, np.asarray(obstacle.size) / 2.0, obstacle.yaw)
    r, h = obstacle.size
    return cylinder_distance(points, c, r, h)


def table_distance(points: np.ndarray, table: TableTop = INDY7.table) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(table.lower_m), np.asarray(table.upper_m)
    return box_distance(points, (lo + hi) / 2.0, (hi - lo) / 2.0)


def scene_distances(points: np.ndarray, obstacles: Sequence[Obstacle | HullObstacle | SdfObstacle],
                    table: TableTop | None = INDY7.table) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points -> distances (M, N) and normals (M, N, 3) to each of the M shapes: the obstacles in order,
    then the table top (``table=None`` leaves it out)."""
    parts = [None if isinstance(ob, SdfObstacle) else obstacle_distance(points, ob) for ob in obstacles]
    fields = [ob for ob in obstacles if isinstance(ob, SdfObstacle)]
    if fields:  # the learned fields in one network call
        d, n = sdf_distances(points, fields)
        it = iter(zip(d, n))
        parts = [next(it) if p is None else p for p in parts]
    if table is not None:
        parts.append(table_distance(points, table))
    n = len(np.asarray(points).reshape(-1, 3))
    if not parts:
        return np.zeros((0, n)), np.zeros((0, n, 3))
    return np.stack([p[0] for p in parts]), np.stack([p[1] for p in parts])
