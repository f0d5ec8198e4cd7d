"""Every registered scenario config builds, resets and steps with the right shapes and no NaN; the
functional API is deterministic under a seeded generator; episodes end and reset; the nominal controller
reaches its targets in free space."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from cobotguard_train.sim.config import TASKS, ObstacleConfig, TaskConfig
from cobotguard_train.sim.env import BatchedSim, State
from cobotguard_train.sim.nominal import nominal_action

E = 3


def _check(sim: BatchedSim, s: State) -> None:
    X, Y, Z = sim.cfg.grid_dims
    dof = sim.kin.dof
    assert s.q.shape == s.qdot.shape == s.q_des_1.shape == (E, dof)
    assert s.tcp_pos.shape == (E, 3) and s.tcp_R.shape == (E, 3, 3) and s.tool_corners.shape == (E, 8, 3)
    assert s.depth.shape == (E, sim.rays.height, sim.rays.width)
    assert s.voxels.shape == s.esdf.shape == s.occupancy.shape == s.occluded.shape == (E, X, Y, Z)
    assert s.voxels.dtype == torch.uint8 and s.occupancy.dtype == s.occluded.dtype == torch.bool
    assert set(s.costs) == {"collision", "tool_violation", "ee_speed", "joint_speed"}
    assert set(s.rewards) == {"position_tracking", "orientation_tracking", "smoothness_1", "smoothness_2"}
    for name, x in [(f.name, getattr(s, f.name)) for f in dataclasses.fields(s)]:
        tensors = x.values() if isinstance(x, dict) else (x if isinstance(x, tuple) else [x])
        for t in tensors:
            if t.is_floating_point():
                assert torch.isfinite(t).all(), name
    for v in list(s.costs.values()) + list(s.rewards.values()):
        assert v.shape == (E,)
    assert ((s.depth == 0) | (s.depth >= sim.camera.min_range_m)).all()


@pytest.mark.parametrize("name", sorted(TASKS))
def test_every_config_resets_and_steps(name):
    sim = BatchedSim(TASKS[name], E)
    g = torch.Generator().manual_seed(0)
    s = sim.reset(g)
    _check(sim, s)
    assert s.voxels.sum() > 0 and s.occupancy.sum() > 0
    for _ in range(2):
        s = sim.step(s, 0.05 * torch.randn(E, sim.kin.dof, generator=g), g)
        _check(sim, s)


def test_deterministic_under_seed():
    sim = BatchedSim(TASKS["default"], E)
    a = sim.step(sim.reset(torch.Generator().manual_seed(7)), torch.zeros(E, 6), torch.Generator().manual_seed(1))
    b = sim.step(sim.reset(torch.Generator().manual_seed(7)), torch.zeros(E, 6), torch.Generator().manual_seed(1))
    assert torch.equal(a.voxels, b.voxels) and torch.equal(a.q, b.q) and torch.equal(a.esdf, b.esdf)


def test_episode_ends_and_resets():
    sim = BatchedSim(TaskConfig(episode_s=0.06), E, render=False)
    g = torch.Generator().manual_seed(0)
    s = sim.reset(g)
    q0 = s.q
    for i in range(3):
        s = sim.step(s, 0.1 * torch.ones(E, 6), g)
        assert bool(s.done.all()) == (i == 2)
    assert (s.t == 0).all() and not torch.allclose(s.q, q0)


def test_moving_obstacles_move_and_stay_near_workspace():
    cfg = TaskConfig(obstacles=ObstacleConfig(box_count=(2, 2), cylinder_count=(1, 1), moving_prob=1.0,
                                                  speed_m_s=(0.4, 0.4)))
    sim = BatchedSim(cfg, E, render=False)
    g = torch.Generator().manual_seed(0)
    s = sim.reset(g)
    c0 = s.scene.box_centre
    active = c0[..., 2] > 0
    for _ in range(200):
        s = sim.step(s, torch.zeros(E, 6), g)
    moved = (s.scene.box_centre - c0).norm(dim=-1)
    assert (moved[active] > 0.05).all()
    speed = s.scene.box_vel[..., :2].norm(dim=-1)
    assert torch.allclose(speed[active], torch.tensor(0.4), atol=1e-5)
    xy = s.scene.box_centre[..., :2][active]
    assert (xy > torch.tensor(cfg.workspace_lower_m[:2]) - 0.05).all()
    assert (xy < torch.tensor(cfg.workspace_upper_m[:2]) + 0.05).all()


def test_targets_from_free_space():
    sim = BatchedSim(TASKS["dynamic"], 64, render=False)
    s = sim.reset(torch.Generator().manual_seed(3))
    from cobotguard_train.sim.scene import scene_sdf

    sdf = scene_sdf(s.scene, s.target_pos.unsqueeze(1))[:, 0]
    assert (sdf > 0.1).float().mean() > 0.95


def test_nominal_controller_reaches_targets_within_limits():
    sim = BatchedSim(TASKS["empty"], 16, render=False)
    g = torch.Generator().manual_seed(0)
    s = sim.reset(g)
    for _ in range(140):
        s = sim.step(s, nominal_action(sim, s), g)
        assert s.costs["joint_speed"].sum() == 0 and s.costs["ee_speed"].sum() == 0
    err = (s.target_pos - s.tcp_pos).norm(dim=-1)
    assert err.median() < 0.01


def test_camera_period_keeps_the_last_frame_between_renders():
    """camera.period_steps = 3: frames at steps 0, 3, 6 ...; in between the observation is the last frame
    while the labels (ESDF, occupancy) follow the moving obstacles every step."""
    import dataclasses

    import torch
    from cobotguard_train.sim.config import TASKS
    from cobotguard_train.sim.env import BatchedSim

    base = TASKS["dynamic"]
    cfg = dataclasses.replace(base, camera=dataclasses.replace(base.camera, period_steps=3))
    sim = BatchedSim(cfg, 2, "cpu")
    g = torch.Generator().manual_seed(0)
    s0 = sim.reset(g)
    zero = torch.zeros(2, 6)
    s1 = sim.step(s0, zero, g)
    s2 = sim.step(s1, zero, g)
    s3 = sim.step(s2, zero, g)
    assert torch.equal(s1.depth, s0.depth) and torch.equal(s2.voxels, s0.voxels)
    assert not torch.equal(s3.depth, s0.depth)  # a new frame (new noise at least)
    assert not torch.equal(s1.esdf, s0.esdf)  # labels move with the obstacles
    with pytest.raises(ValueError, match="period_steps"):
        dataclasses.replace(base.camera, period_steps=0)
