"""Batched 2.5D scenes: the table plus yawed boxes and vertical cylinders standing on it, some moving.

A :class:`Scene` is immutable; :func:`move` returns the next one. Unused obstacle slots are *parked* far below
the table (``PARK_Z_M``), so the signed-distance and ray-casting code never needs a mask: parked obstacles are
out of every ray's range and metres away from every query point. Frames: base (table top at z = 0).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from cobotguard.learn.clearance import box_sdf_local, table_sdf  # noqa: F401  (table_sdf re-exported)

from .config import TaskConfig

PARK_Z_M = -50.0


class Scene(NamedTuple):
    """Obstacles of E environments. B box slots, C cylinder slots (either may be 0).

    box_centre (E, B, 3) [m], box_yaw (E, B) [rad], box_half (E, B, 3) [m] half extents,
    box_vel (E, B, 3) [m/s] (z = 0), cyl_centre (E, C, 3), cyl_radius (E, C), cyl_half_h (E, C), cyl_vel (E, C, 3).
    """

    box_centre: torch.Tensor
    box_yaw: torch.Tensor
    box_half: torch.Tensor
    box_vel: torch.Tensor
    cyl_centre: torch.Tensor
    cyl_radius: torch.Tensor
    cyl_half_h: torch.Tensor
    cyl_vel: torch.Tensor


def _uniform(shape, lo, hi, gen: torch.Generator | None, device, dtype=torch.float32) -> torch.Tensor:
    lo_t = torch.as_tensor(lo, device=device, dtype=dtype)
    hi_t = torch.as_tensor(hi, device=device, dtype=dtype)
    return lo_t + (hi_t - lo_t) * torch.rand(shape, generator=gen, device=device, dtype=dtype)


def _count_mask(E: int, n_max: int, count: tuple[int, int], gen, device) -> torch.Tensor:
    """(E, n_max) bool: the first k slots are active, k ~ U{count[0] .. count[1]} per env."""
    k = torch.randint(count[0], count[1] + 1, (E, 1), generator=gen, device=device)
    return torch.arange(n_max, device=device).unsqueeze(0) < k


def sample_scene(cfg: TaskConfig, num_envs: int, gen: torch.Generator | None, device) -> Scene:
    """Draw a fresh scene per env (Section III-D-2: obstacles are randomized each episode)."""
    oc = cfg.obstacles
    E, B, C = num_envs, oc.max_boxes, oc.max_cylinders
    lo, hi = cfg.workspace_lower_m, cfg.workspace_upper_m

    def planar(n: int):
        xy = _uniform((E, n, 2), lo[:2], hi[:2], gen, device)
        speed = _uniform((E, n), *oc.speed_m_s, gen, device)
        heading = _uniform((E, n), 0.0, 2 * torch.pi, gen, device)
        moving = torch.rand((E, n), generator=gen, device=device) < oc.moving_prob
        vel = torch.stack([heading.cos(), heading.sin(), torch.zeros_like(heading)], -1) * (speed * moving)[..., None]
        h = _uniform((E, n), *oc.height_m, gen, device)
        return xy, vel, h

    bxy, bvel, bh = planar(B)
    box_half = torch.cat([_uniform((E, B, 2), oc.box_half_xy_m[0], oc.box_half_xy_m[1], gen, device),
                          (bh / 2).unsqueeze(-1)], -1)
    box_centre = torch.cat([bxy, (bh / 2).unsqueeze(-1)], -1)
    box_yaw = _uniform((E, B), -torch.pi, torch.pi, gen, device)
    cxy, cvel, ch = planar(C)
    cyl_centre = torch.cat([cxy, (ch / 2).unsqueeze(-1)], -1)
    cyl_radius = _uniform((E, C), *oc.cylinder_radius_m, gen, device)
    scene = Scene(box_centre, box_yaw, box_half, bvel, cyl_centre, cyl_radius, ch / 2, cvel)
    return park(scene, _count_mask(E, B, oc.box_count, gen, device), _count_mask(E, C, oc.cylinder_count, gen, device))


def add_crossing(scene: Scene, cfg: TaskConfig, target_pos: torch.Tensor, gen: torch.Generator | None) -> Scene:
    """With probability ``cfg.crossing_prob`` per env, box slot 0 becomes a Table II crossing obstacle: a
    0.08-0.16 m wide, 0.3-0.6 m tall box spawned at the y edge of the workspace farther from the target, level
    with it in x,
    moving toward the target (E, 3) at a speed from ``cfg.crossing_speed_m_s``."""
    E, B = scene.box_centre.shape[:2]
    if B == 0 or cfg.crossing_prob <= 0:
        return scene
    dev = scene.box_centre.device
    lo, hi = cfg.workspace_lower_m, cfg.workspace_upper_m
    on = torch.rand(E, generator=gen, device=dev) < cfg.crossing_prob
    side = torch.where(target_pos[:, 1] > 0, -1.0, 1.0)  # the y edge farther from the target
    x = (target_pos[:, 0] + _uniform((E,), -0.05, 0.05, gen, dev)).clamp(lo[0], hi[0])
    y = torch.where(side < 0, torch.full_like(x, lo[1]), torch.full_like(x, hi[1]))
    h = _uniform((E,), 0.3, 0.6, gen, dev)
    centre = torch.stack([x, y, h / 2], -1)
    half = torch.cat([_uniform((E, 2), 0.04, 0.08, gen, dev), (h / 2)[:, None]], -1)
    d = target_pos[:, :2] - centre[:, :2]
    speed = _uniform((E,), *cfg.crossing_speed_m_s, gen, dev)
    v_xy = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6) * speed[:, None]
    vel = torch.cat([v_xy, torch.zeros(E, 1, device=dev)], -1)
    m = on[:, None]
    return scene._replace(
        box_centre=torch.cat([torch.where(m, centre, scene.box_centre[:, 0]).unsqueeze(1), scene.box_centre[:, 1:]], 1),
        box_half=torch.cat([torch.where(m, half, scene.box_half[:, 0]).unsqueeze(1), scene.box_half[:, 1:]], 1),
        box_vel=torch.cat([torch.where(m, vel, scene.box_vel[:, 0]).unsqueeze(1), scene.box_vel[:, 1:]], 1),
        box_yaw=torch.cat([torch.where(on, torch.zeros_like(x), scene.box_yaw[:, 0]).unsqueeze(1),
                           scene.box_yaw[:, 1:]], 1),
    )


def park(scene: Scene, keep_box: torch.Tensor, keep_cyl: torch.Tensor) -> Scene:
    """Move the slots where ``keep_*`` (E, B) / (E, C) is False far below the table and stop them."""
    park_at = torch.tensor([0.0, 0.0, PARK_Z_M], device=scene.box_centre.device)
    kb, kc = keep_box.unsqueeze(-1), keep_cyl.unsqueeze(-1)
    return scene._replace(
        box_centre=torch.where(kb, scene.box_centre, park_at), box_vel=scene.box_vel * kb,
        cyl_centre=torch.where(kc, scene.cyl_centre, park_at), cyl_vel=scene.cyl_vel * kc,
    )


def move(scene: Scene, cfg: TaskConfig) -> Scene:
    """Advance obstacles by one control step; a centre leaving the workspace's xy bounds bounces back."""
    dt = cfg.control_dt_s
    lo = torch.tensor(cfg.workspace_lower_m[:2], device=scene.box_centre.device)
    hi = torch.tensor(cfg.workspace_upper_m[:2], device=scene.box_centre.device)

    def bounce(c: torch.Tensor, v: torch.Tensor):
        c = c + v * dt
        xy, vxy = c[..., :2], v[..., :2]
        out = ((xy < lo) & (vxy < 0)) | ((xy > hi) & (vxy > 0))
        vxy = torch.where(out, -vxy, vxy)
        return c, torch.cat([vxy, v[..., 2:]], -1)

    bc, bv = bounce(scene.box_centre, scene.box_vel)
    cc, cv = bounce(scene.cyl_centre, scene.cyl_vel)
    return scene._replace(box_centre=bc, box_vel=bv, cyl_centre=cc, cyl_vel=cv)


