"""Analytic signed distance (ESDF) from points to the sim's ground-truth scene (numpy, vectorized).

Negative inside, positive outside, exact Euclidean distance for points outside (and exact depth for
points inside) a box rotated about z (``yaw``), an upright cylinder and the table top. The scene is
the union of shapes, so its distance is the minimum over them. Used for the Table I tool-region cost
(ESDF at the tool box's 8 corners < ``INDY7.tool_margin_m``) and as the reference for learned ESDFs later.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cobotguard.robot.table import INDY7, TableTop
from cobotguard.scenario import Obstacle


def _combine(q: np.ndarray) -> np.ndarray:
    """(N, k) per-axis distances ``|p| - h`` -> (N,) signed distance of the box/slab they describe."""
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def box_sdf(points: np.ndarray, center, half_extents, yaw: float = 0.0) -> np.ndarray:
    """(N, 3) points [m] -> (N,) signed distance to a box (centre (3,), half sizes (3,), rotated ``yaw``
    rad about z)."""
    d = np.asarray(points, dtype=float).reshape(-1, 3) - np.asarray(center, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    # point in the box frame: R_z(-yaw) d
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    return _combine(np.abs(local) - np.asarray(half_extents, dtype=float))


def cylinder_sdf(points: np.ndarray, center, radius: float, height: float) -> np.ndarray:
    """(N, 3) points [m] -> (N,) signed distance to an upright cylinder (centre (3,), radius, full height)."""
    d = np.asarray(points, dtype=float).reshape(-1, 3) - np.asarray(center, dtype=float)
    q = np.stack([np.hypot(d[:, 0], d[:, 1]) - radius, np.abs(d[:, 2]) - height / 2.0], axis=1)
    return _combine(q)


def obstacle_sdf(points: np.ndarray, obstacle: Obstacle, t_s: float = 0.0) -> np.ndarray:
    """(N, 3) -> (N,) signed distance to one scenario obstacle at time ``t_s``."""
    c = obstacle.position_at(t_s)
    if obstacle.shape == "box":
        return box_sdf(points, c, np.asarray(obstacle.size) / 2.0, obstacle.yaw)
    r, h = obstacle.size
    return cylinder_sdf(points, c, r, h)


def table_sdf(points: np.ndarray, table: TableTop = INDY7.table) -> np.ndarray:
    lo, hi = np.asarray(table.lower_m), np.asarray(table.upper_m)
    return box_sdf(points, (lo + hi) / 2.0, (hi - lo) / 2.0)


def scene_sdf(points: np.ndarray, obstacles: Sequence[Obstacle], t_s: float = 0.0,
              table: TableTop | None = INDY7.table) -> np.ndarray:
    """(N, 3) points in base [m] -> (N,) signed distance to the union of ``obstacles`` (at ``t_s``) and the
    table top (``table=None`` leaves it out). ``inf`` where the scene is empty."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    out = np.full(len(pts), np.inf)
    if table is not None:
        out = np.minimum(out, table_sdf(pts, table))
    for ob in obstacles:
        out = np.minimum(out, obstacle_sdf(pts, ob, t_s))
    return out


def box_corners(T_base_frame: np.ndarray, size, offset) -> np.ndarray:
    """The 8 corners (8, 3) in base of a box of full ``size`` centred at ``offset`` in a frame at
    ``T_base_frame`` (4, 4) -- e.g. the tool region in the TCP frame."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    local = np.asarray(offset, dtype=float) + signs * (np.asarray(size, dtype=float) / 2.0)
    return local @ T_base_frame[:3, :3].T + T_base_frame[:3, 3]
