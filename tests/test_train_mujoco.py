"""The torch training simulator against the deployment path's MuJoCo sim (``cobotguard.sim``) on the same
scenes: depth frame -> voxelization agreement (at stride 1, and at the training stride and camera rate), and the
one collision rule (body = links 1-6, tool = gripper + tool box, counted in Protective mode only)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cobotguard_train.sim import costs as cost_fns
from cobotguard_train.sim.camera_check import (
    CFG,
    HOME,
    random_obstacles,
    scene_from_obstacles,
    trajectory_iou,
    voxelize_np,
)
from cobotguard_train.sim.config import CameraConfig
from cobotguard_train.sim.env import BatchedSim
from cobotguard_train.sim.kinematics import tool_corners
from cobotguard_train.sim.scene import Scene, scene_sdf

pytest.importorskip("mujoco")
from cobotguard.interface.commands import Tool  # noqa: E402
from cobotguard.robot.table import INDY7  # noqa: E402
from cobotguard.scenario import Obstacle  # noqa: E402
from cobotguard.sim.camera import DepthCamera, DepthNoise, depth_to_points  # noqa: E402
from cobotguard.sim.world import SimWorld  # noqa: E402

OBSTACLES = (
    Obstacle("box", (0.12, 0.2, 0.35), (0.5, 0.15, 0.175), yaw=0.4),
    Obstacle("cylinder", (0.06, 0.45), (0.4, -0.25, 0.225)),
    Obstacle("box", (0.3, 0.1, 0.1), (0.65, -0.05, 0.05)),
)


def torch_scene(E: int) -> Scene:
    return scene_from_obstacles([OBSTACLES] * E)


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


def test_voxels_at_the_training_stride_and_rate_match_mujoco_frames():
    """The training camera as configured (``CameraConfig()``: its stride, a frame every ``period_steps`` ticks)
    against the MuJoCo sim's full 424 x 240 frames along a moving arm and a crossing obstacle, noise-free
    (``camera_check.trajectory_iou``). Frames: each training frame vs MuJoCo's frame of the same state, IoU >= 0.9
    (the rays are the only difference). Observations: at every 50 Hz tick, our last frame vs the last frame of a
    15 Hz MuJoCo camera (the deployed rate); this adds the drift between the 16.7 and 15 Hz clocks, which no
    stride removes (stride 1 reaches 0.94 here); the figures per stride are in docs/training_sim.md."""
    cc = CameraConfig()
    assert cc.period_steps == 3
    r = trajectory_iou(cc)
    assert r["training_frames"] == 30 and r["mujoco_frames"] == 27
    assert np.mean(r["frames"]) >= 0.9, (np.mean(r["frames"]), np.min(r["frames"]))
    assert np.mean(r["observations"]) >= 0.85, (np.mean(r["observations"]), np.min(r["observations"]))
    coarse = trajectory_iou(CameraConfig(stride=4.0))  # the former default misses thin slices of surface
    assert np.mean(coarse["frames"]) < np.mean(r["frames"]) - 0.05


def test_collision_rule_agrees_with_mujoco_contacts():
    """The same configurations and obstacles in both sims give the same body and tool flags: the MuJoCo
    contacts of links 1-6 / of the palm and fingers vs the training sim's link spheres / gripper boxes, and the
    Table I tool flag (gripper contact or a tool corner within the margin, Protective only) with random tools of
    the trained range. Flags of the batched sim come from ``costs.cost_indicators`` itself."""
    rng = np.random.default_rng(0)
    sets = [OBSTACLES] + [random_obstacles(rng) for _ in range(4)]
    per_set = 100
    qs = HOME + rng.uniform(-2.0, 2.0, size=(len(sets) * per_set, 6))
    (lo_min, lo_max), (hi_min, hi_max) = (np.array(x).T for x in INDY7.tool_range.box_limits_m(INDY7.gripper))
    lo, hi = rng.uniform(lo_min, lo_max, size=(len(qs), 3)), rng.uniform(hi_min, hi_max, size=(len(qs), 3))
    size, offset = hi - lo, (hi + lo) / 2
    protective = rng.random(len(qs)) < 0.5

    sim = BatchedSim(CFG, len(qs), render=False)
    T = sim.kin.link_transforms(torch.tensor(qs, dtype=torch.float32))
    centres, radii = sim.kin.spheres(T)
    scene = scene_from_obstacles([sets[i // per_set] for i in range(len(qs))])
    corners = tool_corners(T[:, -1], torch.tensor(size, dtype=torch.float32), torch.tensor(offset, dtype=torch.float32))
    grip = cost_fns.gripper_clearance(scene, T[:, -1], sim._grip_centre, sim._grip_half)
    E = len(qs)
    costs = cost_fns.cost_indicators(scene_sdf(scene, centres) - radii, scene_sdf(scene, corners), grip,
                                     torch.tensor(protective), torch.zeros(E), torch.zeros(E, 6), sim.kin.vmax)
    ours = {"body": costs["collision"].numpy() > 0, "gripper": (grip < 0).numpy(),
            "tool": costs["tool_violation"].numpy() > 0}
    theirs = {k: np.zeros(len(qs), dtype=bool) for k in ours}
    w = SimWorld()
    for k, obstacles in enumerate(sets):
        w.set_obstacles(obstacles)
        for i in range(k * per_set, (k + 1) * per_set):
            w.set_mode("protective" if protective[i] else "engage")
            w.set_tool(Tool(tuple(size[i]), tuple(offset[i])))
            w.reset(qs[i])
            c = w.contacts()
            theirs["body"][i], theirs["gripper"][i], theirs["tool"][i] = c.body, c.gripper, c.tool
    agree = {k: float((ours[k] == theirs[k]).mean()) for k in ours}
    for k in ours:  # the sample exercises both outcomes of every flag
        assert 0.05 < theirs[k].mean() < 0.95, (k, theirs[k].mean())
    assert not theirs["tool"][~protective].any() and not ours["tool"][~protective].any()  # Engage: no tool cost
    assert (theirs["gripper"] & ~theirs["body"]).any()  # gripper-only contacts occur, and are no body collision
    assert min(agree.values()) >= 0.98, agree
