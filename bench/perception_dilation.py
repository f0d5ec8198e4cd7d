"""Where a perception model's decoded occupancy is fatter than the obstacles, and whether MuJoCo's frames make it so.

    .venv/bin/python bench/perception_dilation.py --model models/candidates/perception-s4-it358.pt \
        --scenes 16 --seed 3 --json docs/bench/perception-dilation-s4-it358.json

On the same static states (``--scenes``: the ``static_center`` scenario's box at four arm poses, its start
pose first, then the TCP beside and above the box; then random scenes of camera_check's distribution, two yawed
boxes and a cylinder, arm poses about home), three voxel inputs, each with the deployed sim camera's sensor model
(``cobotguard.sim.camera.DepthNoise``):
- ``training``: the training simulator's camera at the model file's ``camera_stride`` (what the model learnt on);
- ``mujoco``: MuJoCo's full 424 x 240 frame (what the deployed perception voxelizes today);
- ``mujoco_strided``: the same frame, only the pixels nearest the training camera's rays.
Each is decoded by the model for ``--ticks`` ticks (its prediction fed back, the joints still, goal at the TCP,
Protective, no tool) and scored against the collidable label of the training sim's rule (ESDF at the voxel
centre below half a voxel; the table included): decoded cells, false positives (and those within 0.1 m of the
robot's collision spheres, where the policy's clearances are read; and the robot's own cells), false
negatives, at decoded-probability thresholds 0.5, 0.8, 0.9 and ``calibrated``. The occupancy loss weighs an
occupied cell ``occ_pos_weight`` times a free one, and ``near_weight`` more within ``near_m`` of the robot
(``cobotguard_train.perception.train``), so its p = 0.5 stands where the odds of an occupied cell are only
1 : w; ``calibrated`` thresholds each cell at w / (1 + w), the p at which those odds are even (w from the
model file's training settings, defaults where an older file lacks them). CPU only; prints JSON (per input and
threshold, the means over all scenes, over the four static_center ones and over the random ones).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

THRESHOLDS = ("0.5", "0.8", "0.9", "calibrated")
INPUTS = ("training", "mujoco", "mujoco_strided")
NEXT_TO_THE_BOX = ((0.5, 0.14, 0.25), (0.5, -0.14, 0.25), (0.5, 0.0, 0.45))
"""TCP positions [m] of static_center's second to fourth poses: 9 cm either side of its box, 15 cm above it"""


def nearest_pixels(n: int, stride: float) -> np.ndarray:
    """Pixel indices nearest the training camera's rays along an axis of ``n`` pixels: ray j at
    u = (j + 0.5) * stride - 0.5 (``CameraConfig.stride``; the same rays as ``CameraFrame.strided`` for odd
    integer strides)."""
    j = np.arange(int(np.floor(n / stride)))
    return np.unique(np.clip(np.rint((j + 0.5) * stride - 0.5), 0, n - 1).astype(int))


def states(scenes: int, seed: int) -> tuple[np.ndarray, list]:
    from cobotguard.control.kinematics import ArmKinematics
    from cobotguard.geometry import rpy_to_matrix
    from cobotguard.scenario import load_scenario
    from cobotguard_train.sim import camera_check as cc

    rng = np.random.default_rng(seed)
    sc = load_scenario("static_center")
    qs = cc.HOME + rng.uniform(-0.8, 0.8, size=(scenes, 6))
    qs[0] = np.asarray(sc.q0_rad)
    arm, T = ArmKinematics(), np.eye(4)
    T[:3, :3] = rpy_to_matrix(sc.goal_path.rpy)
    for i, tcp in enumerate(NEXT_TO_THE_BOX, start=1):  # the arm working beside and above the box
        T[:3, 3] = tcp
        qs[i] = arm.solve(qs[0], T, max_iters=200).q_rad
    return qs, [tuple(sc.obstacles)] * 4 + [cc.random_obstacles(rng) for _ in range(scenes - 4)]


def training_voxels(stride: float, qs: np.ndarray, obstacles: list, noise: tuple) -> np.ndarray:
    """The training sim's voxels of the states, at ``stride``, with the sensor model ``noise``; rendered in
    groups of equal obstacle counts (the batched scene's shape)."""
    from cobotguard_train.sim import camera_check as cc

    cfg = dataclasses.replace(cc.CFG, camera=dataclasses.replace(cc.CFG.camera, stride=stride))
    out = np.zeros((len(qs), *cfg.grid_dims), dtype=np.uint8)
    groups: dict[tuple, list[int]] = {}
    for i, obs in enumerate(obstacles):
        groups.setdefault(tuple(sorted(o.shape for o in obs)), []).append(i)
    for idx in groups.values():
        out[idx] = cc._render(cfg, qs[idx], [obstacles[i] for i in idx], noise, 0)
    return out


