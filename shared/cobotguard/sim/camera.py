"""Simulated fixed depth camera (D435-like, ``INDY7.camera``) by MuJoCo ray casting, no GL.

One ray per pixel from the optical centre through the pixel (pinhole, OpenCV optical frame: x right,
y down, z forward), cast with ``mujoco.mj_multiRay`` against the robot (group 0) and env (group 1) geoms,
camera body excluded. Each ray direction has optical z = 1, so MuJoCo's ray parameter *is* the z-depth a
D435 reports. Then the sensor model: returns outside [min_range, max_range] -> 0, Gaussian noise with
std ``DepthNoise.base_m + DepthNoise.quad_per_m * z**2`` (a stereo camera's error grows with z^2), and random
per-pixel dropout -> 0.

Measured cost (2-core dev machine shared with other work, MuJoCo 4.0.0, the Indy7 cell + 1 obstacle;
rerun with ``python -m cobotguard.sim.camera``): 424x240 (101,760 rays): ray cast 18-26 ms, full frame
with noise and dropout 19-28 ms; 320x240: 14-16 ms. In the running service (physics 500 Hz + joint
state 50 Hz + depth 424x240 at 15 Hz) the whole process used ~0.38 of one core (0.08 without the
camera), and reached 13 Hz depth while the machine's load average was 3.7 on its 2 cores.
``mj_multiRay`` releases the GIL, so the service renders in its own thread without stalling physics
(loop gaps p99 2.7 ms while rendering continuously). Default: the D435's native 424x240 at 15 Hz;
``cobotguard sim --camera-width 320`` lowers the cost by ~40% on a busier machine.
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

    def __post_init__(self) -> None:
        c = self.camera
        u, v = np.meshgrid(np.arange(c.width_px, dtype=float), np.arange(c.height_px, dtype=float))
        rays_cam = np.stack([(u - c.cx) / c.fx, (v - c.cy) / c.fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
        self._R = c.R_base_cam()
        self._p = np.asarray(c.position_m, dtype=float)
        self._vec = np.ascontiguousarray((rays_cam @ self._R.T).reshape(-1))  # (H*W*3,) base frame
        self._n = c.width_px * c.height_px
        self._geomid = np.zeros(self._n, dtype=np.int32)
        self._dist = np.zeros(self._n, dtype=np.float64)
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
        or out of range."""
        c = self.camera
        mujoco.mj_multiRay(model, data, self._p, self._vec, _GEOMGROUP, 1, model.body("camera").id,
                           self._geomid, self._dist, None, self._n, self._cutoff)
        z = self._dist
        ok = (self._geomid >= 0) & (z >= c.min_range_m) & (z <= c.max_range_m)
        return np.where(ok, z, 0.0).astype(np.float32).reshape(self.shape)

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
    """Mean cost per frame [ms] of ideal ray casting and of the full sensor model, on the crossing cell."""
    from cobotguard.scenario import load_scenario
    from cobotguard.sim.world import SimWorld

    world = SimWorld(load_scenario("crossing_0.2"))
    cam = DepthCamera.with_resolution(width_px, height_px)
    rng = np.random.default_rng(0)
    cam.render(world, rng)  # warm up
    t0 = time.perf_counter()
    for _ in range(frames):
        cam.render_ideal(world.model, world.data)
    t1 = time.perf_counter()
    for _ in range(frames):
        cam.render(world, rng)
    t2 = time.perf_counter()
    return {"width": width_px, "height": height_px, "raycast_ms": 1e3 * (t1 - t0) / frames,
            "frame_ms": 1e3 * (t2 - t1) / frames}


if __name__ == "__main__":
    import json

    for w, h in ((424, 240), (320, 240)):
        print(json.dumps(bench(width_px=w, height_px=h)))
