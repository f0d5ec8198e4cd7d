"""Signed distances from points to the sim's obstacle shapes and the table top, batched in torch over samples
and horizon steps, for the MPPI baseline's collision cost (:mod:`cobotguard.control.mppi_costs`).

The same shapes and sign as :mod:`cobotguard.control.distance` (numpy, with normals, for APF) and
:mod:`cobotguard.sim.esdf`: negative inside, the exact Euclidean distance outside, the depth to the nearest face
inside; ``tests/test_mppi.py`` pins these to ``control/distance.py``. MPPI needs no gradient, so no normals.

Moving obstacles: :class:`SceneTensors` keeps each obstacle's centre now and its velocity; a query at horizon
times ``t_s`` (H,) moves the centres along their velocity (the ground truth's constant-velocity model), or keeps
them where they are when the scene was built with ``predict_motion=False``.

Convex hulls from the point cloud (:class:`cobotguard.perception.hull.HullObstacle`): each is replaced by its
bounding **k-DOP**, the intersection of the half-spaces ``u_k . x <= h_k`` over 26 fixed directions (a cube's
faces, edges and corners, turned about z to the hull's principal horizontal axis) with ``h_k`` the hull's support
``max_v u_k . v``. It contains the hull (so it errs on the safe side), is exact for an upright box of that yaw,
and has 26 planes whatever the point cloud, so the batched cost stays bounded (the hulls have 50-250 triangles).
Its signed distance is taken as ``max_k (u_k . x - h_k)``: exact inside and in front of a face, a lower bound of
the true distance near an edge or corner (again the safe side). A moving hull's planes move with its velocity:
``h_k + u_k . v t``.

Learned fields (:class:`cobotguard.perception.sdf.SdfObstacle`, ReDSDF): each is baked on a cube grid about its
origin (``perception.sdf.bake_fields``, 3 cm cells, +-0.45 m) and looked up trilinearly (``grid_sample``). Outside
the cube, ``e`` from it, the larger of two lower bounds of a distance field: ``e`` itself (the obstacle lies in its
cube: a cluster is at most the size the field was trained on) and the border value minus ``e`` (a distance changes
at most 1 m per m): the safe side, continuous at the faces. The grid moves with the field's tracked velocity, as the
hulls' planes do.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cobotguard.perception.hull import HullObstacle
from cobotguard.perception.sdf import FIELD_GRID_HALF_M, SdfObstacle, bake_fields
from cobotguard.robot.table import TableTop
from cobotguard.scenario import Obstacle


def kdop_directions() -> np.ndarray:
    """(26, 3) unit directions: the faces, edges and corners of a cube about its centre."""
    d = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if (x, y, z) != (0, 0, 0)],
                 dtype=float)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def principal_yaw(points: np.ndarray) -> float:
    """The yaw [rad] of the principal axis of points (N, 3) projected on the xy plane (0 for a round cloud)."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    w, v = np.linalg.eigh(xy.T @ xy)
    return float(np.arctan2(v[1, 1], v[0, 1]))


def hull_kdop(hull: HullObstacle) -> tuple[np.ndarray, np.ndarray]:
    """A hull -> its bounding k-DOP (module docstring): directions (26, 3) and supports (26,) [m]."""
    c, s = np.cos(principal_yaw(hull.vertices)), np.sin(principal_yaw(hull.vertices))
    U = kdop_directions() @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T  # R_z(yaw) u
    return U, (hull.vertices @ U.T).max(axis=0)


def _combine(qx: torch.Tensor, qy: torch.Tensor, qz: torch.Tensor | None = None) -> torch.Tensor:
    """Per-axis ``|p_local| - h`` -> signed distance of the box (or, without ``qz``, the slab) they describe:
    the length of the positive parts outside, the largest (negative) one inside."""
    if qz is None:
        return torch.hypot(qx.clamp(min=0.0), qy.clamp(min=0.0)) + torch.maximum(qx, qy).clamp(max=0.0)
    outside = (qx.clamp(min=0.0).square() + qy.clamp(min=0.0).square() + qz.clamp(min=0.0).square()).sqrt()
    return outside + torch.maximum(torch.maximum(qx, qy), qz).clamp(max=0.0)


def _box(x, y, z, centre: torch.Tensor, half: torch.Tensor, yaw: torch.Tensor | None) -> torch.Tensor:
    """Components (...) of the points, centre (..., 3) broadcastable -> signed distance to the box; ``yaw`` None:
    axis-aligned (the table top)."""
    dx, dy = x - centre[..., 0], y - centre[..., 1]
    if yaw is not None:  # the point in the box frame: R_z(-yaw) d
        c, s = torch.cos(yaw), torch.sin(yaw)
        dx, dy = c * dx + s * dy, c * dy - s * dx
    return _combine(dx.abs() - half[0], dy.abs() - half[1], (z - centre[..., 2]).abs() - half[2])


