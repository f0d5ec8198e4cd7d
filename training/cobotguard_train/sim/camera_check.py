"""Compare the training simulator's voxels (``camera.py``) with those of the MuJoCo sim's full depth frames.

    python -m cobotguard_train.sim.camera_check [--strides 1 1.5 2 4] [--scenes 12] [--seed 2]

Both noise-free, on the same states: (1) a trajectory (the arm sweeping across two yawed boxes while a cylinder
crosses the workspace at 0.4 m/s, 1.8 s at 50 Hz): *frames* = each training frame (every ``period``-th tick)
against MuJoCo's frame of the same state; *observations* = at every tick, the training sim's last frame against
the last frame of a 15 Hz MuJoCo camera (the deployed rate), which adds the drift between the two clocks;
(2) ``--scenes`` random static scenes and arm poses, ideal and with the deployed sim camera's sensor model in
both (``DepthNoise()``; ours at the same parameters). Prints JSON: per stride, rays cast per env and the mean
(and min) IoU of the occupied voxels. Needs MuJoCo (CPU only).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Sequence

import numpy as np
import torch

from .config import CameraConfig, ObstacleConfig, TaskConfig
from .env import BatchedSim
from .scene import Scene

HOME = np.array([0.0, 0.0, -np.pi / 2, 0.0, -np.pi / 2, 0.0])
NOISELESS = dict(noise_base_m=(0.0, 0.0), noise_quad_per_m=(0.0, 0.0), dropout=(0.0, 0.0), depth_quantum_m=0.0,
                 jitter_pos_m=0.0, jitter_rot_rad=0.0)
# Two boxes and a cylinder per scene, the gripper closed as in a fresh MuJoCo world, the camera ideal.
CFG = TaskConfig(obstacles=ObstacleConfig(box_count=(2, 2), cylinder_count=(1, 1)), finger_open_m=0.0,
                 camera=CameraConfig(stride=1, **NOISELESS))
DEPLOYED_HZ = 15.0


def scene_from_obstacles(per_env: Sequence) -> Scene:
    """One tuple of ``cobotguard.scenario.Obstacle`` per env (the same numbers of boxes and of cylinders in each)
    -> the training sim's batched :class:`Scene` (the obstacles where they are; velocities 0)."""
    boxes = [[o for o in obs if o.shape == "box"] for obs in per_env]
    cyls = [[o for o in obs if o.shape == "cylinder"] for obs in per_env]
    E, B, C = len(per_env), len(boxes[0]), len(cyls[0])

    def t(x, *shape):
        return torch.tensor(np.array(x, dtype=np.float32).reshape(E, *shape))

    return Scene(t([[o.position for o in b] for b in boxes], B, 3), t([[o.yaw for o in b] for b in boxes], B),
                 t([[[s / 2 for s in o.size] for o in b] for b in boxes], B, 3), torch.zeros(E, B, 3),
                 t([[o.position for o in c] for c in cyls], C, 3), t([[o.size[0] for o in c] for c in cyls], C),
                 t([[o.size[1] / 2 for o in c] for c in cyls], C), torch.zeros(E, C, 3))


def random_obstacles(rng: np.random.Generator) -> tuple:
    """Two yawed boxes and a cylinder on the table in reach of the arm, sizes of the training distribution."""
    from cobotguard.scenario import Obstacle

    def box():
        h = rng.uniform(0.05, 0.5)
        return Obstacle("box", (rng.uniform(0.04, 0.24), rng.uniform(0.04, 0.24), h),
                        (rng.uniform(0.3, 0.75), rng.uniform(-0.45, 0.45), h / 2), yaw=rng.uniform(-np.pi, np.pi))

    h = rng.uniform(0.05, 0.5)
    cyl = Obstacle("cylinder", (rng.uniform(0.02, 0.1), h), (rng.uniform(0.3, 0.75), rng.uniform(-0.45, 0.45), h / 2))
    return box(), box(), cyl