def run(args) -> dict:
    from cobotguard.learn.clearance import voxel_centres
    from cobotguard.learn.kinematics import TorchKinematics
    from cobotguard.learn.perception import JOINT_HISTORY, load_model, proprio_vector
    from cobotguard.perception.reference import cell_centres
    from cobotguard.robot.kinematics import tcp_pose
    from cobotguard.robot.table import INDY7
    from cobotguard.sim.camera import DepthCamera, DepthNoise, depth_to_points
    from cobotguard.sim.esdf import scene_sdf
    from cobotguard.sim.world import SimWorld
    from cobotguard_train.perception.representation import near_robot
    from cobotguard_train.perception.train import PerceptionTrainConfig
    from cobotguard_train.sim import camera_check as cc
    from cobotguard_train.sim.labels import occupancy as collidable

    model, train = load_model(args.model)  # the file's training settings
    model.eval()
    defaults = PerceptionTrainConfig()
    stride = float(train.get("camera_stride") or 1.0)
    w_far = float(train.get("occ_pos_weight", defaults.occ_pos_weight))
    w_near = w_far + float(train.get("near_weight", defaults.near_weight))
    near_m = float(train.get("near_m", defaults.near_m))
    dims = INDY7.workspace.dims
    qs, obstacles = states(args.scenes, args.seed)
    dn = DepthNoise()
    noise = (dn.base_m, dn.quad_per_m, dn.dropout)
    ours = training_voxels(stride, qs, obstacles, noise)
    kin, cell_t = TorchKinematics(), voxel_centres(INDY7.workspace)
    q_t = torch.tensor(qs, dtype=torch.float32)
    near = near_robot(kin, q_t, cell_t, dims, near_m).numpy()
    inside = near_robot(kin, q_t, cell_t, dims, 0.0).numpy()  # the robot's own cells
    centres = cell_centres(INDY7.workspace).astype(np.float64)
    camera, world, rng = DepthCamera(noise=dn), SimWorld(), np.random.default_rng(args.seed)
    H, W = camera.camera.height_px, camera.camera.width_px
    mask = np.zeros((H, W), bool)
    mask[np.ix_(nearest_pixels(H, stride), nearest_pixels(W, stride))] = True

    @torch.no_grad()
    def decode(vox: np.ndarray, q: np.ndarray) -> np.ndarray:
        T = tcp_pose(q)

        def t(a):
            return torch.tensor(np.asarray(a), dtype=torch.float32)[None]

        prop = proprio_vector(t(np.stack([q] * JOINT_HISTORY)), t(T[:3, 3]), t(T[:3, :3]), torch.tensor([True]),
                              torch.zeros(1, 3), torch.zeros(1, 3))
        v, prev = t(vox), torch.zeros((1, *dims))
        for _ in range(args.ticks):
            _, logits, _ = model(v, prev, prop)
            prev = torch.sigmoid(logits)
        return prev[0].numpy()

    per: dict = {k: {t: [] for t in THRESHOLDS} for k in INPUTS}
    inputs: dict = {k: [] for k in INPUTS}
    labels = []
    for e in range(len(qs)):
        world.set_obstacles(obstacles[e])
        world.reset(qs[e])
        depth = camera.render(world, rng)
        grids = {"training": ours[e], "mujoco": cc.voxelize_np(depth_to_points(depth)),
                 "mujoco_strided": cc.voxelize_np(depth_to_points(np.where(mask, depth, 0.0)))}
        label = collidable(scene_sdf(centres, obstacles[e]), INDY7.workspace.voxel_m).reshape(dims)
        labels.append(int(label.sum()))
        cut = np.where(near[e], w_near / (1 + w_near), w_far / (1 + w_far))
        for k, g in grids.items():
            inputs[k].append({"occupied": int(g.sum()), "iou_vs_training": cc.iou(g, ours[e])})
            p = decode(g, qs[e])
            for th in THRESHOLDS:
                occ = p > (cut if th == "calibrated" else float(th))
                per[k][th].append({"decoded": int(occ.sum()), "false_pos": int((occ & ~label).sum()),
                                   "false_pos_near_robot": int((occ & ~label & near[e]).sum()),
                                   "robot_cells": int((occ & ~label & inside[e]).sum()),
                                   "false_neg": int((~occ & label).sum()),
                                   "iou": float((occ & label).sum() / max((occ | label).sum(), 1))})

    def mean(rows: list[dict]) -> dict:
        return {k: round(float(np.mean([r[k] for r in rows])), 3) for k in rows[0]}

    groups = {"all": slice(None), "static_center": slice(0, 4), "random": slice(4, None)}

    return {"model": str(args.model), "camera_stride": stride, "scenes": len(qs), "seed": args.seed,
            "ticks": args.ticks, "weights": {"occ_pos_weight": w_far, "near": w_near, "near_m": near_m},
            "calibrated_thresholds": {"far": round(w_far / (1 + w_far), 4), "near": round(w_near / (1 + w_near), 4)},
            "label_cells": round(float(np.mean(labels)), 3),
            "inputs": {k: mean(v) for k, v in inputs.items()},
            "decoded": {g: {k: {t: mean(v[sl]) for t, v in d.items()} for k, d in per.items()}
                        for g, sl in groups.items()}}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, default=Path("models/candidates/perception-s4-it358.pt"))
    ap.add_argument("--scenes", type=int, default=16)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--ticks", type=int, default=12)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.scenes < 5:
        ap.error("--scenes must be >= 5 (four static_center poses and at least one random scene)")
    out = run(args)
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return out


if __name__ == "__main__":
    main()