def _cylinder(x, y, z, centre: torch.Tensor, radius: torch.Tensor, half_height: torch.Tensor) -> torch.Tensor:
    """The box case in the (radial, z) half-plane of an upright cylinder."""
    return _combine(torch.hypot(x - centre[..., 0], y - centre[..., 1]) - radius,
                    (z - centre[..., 2]).abs() - half_height)


def box_sdf(points: torch.Tensor, centre: torch.Tensor, half: torch.Tensor, yaw: float | torch.Tensor = 0.0
            ) -> torch.Tensor:
    """Points (..., 3) [m] -> signed distance (...) to a box: centre (..., 3) broadcastable to the points, half
    sizes (3,), rotated ``yaw`` rad about z."""
    yaw = torch.as_tensor(yaw, device=points.device, dtype=points.dtype)
    return _box(*points.unbind(-1), centre, half, yaw)


def cylinder_sdf(points: torch.Tensor, centre: torch.Tensor, radius: float | torch.Tensor,
                 half_height: float | torch.Tensor) -> torch.Tensor:
    """Points (..., 3) [m] -> signed distance (...) to an upright cylinder (centre (..., 3) broadcastable, radius,
    half its height)."""
    kw = dict(device=points.device, dtype=points.dtype)
    return _cylinder(*points.unbind(-1), centre, torch.as_tensor(radius, **kw), torch.as_tensor(half_height, **kw))


@dataclass(frozen=True)
class SceneTensors:
    """The obstacles and the table top as tensors on one device. Boxes: centre now ``box_c`` (Mb, 3), velocity
    ``box_v`` (Mb, 3) [m/s], half sizes ``box_h`` (Mb, 3), yaw ``box_yaw`` (Mb,); cylinders likewise with radius
    ``cyl_r`` and half height ``cyl_hh``; the table as a box (centre, half sizes), or None."""

    box_c: torch.Tensor
    box_v: torch.Tensor
    box_h: torch.Tensor
    box_yaw: torch.Tensor
    cyl_c: torch.Tensor
    cyl_v: torch.Tensor
    cyl_r: torch.Tensor
    cyl_hh: torch.Tensor
    table: tuple[torch.Tensor, torch.Tensor] | None
    hull_u: torch.Tensor | None = None  # (Mh, 26, 3) k-DOP directions of the hulls
    hull_h: torch.Tensor | None = None  # (Mh, 26) their supports now [m]
    hull_v: torch.Tensor | None = None  # (Mh, 3) their velocities [m/s]
    field_grid: torch.Tensor | None = None  # (Mf, 1, D, D, D) learned fields baked about their origins, [z, y, x]
    field_c: torch.Tensor | None = None  # (Mf, 3) their origins now [m]
    field_v: torch.Tensor | None = None  # (Mf, 3) their velocities [m/s]
    field_half_m: float = FIELD_GRID_HALF_M

    @property
    def shapes(self) -> int:
        hulls = 0 if self.hull_u is None else len(self.hull_u)
        fields = 0 if self.field_grid is None else len(self.field_grid)
        return len(self.box_c) + len(self.cyl_c) + hulls + fields + (self.table is not None)


def scene_tensors(obstacles: Sequence[Obstacle | HullObstacle | SdfObstacle], table: TableTop | None,
                  device: torch.device | str, dtype: torch.dtype, predict_motion: bool = True,
                  bake: Callable[[list[SdfObstacle]], np.ndarray] = bake_fields) -> SceneTensors:
    """Obstacles as they are now (``position`` = the current centre, ``velocity`` their ground-truth velocity)
    -> :class:`SceneTensors`; ``predict_motion=False`` zeroes the velocities (each obstacle stays put over the
    horizon). Learned fields are baked by ``bake`` (default ``bake_fields``; a caller may cache per code)."""
    def t(x, shape):
        return torch.tensor(np.asarray(x, dtype=float).reshape(shape), device=device, dtype=dtype)

    fields = [ob for ob in obstacles if isinstance(ob, SdfObstacle)]
    hulls = [ob for ob in obstacles if isinstance(ob, HullObstacle)]
    shapes = [ob for ob in obstacles if not isinstance(ob, (HullObstacle, SdfObstacle))]
    boxes = [ob for ob in shapes if ob.shape == "box"]
    cyls = [ob for ob in shapes if ob.shape == "cylinder"]
    scale = 1.0 if predict_motion else 0.0
    kdops = [hull_kdop(h) for h in hulls]
    tab = None
    if table is not None:
        lo, hi = np.asarray(table.lower_m), np.asarray(table.upper_m)
        tab = (t((lo + hi) / 2.0, (3,)), t((hi - lo) / 2.0, (3,)))
    return SceneTensors(
        box_c=t([ob.position for ob in boxes], (-1, 3)), box_v=t([ob.velocity for ob in boxes], (-1, 3)) * scale,
        box_h=t([np.asarray(ob.size) / 2.0 for ob in boxes], (-1, 3)), box_yaw=t([ob.yaw for ob in boxes], (-1,)),
        cyl_c=t([ob.position for ob in cyls], (-1, 3)), cyl_v=t([ob.velocity for ob in cyls], (-1, 3)) * scale,
        cyl_r=t([ob.size[0] for ob in cyls], (-1,)), cyl_hh=t([ob.size[1] / 2.0 for ob in cyls], (-1,)),
        table=tab, hull_u=t([u for u, _ in kdops], (-1, 26, 3)), hull_h=t([h for _, h in kdops], (-1, 26)),
        hull_v=t([ob.velocity for ob in hulls], (-1, 3)) * scale,
        **({} if not fields else {
            "field_grid": torch.as_tensor(bake(fields), device=device, dtype=dtype).unsqueeze(1),
            "field_c": t([ob.origin for ob in fields], (-1, 3)),
            "field_v": t([ob.velocity for ob in fields], (-1, 3)) * scale}))


