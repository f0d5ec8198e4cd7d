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
    assert set(s.rewards) == {"position_tracking", "position_fine", "orientation_tracking", "smoothness_1",
                              "smoothness_2"}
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


def test_episodes_end_and_reset_per_env_not_in_lockstep():
    """The first reset starts each env at a random step of its episode; each env then ends its episode on its
    own step, and only the envs that end are reset (the others keep their state)."""
    n = 16
    sim = BatchedSim(TaskConfig(episode_s=0.1), n, render=False)  # 5 steps per episode
    g = torch.Generator().manual_seed(0)
    s = sim.reset(g)
    t0 = s.t.clone()
    assert len(set(t0.tolist())) > 1
    dones = []
    for _ in range(sim.cfg.episode_steps):
        before = s
        s = sim.step(s, 0.02 * torch.ones(n, 6), g)
        dones.append(s.done.clone())
        kept = ~s.done
        assert (s.t[s.done] == 0).all() and (s.t[kept] == before.t[kept] + 1).all()
        assert torch.equal(s.tool_size[kept], before.tool_size[kept])  # ongoing episodes untouched
    D = torch.stack(dones)  # (steps, n)
    assert (D.sum(0) == 1).all()  # every env ended exactly once
    assert torch.equal(D.float().argmax(0), sim.cfg.episode_steps - 1 - t0)


def test_reset_pool_hands_out_episodes_drawn_ahead_in_order():
    """With ``reset_pool`` the envs that end take the next rows of a batch of fresh episodes drawn (and
    rendered) together: each row is what ``_fresh`` drew for it, handed out once, in order, and the pool is
    drawn again when it runs out; more ends at once than the pool holds are drawn on the spot."""
    n, P = 6, 4
    sim = BatchedSim(TaskConfig(episode_s=0.1), n, reset_pool=P)  # 5 steps per episode, camera on
    assert BatchedSim(TaskConfig(), n).reset_pool == 0  # CPU default: no pool
    g = torch.Generator().manual_seed(0)
    s = sim.reset(g)
    drawn = []
    take = sim._fresh

    def spy(k, gen):
        out = take(k, gen)
        drawn.append(out)
        return out

    sim._fresh = spy
    handed, seen = [], 0
    for _ in range(3 * sim.cfg.episode_steps):
        s = sim.step(s, 0.02 * torch.ones(n, 6), g)
        for i in s.done.nonzero().squeeze(-1).tolist():
            handed.append((s.tool_size[i].clone(), s.depth[i].clone(), int(s.t[i])))
        seen += int(s.done.sum())
    pooled = [(p.tool_size[j], p.depth[j]) for p in drawn if p.q.shape[0] == P for j in range(P)]
    assert seen >= 2 * P and len(drawn) >= 2
    matched = 0
    for size, depth, t in handed:
        assert t == 0
        hit = [k for k, (ps, pd) in enumerate(pooled) if torch.equal(ps, size)]
        if hit:
            assert torch.equal(pooled[hit[0]][1], depth)  # the rendered frame travels with its episode
            matched += 1
    assert matched >= seen - sum(1 for p in drawn if p.q.shape[0] != P) * n  # all but the drawn-on-the-spot ones
    order = [next(k for k, (ps, _) in enumerate(pooled) if torch.equal(ps, size)) for size, _, _ in handed
             if any(torch.equal(ps, size) for ps, _ in pooled)]
    assert order == sorted(order) and len(set(order)) == len(order)  # in order, each once


def test_moving_obstacles_move_and_stay_near_workspace():
    cfg = TaskConfig(obstacles=ObstacleConfig(box_count=(2, 2), cylinder_count=(1, 1), moving_prob=1.0,
                                              speed_m_s=(0.4, 0.4)), crossing_prob=0.0)
    sim = BatchedSim(cfg, E, render=False)
    g = torch.Generator().manual_seed(0)
    s = sim.reset(g)
    c0 = s.scene.box_centre
    active = c0[..., 2] > 0
    for _ in range(200):
        s = sim.step(s, torch.zeros(E, 6), g)
    active &= s.scene.box_centre[..., 2] > 0  # a slot of a new episode may be parked (clear of the robot)
    moved = (s.scene.box_centre - c0).norm(dim=-1)
    assert (moved[active] > 0.05).all()
    speed = s.scene.box_vel[..., :2].norm(dim=-1)
    assert torch.allclose(speed[active], torch.tensor(0.4), atol=1e-5)
    xy = s.scene.box_centre[..., :2][active]
    assert (xy > torch.tensor(cfg.workspace_lower_m[:2]) - 0.05).all()
    assert (xy < torch.tensor(cfg.workspace_upper_m[:2]) + 0.05).all()