def voxelize_np(points: np.ndarray, cfg: TaskConfig = CFG) -> np.ndarray:
    """(N, 3) points in base -> occupied cells (X, Y, Z) uint8 of ``cfg``'s grid (float64 reference)."""
    grid = np.zeros(cfg.grid_dims, dtype=np.uint8)
    ijk = np.floor((points - np.asarray(cfg.workspace_lower_m)) / cfg.voxel_m).astype(int)
    ok = ((ijk >= 0) & (ijk < np.asarray(cfg.grid_dims))).all(1)
    grid[tuple(ijk[ok].T)] = 1
    return grid


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two occupancy grids (1.0 when both are empty)."""
    a, b = a.astype(bool), b.astype(bool)
    return float((a & b).sum() / max((a | b).sum(), 1))


def _render(cfg: TaskConfig, qs: Sequence, obstacles: Sequence, noise=None, seed: int = 0) -> np.ndarray:
    """Training-sim voxels (n, X, Y, Z) of n states (joint angles, obstacle tuples), tool box empty; ``noise``:
    a ``DepthNoise``-like (base_m, quad_per_m, dropout) applied with mm quantisation, else ideal."""
    n = len(qs)
    if noise is not None:
        cam = dataclasses.replace(cfg.camera, depth_quantum_m=0.001, **{
            k: (v, v) for k, v in zip(("noise_base_m", "noise_quad_per_m", "dropout"), noise)})
        cfg = dataclasses.replace(cfg, camera=cam)
    sim = BatchedSim(cfg, n)
    g = torch.Generator().manual_seed(seed)
    s = sim.reset(g)
    s = sim.observe(s.replace(q=torch.tensor(np.array(qs), dtype=torch.float32), scene=scene_from_obstacles(obstacles),
                              tool_fill=torch.zeros(n)), gen=g)
    return s.voxels.numpy()


class _MujocoFrames:
    """Full-frame voxels of the MuJoCo sim for (q, obstacles) states, cached per key."""

    def __init__(self, noise=None, seed: int = 0):
        from cobotguard.sim.camera import DepthCamera, DepthNoise
        from cobotguard.sim.world import SimWorld

        self.camera = DepthCamera(noise=DepthNoise(*(noise or (0.0, 0.0, 0.0))))
        self.ideal, self.world, self.rng, self.cache = noise is None, SimWorld(), np.random.default_rng(seed), {}

    def voxels(self, key, q, obstacles) -> np.ndarray:
        from cobotguard.sim.camera import depth_to_points

        if key not in self.cache:
            self.world.set_obstacles(obstacles)
            self.world.reset(q)
            w = self.world
            depth = self.camera.render_ideal(w.model, w.data) if self.ideal else self.camera.render(w, self.rng)
            self.cache[key] = voxelize_np(depth_to_points(depth))
        return self.cache[key]


def trajectory(ticks: int = 90, seed: int = 7) -> tuple[list, list]:
    """The MuJoCo sim driven along a joint-space sweep with a crossing cylinder: per tick, q (6,) and the
    obstacles where they are."""
    from cobotguard.scenario import Obstacle
    from cobotguard.sim.world import SimWorld

    obstacles = random_obstacles(np.random.default_rng(seed))[:2] + (
        Obstacle("cylinder", (0.05, 0.42), (0.55, -0.45, 0.21), velocity=(0.0, 0.4, 0.0)),)
    qa, qb = HOME + np.array([-0.6, 0.3, 0.2, 0.3, 0.4, 0.5]), HOME + np.array([0.7, -0.2, 0.4, -0.4, -0.3, -0.6])
    w = SimWorld()
    w.reset(qa)
    w.set_obstacles(obstacles)
    qs, obs = [], []
    for i in range(ticks):
        qs.append(w.q)
        obs.append(w.current_obstacles())
        w.apply_command(qa + min(1.0, (i + 1) / 75) * (qb - qa))  # the sweep takes 1.5 s
        w.step(CFG.control_dt_s)
    return qs, obs


def trajectory_iou(camera: CameraConfig, ticks: int = 90, seed: int = 7) -> dict:
    """IoU of the training camera ``camera`` (noise-free) against MuJoCo's full frames along :func:`trajectory`:
    ``frames`` (each training frame vs MuJoCo's frame of the same state) and ``observations`` (every tick, the
    last frame of each: ours every ``camera.period_steps`` ticks, MuJoCo's at 15 Hz), lists of floats."""
    cfg = dataclasses.replace(CFG, camera=dataclasses.replace(camera, **NOISELESS))
    qs, obs = trajectory(ticks, seed)
    mj = _MujocoFrames()
    dt = cfg.control_dt_s
    ours_at = list(range(0, ticks, camera.period_steps))
    ours = dict(zip(ours_at, _render(cfg, [qs[i] for i in ours_at], [obs[i] for i in ours_at])))
    # The deployed camera: frame k at k / 15 s, from the first tick at or after it.
    theirs_at = [i for i in range(ticks) if i == 0 or
                 math.floor(i * dt * DEPLOYED_HZ + 1e-9) > math.floor((i - 1) * dt * DEPLOYED_HZ + 1e-9)]

    def last(at: list, i: int) -> int:
        return max(k for k in at if k <= i)

    frames = [iou(ours[i], mj.voxels(i, qs[i], obs[i])) for i in ours_at]
    observations = []
    for i in range(ticks):
        k = last(theirs_at, i)
        observations.append(iou(ours[last(ours_at, i)], mj.voxels(k, qs[k], obs[k])))
    return {"frames": frames, "observations": observations, "training_frames": len(ours_at),
            "mujoco_frames": len(theirs_at)}


def static_iou(stride: float, scenes: int = 12, seed: int = 2, noise=None) -> list[float]:
    """Per random static scene and arm pose, the IoU of our voxels at ``stride`` against MuJoCo's full frame;
    ``noise``: (base_m, quad_per_m, dropout) of the sensor model applied in both, else ideal."""
    rng = np.random.default_rng(seed)
    qs = HOME + rng.uniform(-1.0, 1.0, size=(scenes, 6))
    obs = [random_obstacles(rng) for _ in range(scenes)]
    cfg = dataclasses.replace(CFG, camera=dataclasses.replace(CFG.camera, stride=stride))
    ours = _render(cfg, qs, obs, noise, seed)
    mj = _MujocoFrames(noise, seed)
    return [iou(ours[e], mj.voxels(e, qs[e], obs[e])) for e in range(scenes)]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m cobotguard_train.sim.camera_check",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--strides", type=float, nargs="+", default=[1.0, 1.5, 2.0, 4.0])
    ap.add_argument("--period", type=int, default=CameraConfig().period_steps)
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--seed", type=int, default=2)
    args = ap.parse_args(argv)
    from cobotguard.sim.camera import DepthNoise

    deployed = DepthNoise()
    runtime = (deployed.base_m, deployed.quad_per_m, deployed.dropout)
    out = {}
    for s in args.strides:
        cam = CameraConfig(stride=s, period_steps=args.period)
        tr = trajectory_iou(cam)
        ideal, noisy = static_iou(s, args.scenes, args.seed), static_iou(s, args.scenes, args.seed, runtime)
        rays = BatchedSim(dataclasses.replace(CFG, camera=cam), 1, render=False).rays.cast_index.numel()
        out[str(s)] = {"rays_cast_per_env": rays,
                       **{f"trajectory_{k}": [round(float(np.mean(v)), 3), round(float(np.min(v)), 3)]
                          for k, v in tr.items() if isinstance(v, list)},
                       "static_ideal": round(float(np.mean(ideal)), 3), "static_noisy": round(float(np.mean(noisy)), 3)}
        print(json.dumps({s: out[str(s)]}), flush=True)
    return out


if __name__ == "__main__":
    main()