def obstacle_sdf(scene: Scene, points: torch.Tensor) -> torch.Tensor:
    """Points (E, P, 3) -> signed distance to the nearest obstacle (E, P) (+inf with no slots); table excluded."""
    E, P = points.shape[:2]
    out = torch.full((E, P), float("inf"), device=points.device, dtype=points.dtype)
    if scene.box_centre.shape[1]:
        d = points.unsqueeze(2) - scene.box_centre.unsqueeze(1)  # (E, P, B, 3)
        c, s = scene.box_yaw.cos().unsqueeze(1), scene.box_yaw.sin().unsqueeze(1)  # (E, 1, B)
        # Into the box frame: rotate by -yaw about z.
        local = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], -1)
        out = torch.minimum(out, box_sdf_local(local, scene.box_half.unsqueeze(1)).min(dim=-1).values)
    if scene.cyl_centre.shape[1]:
        d = points.unsqueeze(2) - scene.cyl_centre.unsqueeze(1)  # (E, P, C, 3)
        q = torch.stack([d[..., :2].norm(dim=-1) - scene.cyl_radius.unsqueeze(1),
                         d[..., 2].abs() - scene.cyl_half_h.unsqueeze(1)], -1)
        sd = q.clamp_min(0).norm(dim=-1) + q.max(dim=-1).values.clamp_max(0)
        out = torch.minimum(out, sd.min(dim=-1).values)
    return out


def scene_sdf(scene: Scene, points: torch.Tensor) -> torch.Tensor:
    """Points (E, P, 3) -> signed distance to the collidable world (obstacles and table) (E, P) [m]."""
    return torch.minimum(obstacle_sdf(scene, points), table_sdf(points))


def clear_robot(scene: Scene, sphere_centres: torch.Tensor, sphere_radius: torch.Tensor,
                extra_points: torch.Tensor, margin_m: float = 0.05) -> Scene:
    """Park obstacles that touch the robot at reset: any sphere (E, S, 3) / (S,) or extra point (E, K, 3)
    (tool corners) within ``margin_m``. Moving obstacles may still run into the robot later (that is the point)."""
    keep = []
    for centre, half, kind in ((scene.box_centre, scene.box_half, "box"), (scene.cyl_centre, None, "cyl")):
        n = centre.shape[1]
        if n == 0:
            keep.append(torch.ones(centre.shape[:2], dtype=torch.bool, device=centre.device))
            continue
        # Per-slot test against a conservative bound of the slot (its xy bounding circle and its top height).
        pts = torch.cat([sphere_centres, extra_points], 1)  # (E, Q, 3)
        rad = torch.cat([sphere_radius.expand(pts.shape[0], -1),
                         torch.zeros(extra_points.shape[:2], device=pts.device)], 1)  # (E, Q)
        r_slot = half[..., :2].norm(dim=-1) if kind == "box" else scene.cyl_radius
        top = (centre[..., 2] + (half[..., 2] if kind == "box" else scene.cyl_half_h))
        dxy = (pts[:, :, None, :2] - centre[:, None, :, :2]).norm(dim=-1) - r_slot[:, None]  # (E, Q, n)
        dz = pts[:, :, None, 2] - top[:, None]
        dist = torch.maximum(dxy, dz) - rad[..., None]
        keep.append((dist > margin_m).all(dim=1))
    return park(scene, keep[0], keep[1])