def test_targets_from_free_space_for_the_whole_tool_box():
    """Waypoints are free (ESDF > 0.1 m) at the TCP and at the 8 corners of the tool box there."""
    from cobotguard_train.sim.kinematics import tool_corners
    from cobotguard_train.sim.scene import scene_sdf

    sim = BatchedSim(TASKS["dynamic"], 64, render=False)
    s = sim.reset(torch.Generator().manual_seed(3))
    T = torch.eye(4).repeat(64, 1, 1)
    T[:, :3, :3], T[:, :3, 3] = s.target_R, s.target_pos
    pts = torch.cat([s.target_pos.unsqueeze(1), tool_corners(T, s.tool_size, s.tool_offset)], 1)
    sdf = scene_sdf(s.scene, pts).min(-1).values
    assert (sdf > 0.1).float().mean() > 0.95


def test_tool_boxes_contain_the_gripper_and_pass_the_interface():
    """Sampled tool regions always enclose the gripper and are accepted by the interface's one range check;
    the tool fill starts at 0 (an empty tool region)."""
    from cobotguard.interface.commands import tool_range_error
    from cobotguard.robot.table import INDY7

    sim = BatchedSim(TASKS["default"], 256, render=False)
    s = sim.reset(torch.Generator().manual_seed(4))
    g_lo, g_hi = (torch.tensor(b) for b in INDY7.gripper.bounds_m())
    lo, hi = s.tool_offset - s.tool_size / 2, s.tool_offset + s.tool_size / 2
    assert (lo <= g_lo + 1e-6).all() and (hi >= g_hi - 1e-6).all()
    assert all(tool_range_error(a.tolist(), b.tolist()) is None for a, b in zip(s.tool_size, s.tool_offset))
    assert s.tool_fill.min() < 0.05 and sim.cfg.tool_fill[0] == 0.0


def test_moving_targets_and_crossing_obstacles():
    cfg = dataclasses.replace(TASKS["default"], moving_target_prob=1.0, crossing_prob=1.0)
    sim = BatchedSim(cfg, 32, render=False)
    g = torch.Generator().manual_seed(5)
    s = sim.reset(g)
    s = s.replace(t=torch.zeros_like(s.t))
    speed = s.target_vel.norm(dim=-1)
    assert torch.allclose(speed, torch.tensor(cfg.target_speed_m_s), atol=1e-5)
    p0 = s.target_pos
    s = sim.step(s, torch.zeros(32, 6), g)
    assert (s.target_pos - p0).norm(dim=-1).max() <= cfg.target_speed_m_s * cfg.control_dt_s + 1e-6
    # slot 0 of every env is a crossing box at a y edge heading toward the target (unless parked by clear_robot)
    c, v = s.scene.box_centre[:, 0], s.scene.box_vel[:, 0]
    standing = c[:, 2] > 0
    assert standing.float().mean() > 0.5
    to_target = s.target_pos[:, :2] - c[:, :2]
    moving = v[:, :2].norm(dim=-1) > 1e-3
    assert ((v[:, :2] * to_target).sum(-1)[standing & moving] > 0).all()


def test_nominal_controller_reaches_targets_within_limits():
    sim = BatchedSim(dataclasses.replace(TASKS["empty"], moving_target_prob=0.0), 16, render=False)
    g = torch.Generator().manual_seed(0)
    s = sim.reset(g)
    s = s.replace(t=torch.zeros_like(s.t))  # no waypoint change within the test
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


def test_camera_latency_delivers_each_frame_latency_steps_later():
    """camera.latency_steps = 2 at period 3: the voxels at tick c are those a delay-free sim shows at c - 2 (same
    seed, same renders), a new episode's first frame at once; the latency must stay below the period."""
    import torch
    from cobotguard_train.sim.config import TASKS
    from cobotguard_train.sim.env import BatchedSim

    base = TASKS["dynamic"]
    runs = []
    for latency in (0, 2):
        cam_cfg = dataclasses.replace(base.camera, period_steps=3, latency_steps=latency, stride=6.0)
        sim = BatchedSim(dataclasses.replace(base, camera=cam_cfg), 2, "cpu")
        g = torch.Generator().manual_seed(0)
        st = sim.reset(g)
        vox = [st.voxels]
        for _ in range(9):
            st = sim.step(st, torch.zeros(2, 6), g, auto_reset=False)
            vox.append(st.voxels)
        runs.append(vox)
    now, late = runs
    assert torch.equal(late[0], now[0]) and torch.equal(late[1], now[0])  # the first frame at once
    for c in range(2, 10):
        assert torch.equal(late[c], now[c - 2]), c
    assert not torch.equal(now[3], now[0]) and not torch.equal(late[4], late[5])  # frames do change
    with pytest.raises(ValueError, match="latency_steps"):
        dataclasses.replace(base.camera, period_steps=3, latency_steps=3)


