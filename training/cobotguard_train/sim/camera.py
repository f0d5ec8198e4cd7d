"""The fixed depth camera: batched analytic ray casting, D435-like sensor effects, and voxelization.

Rays are cast against the table, the obstacles, the robot's exact render primitives (cylinders, capsules,
gripper boxes) and the tool region, one ray every ``stride`` pixels (a float: 1.5 casts 2.25x fewer rays than
the full image). A ray direction is ``R_base_cam @ ((u - cx) / fx, (v - cy) / fy, 1)``,
so the ray parameter *is* the depth along the optical axis (what a D435 reports). Depth 0 means "no return"
(out of range, dropout), as on the real sensor. Each primitive is intersected in its own frame: the camera
origin is transformed once per primitive, the directions once per (primitive, ray).
Shapes: E envs, R rays (= H' x W' after striding), N primitives of a kind.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from cobotguard.robot.table import INDY7, Camera

from .config import CameraConfig

INF = float("inf")


class Rays(NamedTuple):
    """Pixel rays of the strided image in the camera frame: dirs (R, 3) with z = 1, u (R,), v (R,) [px];
    ``cast_index`` (Rc,): the rays that are actually cast (the others report no return)."""

    dirs_cam: torch.Tensor
    u: torch.Tensor
    v: torch.Tensor
    height: int
    width: int
    cast_index: torch.Tensor


def make_rays(camera: Camera, stride: float, device, workspace: tuple | None = None, margin_m: float = 0.1) -> Rays:
    """Rays through the centres of ``stride`` x ``stride`` pixel blocks of the camera image (a fractional stride
    samples the image between pixel centres: the scene is continuous, the rays need not sit on pixels).

    With ``workspace = (lower, upper)``, only rays of the nominal camera that cross the workspace box grown by
    ``margin_m`` (>= the camera pose jitter's effect) are cast: only they can produce voxels or decide a
    voxel's visibility, and they are ~60 % of the image for our camera.
    """
    H, W = int(camera.height_px / stride + 1e-9), int(camera.width_px / stride + 1e-9)
    # Block j covers pixels [j * stride, (j + 1) * stride); its centre is at (j + 0.5) * stride - 0.5.
    u = (torch.arange(W, device=device, dtype=torch.float32) + 0.5) * stride - 0.5
    v = (torch.arange(H, device=device, dtype=torch.float32) + 0.5) * stride - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    uu, vv = uu.reshape(-1), vv.reshape(-1)
    d = torch.stack([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy, torch.ones_like(uu)], -1)
    keep = torch.ones(d.shape[0], dtype=torch.bool, device=device)
    if workspace is not None:
        o, R = nominal_pose(camera, device)
        lo = torch.tensor(workspace[0], device=device) - margin_m
        hi = torch.tensor(workspace[1], device=device) + margin_m
        t_in, _ = ray_box((o - (lo + hi) / 2)[None, None, None], (d @ R.T)[None, None], ((hi - lo) / 2)[None, None])
        keep = t_in[0, 0] < INF
    return Rays(d, uu, vv, H, W, keep.nonzero()[:, 0])


def _to_local(o: torch.Tensor, d: torch.Tensor, centre: torch.Tensor, R: torch.Tensor):
    """Camera origin (E, 3), ray dirs (E, R, 3) [base]; primitive centres (E, N, 3), R_base_prim (E, N, 3, 3)
    -> origin (E, N, 1, 3) and dirs (E, N, R, 3) in each primitive's frame."""
    o_l = torch.einsum("enji,enj->eni", R, o.unsqueeze(1) - centre).unsqueeze(2)
    d_l = torch.einsum("erj,enji->enri", d, R)
    return o_l, d_l


def ray_box(o: torch.Tensor, d: torch.Tensor, half: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Slab test in box frames: origin (E, N, 1, 3), dirs (E, N, R, 3), half extents (E, N, 3)
    -> entry and exit parameters (E, N, R) (entry clamped at 0; both +inf on a miss)."""
    inv = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    h = half.unsqueeze(2)
    t1, t2 = (-h - o) * inv, (h - o) * inv
    t_in = torch.minimum(t1, t2).max(dim=-1).values.clamp_min(0.0)
    t_out = torch.maximum(t1, t2).min(dim=-1).values
    hit = t_out >= t_in
    return torch.where(hit, t_in, INF), torch.where(hit, t_out, INF)


def _solve_side(o: torch.Tensor, d: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """First intersection with the infinite cylinder x^2 + y^2 = r^2 (r: (E, N, 1)) -> t (E, N, R), z at t."""
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r**2
    disc = b * b - a * c
    t = (-b - disc.clamp_min(0).sqrt()) / a.clamp_min(1e-12)
    t = torch.where((disc >= 0) & (t > 0), t, INF)
    return t, o[..., 2] + t * d[..., 2]


def ray_cylinder(o: torch.Tensor, d: torch.Tensor, radius: torch.Tensor, half_h: torch.Tensor) -> torch.Tensor:
    """Finite cylinder along local z: origin (E, N, 1, 3), dirs (E, N, R, 3), radius and half height (E, N)
    -> first hit parameter (E, N, R) (+inf on a miss)."""
    r, hh = radius.unsqueeze(-1), half_h.unsqueeze(-1)
    t_side, z = _solve_side(o, d, r)
    t = torch.where(z.abs() <= hh, t_side, INF)
    dz = torch.where(d[..., 2].abs() < 1e-12, torch.full_like(d[..., 2], 1e-12), d[..., 2])
    for sign in (-1.0, 1.0):  # end caps
        tc = (sign * hh - o[..., 2]) / dz
        x, y = o[..., 0] + tc * d[..., 0], o[..., 1] + tc * d[..., 1]
        tc = torch.where((tc > 0) & (x * x + y * y <= r * r), tc, INF)
        t = torch.minimum(t, tc)
    return t


def ray_capsule(o: torch.Tensor, d: torch.Tensor, radius: torch.Tensor, half_len: torch.Tensor) -> torch.Tensor:
    """Capsule whose segment runs along local z over [-half_len, half_len]: shapes as :func:`ray_cylinder`."""
    r, hl = radius.unsqueeze(-1), half_len.unsqueeze(-1)
    t_side, z = _solve_side(o, d, r)
    t = torch.where(z.abs() <= hl, t_side, INF)
    a = (d * d).sum(-1)
    for sign in (-1.0, 1.0):  # the two hemispheres, as full spheres (their inner halves lie inside the side)
        oc = o.clone()
        oc[..., 2] = o[..., 2] - sign * hl
        b = (oc * d).sum(-1)
        c = (oc * oc).sum(-1) - r * r
        disc = b * b - a * c
        ts = (-b - disc.clamp_min(0).sqrt()) / a
        t = torch.minimum(t, torch.where((disc >= 0) & (ts > 0), ts, INF))
    return t


class RenderPrims(NamedTuple):
    """World primitives of E envs in base frame for one render.

    boxes: centre (E, Nb, 3), R (E, Nb, 3, 3), half (E, Nb, 3); cylinders: centre, R, radius (E, Nc), half_h;
    capsules: centre, R, radius (E, Nk), half_len; tool: centre (E, 1, 3), R (E, 1, 3, 3), half (E, 1, 3),
    fill (E,) the chance a ray crossing the tool box stops inside it.
    """

    box_centre: torch.Tensor
    box_R: torch.Tensor
    box_half: torch.Tensor
    cyl_centre: torch.Tensor
    cyl_R: torch.Tensor
    cyl_radius: torch.Tensor
    cyl_half_h: torch.Tensor
    cap_centre: torch.Tensor
    cap_R: torch.Tensor
    cap_radius: torch.Tensor
    cap_half_len: torch.Tensor
    tool_centre: torch.Tensor
    tool_R: torch.Tensor
    tool_half: torch.Tensor
    tool_fill: torch.Tensor

    def chunk(self, sl: slice) -> RenderPrims:
        return RenderPrims(*(x[sl] for x in self))


def intersect(o: torch.Tensor, d: torch.Tensor, prims: RenderPrims) -> tuple[torch.Tensor, ...]:
    """Camera origins (E, 3), ray dirs (E, R, 3) in base -> first solid hit (E, R) and the tool box's entry and
    exit (E, R) (+inf on a miss). Pure tensor code, so :func:`use_compiled` can hand it to ``torch.compile``."""
    ob, db = _to_local(o, d, prims.box_centre, prims.box_R)
    t = ray_box(ob, db, prims.box_half)[0].min(dim=1).values
    if prims.cyl_centre.shape[1]:
        oc, dc = _to_local(o, d, prims.cyl_centre, prims.cyl_R)
        t = torch.minimum(t, ray_cylinder(oc, dc, prims.cyl_radius, prims.cyl_half_h).min(dim=1).values)
    if prims.cap_centre.shape[1]:
        ok, dk = _to_local(o, d, prims.cap_centre, prims.cap_R)
        t = torch.minimum(t, ray_capsule(ok, dk, prims.cap_radius, prims.cap_half_len).min(dim=1).values)
    ot, dt = _to_local(o, d, prims.tool_centre, prims.tool_R)
    t_in, t_out = ray_box(ot, dt, prims.tool_half)
    return t, t_in[:, 0], t_out[:, 0]


_intersect = intersect


def use_compiled(enabled: bool = True) -> None:
    """Route :func:`cast` through ``torch.compile(intersect)`` (fuses the elementwise ray tests on GPU)."""
    global _intersect
    _intersect = torch.compile(intersect, dynamic=False) if enabled else intersect


def cast(o: torch.Tensor, R_cam: torch.Tensor, rays: Rays, prims: RenderPrims,
         gen: torch.Generator | None, eager: bool = False) -> torch.Tensor:
    """Camera origins (E, 3) and rotations R_base_cam (E, 3, 3) -> noise-free depth (E, H', W') [m], +inf on a miss.

    The tool box is volumetric: a crossing ray stops inside it with probability ``tool_fill``, at a depth
    uniform between entry and exit, so the camera sees a cloud of points inside the tool region (Fig. 3B).
    ``eager`` bypasses the compiled ray tests: for batches of varying size (the few envs that reset in a step),
    which would make ``torch.compile`` (static shapes) recompile per size and fall back to eager anyway.
    """
    E = o.shape[0]
    d = torch.einsum("eij,rj->eri", R_cam, rays.dirs_cam[rays.cast_index])  # (E, Rc, 3) in base
    t, t_in, t_out = (intersect if eager else _intersect)(o, d, prims)
    u = torch.rand(t_in.shape, generator=gen, device=o.device)
    stops = (torch.rand(t_in.shape, generator=gen, device=o.device) < prims.tool_fill[:, None]) & (t_in < INF)
    t = torch.minimum(t, torch.where(stops, t_in + u * (t_out - t_in), INF))
    full = torch.full((E, rays.height * rays.width), INF, device=o.device)
    full[:, rays.cast_index] = t
    return full.view(E, rays.height, rays.width)


class SensorNoise(NamedTuple):
    """One episode's depth sensor model per env (E,): axial noise std ``base_m + quad_per_m * z^2`` [m] (the
    form of ``cobotguard.sim.camera.DepthNoise``) and the chance ``dropout`` that a pixel returns nothing."""

    base_m: torch.Tensor
    quad_per_m: torch.Tensor
    dropout: torch.Tensor


def sample_noise(cc: CameraConfig, n: int, gen: torch.Generator | None, device) -> SensorNoise:
    """Draw n episodes' sensor models, each parameter uniform in its ``CameraConfig`` range."""
    def draw(lo_hi: tuple[float, float]) -> torch.Tensor:
        lo, hi = lo_hi
        return lo + (hi - lo) * torch.rand(n, generator=gen, device=device)

    return SensorNoise(draw(cc.noise_base_m), draw(cc.noise_quad_per_m), draw(cc.dropout))


def sensor_effects(depth: torch.Tensor, camera: Camera, noise: SensorNoise, quantum_m: float,
                   gen: torch.Generator | None) -> torch.Tensor:
    """Noise-free depth (E, H', W') -> D435-like measured depth (E, H', W') [m], 0 where there is no return.

    Axial noise std ``base_m + quad_per_m * z^2`` per env (stereo error grows with z^2), quantization to the
    sensor's depth unit, random dropout, and the sensor's range limits (a surface nearer than ``min_range_m``
    is lost, not replaced by what is behind it). ``noise``: (E,) tensors or floats (one model for all).
    """
    def per_env(x) -> torch.Tensor:
        return torch.as_tensor(x, device=depth.device, dtype=depth.dtype).reshape(-1, 1, 1)

    def on(*xs) -> bool:  # per-env tensors: always applied (a zero std or rate changes nothing), no device sync
        return any(isinstance(x, torch.Tensor) or x > 0 for x in xs)

    base, quad, dropout = (per_env(x) for x in noise)
    z = depth
    if on(noise[0], noise[1]):
        sigma = base + quad * z.clamp_max(camera.max_range_m) ** 2
        z = z + sigma * torch.randn(z.shape, generator=gen, device=z.device)
    if quantum_m > 0:
        z = torch.round(z / quantum_m) * quantum_m
    valid = (depth >= camera.min_range_m) & (z <= camera.max_range_m) & (z > 0)
    if on(noise[2]):
        valid &= torch.rand(z.shape, generator=gen, device=z.device) >= dropout
    return torch.where(valid, z, torch.zeros_like(z))


def depth_to_points(depth: torch.Tensor, o: torch.Tensor, R_cam: torch.Tensor, rays: Rays) -> torch.Tensor:
    """Depth (E, H', W') [m] and camera pose (E, 3), (E, 3, 3) -> points (E, R, 3) in base (NaN-free; invalid
    pixels give the camera origin, filter them with ``depth > 0``)."""
    d = torch.einsum("eij,rj->eri", R_cam, rays.dirs_cam)
    return o.unsqueeze(1) + depth.reshape(depth.shape[0], -1, 1) * d


def voxelize(depth: torch.Tensor, o: torch.Tensor, R_cam: torch.Tensor, rays: Rays, lower, voxel_m: float,
             dims: tuple[int, int, int]) -> torch.Tensor:
    """Measured depth (E, H', W') -> occupied voxels (E, X, Y, Z) uint8 (1 where >= 1 point falls inside)."""
    E = depth.shape[0]
    X, Y, Z = dims
    p = depth_to_points(depth, o, R_cam, rays)
    lo = torch.as_tensor(lower, device=p.device, dtype=p.dtype)
    ijk = torch.floor((p - lo) / voxel_m).long()
    dims_t = torch.tensor(dims, device=p.device)
    inside = (depth.reshape(E, -1) > 0) & ((ijk >= 0) & (ijk < dims_t)).all(-1)
    flat = (ijk[..., 0] * Y + ijk[..., 1]) * Z + ijk[..., 2] + torch.arange(E, device=p.device)[:, None] * (X * Y * Z)
    flat = torch.where(inside, flat, E * X * Y * Z)  # one spare dump cell
    grid = torch.zeros(E * X * Y * Z + 1, device=p.device, dtype=torch.uint8)
    grid[flat.reshape(-1)] = 1
    return grid[:-1].view(E, X, Y, Z)


def nominal_pose(camera: Camera = INDY7.camera, device="cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """The calibrated camera pose: origin (3,) and R_base_cam (3, 3) in base."""
    return (torch.tensor(camera.position_m, device=device, dtype=torch.float32),
            torch.tensor(camera.R_base_cam(), device=device, dtype=torch.float32))


def project(points: torch.Tensor, o: torch.Tensor, R_cam: torch.Tensor, camera: Camera, stride: float):
    """Points (E, P, 3) in base -> depth z (E, P) [m], strided pixel row i and column j (E, P) (long, unclamped)."""
    p = torch.einsum("eji,epj->epi", R_cam, points - o.unsqueeze(1))
    z = p[..., 2]
    zs = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
    u = camera.fx * p[..., 0] / zs + camera.cx
    v = camera.fy * p[..., 1] / zs + camera.cy
    # Inverse of the block centres of make_rays: u = (j + 0.5) * stride - 0.5.
    j = torch.round((u + 0.5) / stride - 0.5).long()
    i = torch.round((v + 0.5) / stride - 0.5).long()
    return z, i, j
