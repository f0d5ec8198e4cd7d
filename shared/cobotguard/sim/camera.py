"""Simulated fixed depth camera (D435-like, ``INDY7.camera``) by MuJoCo ray casting, no GL.

One ray per pixel from the optical centre through the pixel (pinhole, OpenCV optical frame: x right,
y down, z forward), cast with ``mujoco.mj_multiRay`` against the robot (group 0) and env (group 1) geoms,
camera body excluded. Each ray direction has optical z = 1, so MuJoCo's ray parameter *is* the z-depth a
D435 reports. Then the sensor model: returns outside [min_range, max_range] -> 0, Gaussian noise with
std ``DepthNoise.base_m + DepthNoise.quad_per_m * z**2`` (a stereo camera's error grows with z^2), and random
per-pixel dropout -> 0.

Culling (``DepthCamera.cull``, the default): most rays can only meet static geometry (the table), so their depth
is cast once per model (the sim recompiles it for each obstacle set) with the robot's group off and the mocap
obstacles moved away; each frame casts only the rays inside the image rectangles that bound the moving geoms'
bounding spheres (``geom_rbound``: the robot's geoms, link 0 included, and the obstacles'), with every geom, and
the rest keep the cached depth. The image is the full cast's, bit for bit (a ray's result does not depend on the
other rays of the call; ``tests/test_sim_camera.py`` compares them, geom ids too, over random configurations and
obstacle sets). A model with moving env geoms that are not mocap bodies' falls back to casting every ray.

Measured cost (2-core dev machine, MuJoCo 4.0.0, the Indy7 cell + crossing_0.2's cylinder, process CPU time; rerun
with ``python -m cobotguard.sim.camera``): 424x240 (101,760 rays): every ray 14-18 ms, **culled 7.7 ms** (the
moving geoms cover 15-40 % of the image over random arm configurations, 24 % on average); the noise model adds
~1 ms. Before culling, in the running service (physics 500 Hz + joint state 50 Hz + depth 424x240 at 15 Hz) the
whole process used ~0.38 of one core (0.08 without the camera). ``mj_multiRay`` releases the GIL, so the service
renders in its own thread without stalling physics. Default: the D435's native 424x240 at 15 Hz;
``cobotguard sim --camera-width 320`` lowers the cost further.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from cobotguard.geometry import matrix_to_quat
from cobotguard.interface import messages
from cobotguard.robot.table import INDY7, Camera

DEPTH_SCALE_M = 0.001  # DepthFrame data unit: uint16 millimetres, as the D435 streams it
_GEOMGROUP = np.array([1, 1, 0, 0, 0, 0], dtype=np.uint8)  # robot (0) + env (1); not viz (3)
_ENV_GROUP = np.array([0, 1, 0, 0, 0, 0], dtype=np.uint8)  # env (1) alone: the static image of the culled cast


@dataclass(frozen=True)
class DepthNoise:
    """Sensor model: std [m] = ``base_m + quad_per_m * z**2``; ``dropout`` = probability a pixel is 0."""

    base_m: float = 0.001
    quad_per_m: float = 0.002
    dropout: float = 0.01

    def __post_init__(self) -> None:
        if self.base_m < 0 or self.quad_per_m < 0 or not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"invalid depth noise {self}")


@dataclass
class DepthCamera:
    """The table's fixed depth camera. ``camera`` fixes pose and intrinsics (``with_resolution`` to
    change the size); ``noise`` the sensor model (``DepthNoise(0, 0, 0)`` for ideal depth)."""

    camera: Camera = field(default_factory=lambda: INDY7.camera)
    noise: DepthNoise = field(default_factory=DepthNoise)
    cull: bool = True
    """cast only the rays that may meet a moving geom; the rest from a cached image of the static ones"""

    def __post_init__(self) -> None:
        c = self.camera
        u, v = np.meshgrid(np.arange(c.width_px, dtype=float), np.arange(c.height_px, dtype=float))
        rays_cam = np.stack([(u - c.cx) / c.fx, (v - c.cy) / c.fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
        self._R = c.R_base_cam()
        self._p = np.asarray(c.position_m, dtype=float)
        self._rays = np.ascontiguousarray(rays_cam @ self._R.T)  # (H*W, 3) base frame
        self._vec = self._rays.reshape(-1)
        self._n = c.width_px * c.height_px
        self._split_model: mujoco.MjModel | None = None
        self._split_cache = None
        self.last_geomid = np.full(self._n, -1, dtype=np.int32)
        # mj_multiRay's cutoff is in ray-parameter units (= z-depth here); the widest ray is the longest.
        self._cutoff = c.max_range_m * float(np.linalg.norm(rays_cam, axis=1).max())

    @staticmethod
    def with_resolution(width_px: int, height_px: int, camera: Camera = INDY7.camera, **kw) -> DepthCamera:
        return DepthCamera(replace(camera, width_px=width_px, height_px=height_px), **kw)

    @property
    def shape(self) -> tuple[int, int]:
        return self.camera.height_px, self.camera.width_px

    def render_ideal(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """(H, W) float32 noiseless z-depth [m] of ``data``'s geometry (needs its kinematics); 0 = no return
        or out of range. With ``cull`` (module docstring) the same image as casting every ray, from fewer.
        ``last_geomid`` then holds the geom each pixel's ray met (-1: none)."""
        split = self._split(model) if self.cull else None
        if split is None:  # not culling, or geometry the culling cannot bound: every ray
            z, self.last_geomid = self._cast(model, data, self._vec, _GEOMGROUP)
            return z.reshape(self.shape)
        dynamic, (z, geomid) = split
        z, self.last_geomid = z.copy(), geomid.copy()
        rays = np.flatnonzero(self._dynamic_mask(model, data, dynamic))
        if rays.size:
            vec = np.ascontiguousarray(self._rays[rays]).reshape(-1)
            z[rays], self.last_geomid[rays] = self._cast(model, data, vec, _GEOMGROUP)
        return z.reshape(self.shape)

    def _cast(self, model: mujoco.MjModel, data: mujoco.MjData, vec: np.ndarray,
              groups: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(z-depth [m], float32, 0 = none; geom id, -1 = none) of the rays ``vec`` (k*3,) against ``groups``."""
        c, n = self.camera, vec.size // 3
        geomid, dist = np.zeros(n, dtype=np.int32), np.zeros(n, dtype=np.float64)
        mujoco.mj_multiRay(model, data, self._p, vec, groups, 1, model.body("camera").id, geomid, dist, None, n,
                           self._cutoff)
        ok = (geomid >= 0) & (dist >= c.min_range_m) & (dist <= c.max_range_m)
        return np.where(ok, dist, 0.0).astype(np.float32), geomid

    def _split(self, model: mujoco.MjModel):
        """(the geoms that can move: the robot's and the obstacles', (depth, geom ids) of the static env geoms
        alone), for ``model``; cached until the model changes (the sim recompiles it for each obstacle set).
        None when a moving env geom is not a mocap body's or a moving geom has no bounding sphere."""
        if self._split_model is model:
            return self._split_cache
        self._split_model, self._split_cache = model, None
        body = model.geom_bodyid
        mocap = model.body_mocapid[body] >= 0
        static = model.body_weldid[body] == 0
        env = model.geom_group == 1
        dynamic = np.flatnonzero((model.geom_group == 0) | (env & mocap))
        if np.any(env & ~mocap & ~static) or np.any(model.geom_rbound[dynamic] <= 0):
            return None
        scratch = mujoco.MjData(model)  # the static env geoms alone: obstacles far away, the robot's group off
        scratch.mocap_pos[:] = 1e3
        mujoco.mj_kinematics(model, scratch)
        self._split_cache = (dynamic, self._cast(model, scratch, self._vec, _ENV_GROUP))
        return self._split_cache

    def _dynamic_mask(self, model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> np.ndarray:
        """(H*W,) True for the pixels whose ray may meet one of ``geoms``: the image rectangles that bound
        their bounding spheres (corners of x/z, y/z over the sphere's box in the camera frame: x/z is monotone
        in x and in z for z > 0, so they bound every point of it); a sphere wholly behind the camera: none; one
        reaching its plane: all."""
        c = self.camera
        H, W = self.shape
        mask = np.zeros((H, W), dtype=bool)
        pc = (data.geom_xpos[geoms] - self._p) @ self._R  # camera frame (x right, y down, z forward)
        for (x, y, zc), rr in zip(pc, model.geom_rbound[geoms]):
            if zc + rr <= 0:
                continue
            if zc - rr <= 1e-3:
                mask[:] = True
                break
            zs = (zc - rr, zc + rr)
            ux = [(x + sx * rr) / z for sx in (-1, 1) for z in zs]
            vy = [(y + sy * rr) / z for sy in (-1, 1) for z in zs]
            u0, u1 = int(np.floor(c.cx + c.fx * min(ux))) - 1, int(np.ceil(c.cx + c.fx * max(ux))) + 2
            v0, v1 = int(np.floor(c.cy + c.fy * min(vy))) - 1, int(np.ceil(c.cy + c.fy * max(vy))) + 2
            if u1 > 0 and v1 > 0 and u0 < W and v0 < H:
                mask[max(v0, 0):min(v1, H), max(u0, 0):min(u1, W)] = True
        return mask.reshape(-1)

    def render_data(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> np.ndarray:
        """(H, W) float32 z-depth [m] with the sensor model applied; 0 = no return."""
        c, nz = self.camera, self.noise
        z = self.render_ideal(model, data)
        hit = z > 0
        if nz.base_m > 0 or nz.quad_per_m > 0:
            sigma = nz.base_m + nz.quad_per_m * z * z
            z = np.where(hit, z + rng.standard_normal(z.shape, dtype=np.float32) * sigma, 0.0)
            z = np.where((z >= c.min_range_m) & (z <= c.max_range_m), z, 0.0)
        if nz.dropout > 0:
            z = np.where(rng.random(z.shape, dtype=np.float32) < nz.dropout, 0.0, z)
        return z.astype(np.float32)

    def render(self, world, rng: np.random.Generator) -> np.ndarray:
        """(H, W) float32 depth [m] of a :class:`~cobotguard.sim.world.SimWorld` as it is now."""
        return self.render_data(world.model, world.data, rng)

    def to_message(self, depth_m: np.ndarray, seq: int, stamp_ns: int | None = None):
        """A stamped ``messages.DepthFrame``: uint16 mm, intrinsics, range, camera pose in base."""
        return fill_depth_frame(messages.DepthFrame(), depth_m, self.camera, seq, stamp_ns)


def fill_depth_frame(msg, depth_m: np.ndarray, camera: Camera, seq: int, stamp_ns: int | None = None):
    """Fill a ``messages.DepthFrame`` from (H, W) depth [m] (0 = no return) and the camera's spec."""
    h, w = depth_m.shape
    if (h, w) != (camera.height_px, camera.width_px):
        raise ValueError(f"depth image {w}x{h} does not match the camera's {camera.width_px}x{camera.height_px}")
    messages.stamp(msg, seq, now_ns=stamp_ns)
    msg.width, msg.height = w, h
    msg.fx, msg.fy, msg.cx, msg.cy = camera.fx, camera.fy, camera.cx, camera.cy
    msg.depth_scale_m = DEPTH_SCALE_M
    msg.min_range_m, msg.max_range_m = camera.min_range_m, camera.max_range_m
    msg.p_base_cam_m[:] = list(camera.position_m)
    msg.q_base_cam_wxyz[:] = matrix_to_quat(camera.R_base_cam()).tolist()
    mm = np.clip(np.rint(np.asarray(depth_m, dtype=np.float64) / DEPTH_SCALE_M), 0, 65535).astype("<u2")
    msg.data = mm.tobytes()
    return msg


def depth_to_points(depth_m: np.ndarray, camera: Camera = INDY7.camera) -> np.ndarray:
    """(H, W) z-depth [m] (0 = none) -> (N, 3) points in the base frame (numpy reference; perception does
    the same in Warp). p_cam = z * ((u - cx) / fx, (v - cy) / fy, 1); p_base = R_base_cam p_cam + p_base_cam."""
    z = np.asarray(depth_m, dtype=np.float64)
    v, u = np.nonzero(z > 0)
    zz = z[v, u]
    p_cam = np.stack([(u - camera.cx) / camera.fx * zz, (v - camera.cy) / camera.fy * zz, zz], axis=1)
    return p_cam @ camera.R_base_cam().T + np.asarray(camera.position_m)


def bench(frames: int = 30, width_px: int = 424, height_px: int = 240) -> dict:
    """Mean CPU time per frame [ms] of ideal ray casting and of the full sensor model on the crossing cell, every
    ray against culled, in the same run."""
    from cobotguard.scenario import load_scenario
    from cobotguard.sim.world import SimWorld

    world = SimWorld(load_scenario("crossing_0.2"))
    out: dict = {"width": width_px, "height": height_px}
    for cull in (False, True):
        cam = DepthCamera.with_resolution(width_px, height_px, cull=cull)
        rng = np.random.default_rng(0)
        cam.render(world, rng)  # warm up
        t0 = time.process_time()
        for _ in range(frames):
            cam.render_ideal(world.model, world.data)
        t1 = time.process_time()
        for _ in range(frames):
            cam.render(world, rng)
        t2 = time.process_time()
        tag = "culled" if cull else "every_ray"
        out[f"{tag}_raycast_ms"], out[f"{tag}_frame_ms"] = 1e3 * (t1 - t0) / frames, 1e3 * (t2 - t1) / frames
    out["speedup_raycast"] = round(out["every_ray_raycast_ms"] / out["culled_raycast_ms"], 2)
    return out


if __name__ == "__main__":
    import json

    for w, h in ((424, 240), (320, 240)):
        print(json.dumps(bench(width_px=w, height_px=h)))
