"""The torch training simulator against the deployment path's MuJoCo sim (``cobotguard.sim``) on the same
scenes: depth frame -> voxelization agreement, and body-collision flags vs MuJoCo contacts."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cobotguard_train.sim.config import CameraConfig, ObstacleConfig, TaskConfig
from cobotguard_train.sim.env import BatchedSim
from cobotguard_train.sim.scene import Scene, scene_sdf

pytest.importorskip("mujoco")
from cobotguard.scenario import Obstacle  # noqa: E402
from cobotguard.sim.camera import DepthCamera, DepthNoise, depth_to_points  # noqa: E402
from cobotguard.sim.world import SimWorld  # noqa: E402

OBSTACLES = (
    Obstacle("box", (0.12, 0.2, 0.35), (0.5, 0.15, 0.175), yaw=0.4),
    Obstacle("cylinder", (0.06, 0.45), (0.4, -0.25, 0.225)),
    Obstacle("box", (0.3, 0.1, 0.1), (0.65, -0.05, 0.05)),
)
CFG = TaskConfig(
    obstacles=ObstacleConfig(box_count=(2, 2), cylinder_count=(1, 1)), finger_open_m=0.0,
    camera=CameraConfig(stride=1, noise_k=0.0, dropout=0.0, depth_quantum_m=0.0, jitter_pos_m=0.0,
                        jitter_rot_rad=0.0),
)


def torch_scene(E: int) -> Scene:
    boxes = [o for o in OBSTACLES if o.shape == "box"]
    cyls = [o for o in OBSTACLES if o.shape == "cylinder"]

    def rep(x):
        return torch.tensor(x, dtype=torch.float32).unsqueeze(0).expand(E, *np.shape(x)).clone()

    return Scene(rep([o.position for o in boxes]), rep([o.yaw for o in boxes]),
                 rep([[s / 2 for s in o.size] for o in boxes]), torch.zeros(E, len(boxes), 3),
                 rep([o.position for o in cyls]), rep([o.size[0] for o in cyls]), rep([o.size[1] / 2 for o in cyls]),
                 torch.zeros(E, len(cyls), 3))


def voxelize_np(points: np.ndarray, cfg: TaskConfig) -> np.ndarray:
    grid = np.zeros(cfg.grid_dims, dtype=np.uint8)
    ijk = np.floor((points - np.asarray(cfg.workspace_lower_m)) / cfg.voxel_m).astype(int)
    ok = ((ijk >= 0) & (ijk < np.asarray(cfg.grid_dims))).all(1)
    grid[tuple(ijk[ok].T)] = 1
    return grid


@pytest.fixture(scope="module")
def world():
    w = SimWorld()
    w.set_obstacles(OBSTACLES)
    return w


@pytest.mark.parametrize("q", [(0.0, 0.0, -np.pi / 2, 0.0, -np.pi / 2, 0.0), (0.5, -0.3, -1.2, 0.4, -1.0, 0.8)])
def test_voxels_agree_with_mujoco_depth(world, q):
    world.reset(np.array(q))
    depth_mj = DepthCamera(noise=DepthNoise(0.0, 0.0, 0.0)).render_ideal(world.model, world.data)
    vox_mj = voxelize_np(depth_to_points(depth_mj), CFG)
    sim = BatchedSim(CFG, 1)
    s = sim.reset(torch.Generator().manual_seed(0))
    s = sim.observe(s.replace(q=torch.tensor([q], dtype=torch.float32), scene=torch_scene(1),
                              tool_fill=torch.zeros(1)))
    vox = s.voxels[0].numpy()
    agree = (vox == vox_mj).mean()
    assert agree >= 0.98, agree
    # Depth itself, on pixels both see (edges differ by a pixel at most).
    both = (depth_mj > 0) & (s.depth[0].numpy() > 0)
    assert np.median(np.abs(depth_mj[both] - s.depth[0].numpy()[both])) < 1e-3


def test_collision_flags_agree_with_mujoco_contacts(world):
    rng = np.random.default_rng(0)
    home = np.array([0.0, 0.0, -np.pi / 2, 0.0, -np.pi / 2, 0.0])
    qs = home + rng.uniform(-2.0, 2.0, size=(200, 6))
    sim = BatchedSim(CFG, len(qs), render=False)
    T = sim.kin.link_transforms(torch.tensor(qs, dtype=torch.float32))
    centres, radii = sim.kin.spheres(T)
    ours = ((scene_sdf(torch_scene(len(qs)), centres) - radii).min(-1).values < 0).numpy()
    theirs = []
    for q in qs:
        world.reset(q)
        # Links only: MuJoCo also reports palm/finger contacts, which Table I counts under the tool region.
        theirs.append(any(a.startswith("link") for a, _ in world.contacts().pairs))
    theirs = np.array(theirs)
    assert 0.15 < theirs.mean() < 0.85  # the sample exercises both outcomes
    assert (ours == theirs).mean() >= 0.95, (ours == theirs).mean()