def test_without_labels_the_rollout_is_the_same():
    """labels=False skips the grid labels only: the same seed gives the same joints, voxels, costs and rewards."""
    task = dataclasses.replace(TASKS["default"], camera=dataclasses.replace(TASKS["default"].camera, stride=8.0))
    runs = []
    for labels in (True, False):
        sim = BatchedSim(task, 3, "cpu", labels=labels)
        g = torch.Generator().manual_seed(5)
        st = sim.reset(g)
        for _ in range(4):
            st = sim.step(st, 0.01 * torch.ones(3, 6), g)
        runs.append(st)
    a, b = runs
    assert b.esdf.numel() == 0 and b.occupancy.numel() == 0 and b.occluded.numel() == 0 and a.esdf.numel() > 0
    assert torch.equal(a.q, b.q) and torch.equal(a.voxels, b.voxels)
    for k in a.costs:
        assert torch.equal(a.costs[k], b.costs[k])
    for k in a.rewards:
        assert torch.equal(a.rewards[k], b.rewards[k])


def test_the_policy_trains_with_the_camera_of_its_perception_model():
    """task_for: the stride, period and latency a perception model file records set the policy's camera."""
    from cobotguard_train.perception.train import PerceptionTrainConfig
    from cobotguard_train.policy.task import task_for
    from cobotguard_train.sim.config import TASKS

    cam = task_for(TASKS["default"], {"camera_stride": 2.0, "camera_period_steps": 3,
                                      "camera_latency_steps": 2}).camera
    assert (cam.stride, cam.period_steps, cam.latency_steps) == (2.0, 3, 2)
    assert task_for(TASKS["default"], {}).camera.latency_steps == 0  # model files from before the option
    with pytest.raises(ValueError, match="camera_latency"):
        PerceptionTrainConfig(camera_period=3, camera_latency=3)


def test_a_tick_reads_back_from_the_device_only_where_it_must(read_backs):
    """On a GPU every value a tick reads back to Python (``.item()``, ``bool(t.any())``, ``nonzero``) stalls the
    launch queue until the device catches up. A tick without resets reads back only whether a target is due, the
    camera's phase from the clock (a CPU tensor: no device round trip) and whether an env ended; the sensor model
    reads none (its per-env noise is applied whatever its values, a zero std or rate changing nothing)."""
    from cobotguard_train.sim import camera as cam

    Reads = read_backs
    sim = BatchedSim(TASKS["default"], 8, "cpu", reset_pool=8)
    g = torch.Generator().manual_seed(0)
    s = sim.reset(g)
    assert s.clock.device.type == "cpu"
    a = torch.zeros(8, sim.kin.dof)
    s = sim.step(s, a, g)
    steps = 6  # two camera frames at period 3, no episode ends
    with Reads() as r:
        for _ in range(steps):
            s = sim.step(s, a, g)
    assert not bool(s.done.any()) and s.clock.device.type == "cpu"
    due = [c for c in r.calls if c[0] == "aten._local_scalar_dense.default" and c[1] == torch.bool]
    clock = [c for c in r.calls if c[0] == "aten._local_scalar_dense.default" and c[1] == torch.long]
    ended = [c for c in r.calls if c[0] == "aten.nonzero.default"]
    assert len(due) == len(clock) == len(ended) == steps and len(r.calls) == 3 * steps, r.calls
    # as on CUDA: the targets drawn every tick and kept only where due; then the clock and the ended envs alone
    for every in (False, True):
        sim = BatchedSim(TASKS["default"], 8, "cpu", reset_pool=8)
        sim.sample_targets_every_tick = every
        g = torch.Generator().manual_seed(0)
        hold, ticks = sim.cfg.target_hold_steps, 24
        s = sim.reset(g).replace(t=hold - 1 - 3 * torch.arange(8))  # each env due once, at a tick of its own
        before = s.target_pos.clone()
        moved = []
        with Reads() as r:
            for _ in range(ticks):
                prev, s = s.target_pos, sim.step(s, a, g, auto_reset=False)
                moved.append((s.target_pos - prev).norm(dim=-1) > 0.01)  # a new target, not the moving one's step
        assert len(r.calls) == (1 if every else 2) * ticks  # auto_reset off: no ended-envs read-back here
        assert torch.equal(torch.stack(moved).sum(0), torch.ones(8, dtype=torch.long)), torch.stack(moved).sum(0)
        assert ((s.target_pos - before).norm(dim=-1) > 0.01).all()
    depth = torch.full((8, 4, 5), 1.0)
    with Reads() as r:
        out = cam.sensor_effects(depth, sim.camera, s.cam_noise, 0.001, g)
        zero = cam.sensor_effects(depth, sim.camera, cam.SensorNoise(*(torch.zeros(8),) * 3), 0.001, g)
    assert not r.calls and out.shape == depth.shape and torch.equal(zero, depth)
