"""Deploy voxelizer (``cobotguard.perception``) against the training sim's (``cobotguard_train.sim``): the figures
of ``docs/perception.md``.

    .venv/bin/python bench/voxelize_parity.py [--envs 32] [--seed 100]

Renders random training scenes (robot, tool, obstacles, sensor noise, dropout, camera pose jitter) and prints
three tables, each cell fraction over all frames and cells:

1. Same frames: each rendered depth image, quantised to the bus's uint16 mm, goes with the calibrated camera
   pose to both voxelizers; the training side is its ``camera.voxelize`` (occupied) and its ``labels.occluded``
   (unknown) evaluated on that frame. At the training stride (4: 106 x 60) and the sim camera's full 424 x 240.
2. Resolution: one scene rendered at stride 4 (what training feeds the model) and at stride 1 (what the deploy
   camera sends), the occupied cells compared; and the deploy path on ``CameraFrame.strided(4)`` of the full frame.
3. The training ``occluded`` label (noise-free depth, a ray that hits nothing = seen, the true jittered pose)
   against the deploy path's unknown cells, one difference at a time.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch
from cobotguard.interface import messages as M
from cobotguard.perception.frame import CameraFrame
from cobotguard.perception.grid import FREE, OCCUPIED, UNKNOWN
from cobotguard.perception.voxelize import Voxelizer
from cobotguard.sim.camera import fill_depth_frame
from cobotguard_train.sim import camera as tcam
from cobotguard_train.sim import labels
from cobotguard_train.sim.config import CameraConfig, TaskConfig
from cobotguard_train.sim.env import BatchedSim


def frames_of(sim: BatchedSim, depth: torch.Tensor) -> list[CameraFrame]:
    """Rendered depth (E, H', W') [m] -> bus frames (uint16 mm, the strided image's intrinsics, calibrated pose)."""
    cam = replace(sim.camera, width_px=sim.rays.width, height_px=sim.rays.height)
    return [CameraFrame.from_message(fill_depth_frame(M.DepthFrame(), d.numpy(), cam, i)) for i, d in enumerate(depth)]


def occluded(sim: BatchedSim, depth: torch.Tensor, o: torch.Tensor, R: torch.Tensor) -> np.ndarray:
    E = depth.shape[0]
    return labels.occluded(depth, o.expand(E, 3), R.expand(E, 3, 3), sim.centres, sim.camera, sim.cfg.camera.stride,
                           sim.cfg.voxel_m, sim.dims).numpy()


def same_frames(vox: Voxelizer, stride: int, envs: int, seed: int) -> dict:
    sim = BatchedSim(TaskConfig(camera=CameraConfig(stride=stride)), envs)
    state = sim.reset(torch.Generator().manual_seed(seed))
    frames = frames_of(sim, state.depth)
    depth = torch.from_numpy(np.stack([f.depth_raw.astype(np.float32) * np.float32(f.depth_scale_m) for f in frames]))
    o, R = sim.cam_pos0, sim.cam_R0
    occ = tcam.voxelize(depth, o.expand(envs, 3), R.expand(envs, 3, 3), sim.rays, sim.cfg.workspace_lower_m,
                        sim.cfg.voxel_m, sim.dims).numpy() > 0
    theirs = np.where(occ, OCCUPIED, np.where(occluded(sim, depth, o, R), UNKNOWN, FREE))
    ours = np.stack([vox.voxelize(f) for f in frames])
    return {"image": f"{sim.rays.width}x{sim.rays.height}", "frames": envs, "cells": ours.size,
            "cells that differ": int((ours != theirs).sum()), "all states": (ours == theirs).mean(),
            "occupied": ((ours == OCCUPIED) == occ).mean(),
            "unknown": ((ours == UNKNOWN) == (theirs == UNKNOWN)).mean(),
            "occupied fraction (deploy, training)": f"{(ours == OCCUPIED).mean():.4f}, {occ.mean():.4f}"}


def resolution(vox: Voxelizer, envs: int, seed: int) -> dict:
    s4, s1 = (BatchedSim(TaskConfig(camera=CameraConfig(stride=s)), envs) for s in (4, 1))
    state = s4.reset(torch.Generator().manual_seed(seed))
    a4 = state.voxels.numpy() > 0
    a4b = s4.observe(state, gen=torch.Generator().manual_seed(seed + 1)).voxels.numpy() > 0
    full = s1.observe(state, gen=torch.Generator().manual_seed(seed + 2))
    a1 = full.voxels.numpy() > 0
    sub = np.stack([vox.voxelize(f.strided(4)) == OCCUPIED for f in frames_of(s1, full.depth)])
    return {"occupied fraction: stride 4, stride 1, deploy on strided(4) of stride 1":
            f"{a4.mean():.4f}, {a1.mean():.4f}, {sub.mean():.4f}",
            "stride 1 vs stride 4": (a1 == a4).mean(), "deploy strided(4) of stride 1 vs stride 4": (sub == a4).mean(),
            "stride 4 vs stride 4, another noise draw (the floor)": (a4b == a4).mean()}


def label_gap(stride: int, envs: int, seed: int) -> dict:
    sim = BatchedSim(TaskConfig(camera=CameraConfig(stride=stride)), envs)
    cc = sim.cfg.camera
    state = sim.reset(torch.Generator().manual_seed(seed))
    prims = sim.render_prims(state, sim.kin.link_transforms(state.q))
    clean = tcam.cast(state.cam_pos, state.cam_R, sim.rays, prims, torch.Generator().manual_seed(seed + 1))
    measured = tcam.sensor_effects(clean, sim.camera, state.cam_noise, cc.depth_quantum_m,
                                   torch.Generator().manual_seed(seed + 2))
    o, R = sim.cam_pos0, sim.cam_R0
    label = occluded(sim, clean, state.cam_pos, state.cam_R)  # what the training label is
    nominal = occluded(sim, clean, o, R)
    missed = occluded(sim, torch.where(torch.isfinite(clean), clean, torch.zeros_like(clean)), o, R)
    deploy = occluded(sim, measured, o, R)  # = the deploy path's unknown cells on that frame (table 1)
    return {"image": f"{sim.rays.width}x{sim.rays.height}", "label vs deploy unknown": (label == deploy).mean(),
            "pose: true vs calibrated": (label == nominal).mean(),
            "a ray that hits nothing: seen vs no return": (nominal == missed).mean(),
            "noise and dropout": (missed == deploy).mean(), "label unknown fraction": label.mean(),
            "deploy unknown fraction": deploy.mean()}


def show(title: str, rows: list[dict]) -> None:
    print(f"\n{title}\n")
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(f"{v:.4f}" if isinstance(v, float) else str(v) for v in r.values()) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=32, help="frames per table row (the stride-1 rows use a quarter)")
    ap.add_argument("--seed", type=int, default=100)
    args = ap.parse_args()
    vox = Voxelizer()
    few = max(args.envs // 4, 1)
    show("1. Same frames, deploy vs training (fraction of cells that agree)",
         [same_frames(vox, 4, args.envs, args.seed), same_frames(vox, 1, few, args.seed)])
    show("2. Resolution (same scenes; occupied cells)", [resolution(vox, few, args.seed)])
    show("3. Training occluded label vs deploy unknown, one difference at a time",
         [label_gap(4, args.envs, args.seed), label_gap(1, few, args.seed)])


if __name__ == "__main__":
    main()