def field_sdf(points: torch.Tensor, grid: torch.Tensor, centre: torch.Tensor, half_m: float) -> torch.Tensor:
    """Points (..., 3) -> the baked field ``grid`` (1, D, D, D), [z, y, x] about ``centre`` (..., 3) broadcastable:
    trilinear inside the cube; outside, at distance ``e`` from it, ``max(e, v_border - e)`` (module docstring)."""
    rel = points - centre
    inside = rel.clamp(-half_m, half_m)
    e = (rel - inside).norm(dim=-1)
    g = (inside / half_m).reshape(1, -1, 1, 1, 3)  # grid_sample's (x, y, z) in [-1, 1]
    v = torch.nn.functional.grid_sample(grid.unsqueeze(0), g, mode="bilinear", padding_mode="border",
                                        align_corners=True).reshape(rel.shape[:-1])
    return torch.where(e > 0, torch.maximum(e, v - e), v)


def scene_min_sdf(points: torch.Tensor, scene: SceneTensors, t_s: torch.Tensor, table_mask: torch.Tensor | None = None
                  ) -> torch.Tensor:
    """Points (N, H, P, 3) at horizon times ``t_s`` (H,) [s from now] -> the smallest signed distance (N, H, P) to
    any shape, each obstacle at ``c + v t``; +inf where no shape is. ``table_mask`` (P,) bool: the points that
    the table top counts for (default all).

    One shape at a time, keeping a running minimum: the (N, H, P) temporaries stay the only large tensors."""
    x, y, z = points.permute(3, 0, 1, 2).contiguous()  # each (N, H, P), contiguous for the element-wise passes
    out = torch.full_like(x, float("inf"))
    tt = t_s.view(-1, 1, 1)  # (H, 1, 1) against centres (3,): (H, 1, 3), broadcast over (N, H, P)
    for i in range(len(scene.box_c)):
        c = (scene.box_c[i] + scene.box_v[i] * tt).unsqueeze(0)  # (1, H, 1, 3)
        out = torch.minimum(out, _box(x, y, z, c, scene.box_h[i], scene.box_yaw[i]))
    for i in range(len(scene.cyl_c)):
        c = (scene.cyl_c[i] + scene.cyl_v[i] * tt).unsqueeze(0)
        out = torch.minimum(out, _cylinder(x, y, z, c, scene.cyl_r[i], scene.cyl_hh[i]))
    for i in range(0 if scene.hull_u is None else len(scene.hull_u)):
        U = scene.hull_u[i]  # (26, 3)
        h = scene.hull_h[i] + (U @ scene.hull_v[i]) * t_s.view(-1, 1)  # (H, 26): the planes moved to each step
        out = torch.minimum(out, (torch.matmul(points, U.T) - h[None, :, None]).amax(dim=-1))
    for i in range(0 if scene.field_grid is None else len(scene.field_grid)):
        c = (scene.field_c[i] + scene.field_v[i] * tt).unsqueeze(0)  # (1, H, 1, 3)
        out = torch.minimum(out, field_sdf(points, scene.field_grid[i], c, scene.field_half_m))
    if scene.table is not None:
        d = _box(x, y, z, scene.table[0], scene.table[1], None)
        if table_mask is not None:
            d = torch.where(table_mask, d, torch.full_like(d, float("inf")))
        out = torch.minimum(out, d)
    return out
