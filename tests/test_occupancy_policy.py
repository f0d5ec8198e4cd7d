"""Occupancy policies (``PolicyConfig.occupancy_input``): the privileged teacher's clearance features computed from
an occupancy grid (``cobotguard.learn.clearance``) agree with the ground truth on the training sim's own grid and
never err on the unsafe side there; the robot's own cells do not count; the deployed policy core computes exactly
the training evaluator's features from the bus bytes and steps on the grid; a wrong-shaped, stale or misplaced grid
publishes nothing; the exporter refuses what it cannot build."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from cobotguard.control.kinematics import ArmKinematics  # noqa: E402
from cobotguard.control.observation import CommandState, Stamped  # noqa: E402
from cobotguard.interface import messages as M  # noqa: E402
from cobotguard.interface.commands import Goal, Tool  # noqa: E402
from cobotguard.learn.clearance import OccupancyFeatures, feature_dim, voxel_centres  # noqa: E402
from cobotguard.learn.kinematics import TorchKinematics  # noqa: E402
from cobotguard.learn.policy import Actor, PolicyConfig, policy_observation  # noqa: E402
from cobotguard.perception import grid  # noqa: E402
from cobotguard.policy.core import PolicyCore, PolicyCoreConfig, PolicyInputs  # noqa: E402
from cobotguard.robot.table import INDY7  # noqa: E402
from cobotguard_train.sim.clearance import privileged_features, split_clearance  # noqa: E402
from cobotguard_train.sim.config import TASKS  # noqa: E402
from cobotguard_train.sim.env import BatchedSim  # noqa: E402
from cobotguard_train.sim.nominal import BatchedNominal, nominal_action  # noqa: E402

DT = 0.02
HOME = np.array(INDY7.q_home_rad)
GOAL = Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0))


@pytest.fixture(scope="module")
def rollout():
    """States of 16 static-task envs under the nominal controller, every 10th of 150 ticks, with their grids."""
    cfg = dataclasses.replace(TASKS["static"], protective_prob=1.0)
    sim = BatchedSim(cfg, 16, "cpu", render=False)
    nominal = BatchedNominal(sim.kin, dt_s=cfg.control_dt_s)
    gen = torch.Generator().manual_seed(5)
    st = sim.reset_aligned(gen)
    states = []
    for t in range(150):
        st = sim.step(st, nominal_action(sim, st, nominal), gen, auto_reset=False)
        if t % 10 == 0:
            states.append(st)
    return sim, states


def test_features_of_the_true_grid_match_the_ground_truth_and_never_read_safe_what_is_close(rollout):
    sim, states = rollout
    err, n, unsafe, close = 0.0, 0, 0, 0
    for st in states:
        truth, c_true = privileged_features(sim, st, None)
        est, c_est = privileged_features(sim, st, None, occupied=st.occupancy)
        assert est.shape == truth.shape == (sim.num_envs, feature_dim())
        m = c_true < 0.2
        err += float((c_est - c_true).abs()[m].sum())
        n += int(m.sum())
        near = c_true < 0.05
        close += int(near.sum())
        unsafe += int((near & (c_est > 0.1)).sum())
    assert n > 500 and close > 50  # the nominal controller passes obstacles and the table closely
    assert err / n < 0.02  # 1-1.3 cm measured (learn.clearance.OCCUPANCY_CUBE_HALF_M)
    assert unsafe == 0


def test_the_robots_own_cells_do_not_count(rollout):
    """A grid that holds only the robot's and the tool box's own cells reads as the table alone."""
    sim, states = rollout
    st = states[3]
    from cobotguard.learn.clearance import self_cells

    own = self_cells(sim.kin, st.q, st.tool_size, st.tool_offset, sim.centres).view(-1, *sim.dims)
    assert int(own.sum()) > 0
    empty = torch.zeros_like(own)
    with_robot, _ = privileged_features(sim, st, None, occupied=own)
    table_only, _ = privileged_features(sim, st, None, occupied=empty)
    assert torch.equal(with_robot, table_only)
    links, corners = split_clearance(privileged_features(sim, st, None, occupied=~own)[1])
    assert float(links.min()) < 0.05  # the rest of the grid full: everything is close


def test_the_nearest_cell_sdf_is_the_dense_one_to_the_last_bit():
    """The CPU's k-d tree path (``OccupancySDF`` "nearest") gives the dense path's values exactly: on empty, sparse,
    full and walled grids, at probes inside cells, on their faces and far away, and where a probe has more
    candidate cells than the tree is asked for (a wall, a full grid: the fall-back to all cells)."""
    from cobotguard.learn.clearance import OccupancySDF

    c = voxel_centres()
    dims = INDY7.workspace.dims
    gen = torch.Generator().manual_seed(3)
    lo = torch.tensor(INDY7.workspace.lower_m)
    hi = lo + torch.tensor(dims) * INDY7.workspace.voxel_m
    occ = torch.zeros(6, c.shape[0], dtype=torch.bool)
    for e, n in enumerate((1, 10, 100, 600)):
        occ[e, torch.randperm(c.shape[0], generator=gen)[:n]] = True
    occ[4] = True  # the grid full
    occ = occ.view(6, *dims)
    occ[5, 6, :, 2:] = True  # a wall: equidistant cells for probes in front of it
    occ = torch.cat([occ, torch.zeros(1, *dims, dtype=torch.bool)])  # and an empty grid
    pts = lo - 0.3 + torch.rand(7, 400, 3, generator=gen) * (hi - lo + 0.6)
    cells = c[torch.randint(0, c.shape[0], (7, 100), generator=gen)]
    pts[:, :100] = cells + (torch.rand(7, 100, 3, generator=gen) - 0.5) * 0.03  # in and about the cubes
    pts[:, 100:130] = cells[:, :30] + torch.tensor([0.0125, 0.0, 0.0])  # on a face
    wall_x = float(c.view(*dims, 3)[6, 0, 0, 0])
    pts[5, 130:200, 0] = wall_x + torch.linspace(0.02, 0.6, 70)  # straight out from the wall
    dense = OccupancySDF(occ, c, method="dense")(pts)
    nearest = OccupancySDF(occ, c, method="nearest")
    assert OccupancySDF(occ, c).method == "nearest"  # the CPU's default
    assert torch.equal(dense, nearest(pts))
    assert torch.isfinite(dense).all()  # the table bounds every probe, the empty grid's too
    with pytest.raises(ValueError, match="method"):
        OccupancySDF(occ, c, method="fast")


def test_the_cpus_own_cell_test_on_the_occupied_cells_alone_is_the_full_one(rollout):
    """``seen_cells`` tests only the occupied cells for the robot's own on the CPU; the result is the full test's."""
    from cobotguard.learn.clearance import seen_cells, self_cells

    sim, states = rollout
    for st in states[::4]:
        own = self_cells(sim.kin, st.q, st.tool_size, st.tool_offset, sim.centres).view(-1, *sim.dims)
        occ = st.occupancy | (own & (torch.rand(own.shape) < 0.5))  # some of the robot's own cells seen
        assert torch.equal(seen_cells(sim.kin, occ, st.q, st.tool_size, st.tool_offset, sim.centres), occ & ~own)


def _occupancy_actor(seed: int = 0) -> Actor:
    torch.manual_seed(seed)
    actor = Actor(PolicyConfig(latent_dim=feature_dim(), hidden=(32, 16), occupancy_input=True))
    with torch.no_grad():
        actor.net[-1].weight.mul_(100.0)
        actor.norm.mean.normal_()
        actor.norm.var.uniform_(0.5, 2.0)
    return actor.eval()


def _grid_bytes(rng) -> np.ndarray:
    """A predicted-occupancy grid's bus bytes with a box of p ~ 0.9 in front of the robot and noise below 0.5."""
    p = rng.uniform(0.0, 0.45, INDY7.workspace.dims)
    p[4:7, 8:12, 1:6] = 0.9
    return grid.occupancy_bytes(p)


def test_the_policy_core_computes_the_evaluators_features_from_the_bus_bytes_and_steps_on_the_grid():
    actor = _occupancy_actor()
    core = PolicyCore(actor, ArmKinematics().fk, DT, PolicyCoreConfig(previous_action="own"))
    assert core.input_name == "occupancy"
    tool = Tool((0.1, 0.08, 0.12), (0.0, 0.0, 0.05))
    command = CommandState(GOAL, tool=tool)
    rng = np.random.default_rng(0)
    q = HOME + 0.05 * rng.standard_normal(6)
    joints = tuple(Stamped(q, 0.02 * k) for k in (3, 2, 1))
    cells = _grid_bytes(rng)
    seen = []
    orig = core.observation
    core.observation = lambda latent, cmd: (seen.append(np.array(latent)), orig(latent, cmd))[1]
    out = core.step(PolicyInputs(0.06, None, 0, joints, command, occupancy=Stamped(cells, 0.06),
                                 occupancy_origin_ns=77))
    assert out.q_rad is not None and out.origin_stamp_ns == 77
    # the evaluator's path: p >= 0.5 of the same grid, the training sim's torch kinematics
    kin = TorchKinematics()
    occ = torch.as_tensor(grid.occupancy_probability(cells) >= 0.5)[None]
    ref = OccupancyFeatures(kin)(occ, torch.tensor(q, dtype=torch.float32)[None],
                                 torch.tensor(tool.size, dtype=torch.float32)[None],
                                 torch.tensor(tool.offset, dtype=torch.float32)[None])
    np.testing.assert_allclose(seen[0], ref[0].numpy(), atol=1e-5)
    assert float(np.abs(seen[0]).sum()) > 0
    T = kin.link_transforms(torch.tensor(np.stack([q] * 3), dtype=torch.float32))[:1, -1]
    obs = policy_observation(torch.tensor(np.stack([q] * 3), dtype=torch.float32)[None], torch.zeros(1, 6), ref,
                             torch.tensor(GOAL.position, dtype=torch.float32)[None],
                             torch.tensor(_rot(GOAL), dtype=torch.float32)[None],
                             T[:, :3, 3], T[:, :3, :3], torch.tensor([False]),
                             torch.tensor(tool.size, dtype=torch.float32)[None],
                             torch.tensor(tool.offset, dtype=torch.float32)[None])
    u = actor(obs)[0].detach().numpy()
    np.testing.assert_allclose(out.u, u, atol=1e-4)
    # the same grid again (no new arrival): nothing; a new grid: a step whose change feature is the difference
    assert core.step(PolicyInputs(0.07, None, 0, joints, command, occupancy=Stamped(cells, 0.06))).u is None
    out2 = core.step(PolicyInputs(0.08, None, 0, joints, command, occupancy=Stamped(np.zeros_like(cells), 0.08)))
    assert out2.u is not None
    n = feature_dim() // 5
    np.testing.assert_allclose(seen[1][4 * n:], seen[1][:n] - seen[0][:n], atol=1e-6)


def _rot(goal: Goal) -> np.ndarray:
    from cobotguard.geometry import rpy_to_matrix

    return rpy_to_matrix(goal.rpy)


@pytest.mark.parametrize("case", ["shape", "stale", "missing"])
def test_a_bad_or_stale_grid_publishes_nothing(case):
    core = PolicyCore(_occupancy_actor(), ArmKinematics().fk, DT, PolicyCoreConfig(previous_action="own"))
    joints = tuple(Stamped(HOME, 0.02 * k) for k in (3, 2, 1))
    cells = np.zeros(INDY7.workspace.dims, np.uint8)
    occ = {"shape": Stamped(cells[:, :, :6], 0.06), "stale": Stamped(cells, 0.0), "missing": None}[case]
    out = core.step(PolicyInputs(0.06 if case != "stale" else 0.2, None, 0, joints, CommandState(GOAL),
                                 occupancy=occ))
    assert out.target is None and out.u is None
    assert any(kind == "policy_paused" and "occupancy" in msg for _, kind, msg in out.events)


def test_the_policy_service_refuses_a_grid_of_another_origin_or_voxel():
    from cobotguard_services.policy.main import _occupancy

    cells = np.zeros(INDY7.workspace.dims, np.uint8)
    good = grid.encode_grid(cells, 1, 5)
    value, origin = _occupancy(good.SerializeToString())
    assert value.shape == INDY7.workspace.dims and origin == 5
    moved = grid.encode_grid(cells, 1, 5)
    moved.origin_m[:] = [0.0, 0.0, 0.0]
    with pytest.raises(M.DecodeError, match="workspace grid"):
        _occupancy(moved.SerializeToString())
    coarse = grid.encode_grid(cells, 1, 5)
    coarse.voxel_m = 0.1
    with pytest.raises(M.DecodeError, match="workspace grid"):
        _occupancy(coarse.SerializeToString())


def test_the_occupancy_student_starts_as_its_teacher_and_learns_by_dagger(tmp_path):
    """``distill --student-input occupancy``: at iteration 0 the teacher itself on the decoded occupancy's
    features (a deployable file), two toy DAgger iterations train its MLP on them; a teacher of another input, and
    a nominal-prior teacher without ``--on-nominal``, are refused."""
    from cobotguard.learn.perception import PerceptionNet, save_model
    from cobotguard.learn.policy import load_policy, save_policy
    from cobotguard_train.policy.distill import DistillConfig, distill, occupancy_student

    with pytest.raises(ValueError, match="occupancy features"):
        occupancy_student(Actor(PolicyConfig(latent_dim=16, hidden=(8,))))
    torch.manual_seed(0)
    teacher = Actor(PolicyConfig(latent_dim=feature_dim(), hidden=(16, 8)))
    save_policy(tmp_path / "teacher.pt", teacher, {"privileged": True, "nominal_prior": True})
    save_model(tmp_path / "perc.pt", PerceptionNet(), {"camera_stride": 8.0, "camera_period_steps": 3}, half=False)
    base = dict(teacher=tmp_path / "teacher.pt", perception=tmp_path / "perc.pt", num_envs=4, steps_per_env=4,
                beta_iterations=0, device="cpu", student_input="occupancy", task="static",
                previous_action="commanded")
    with pytest.raises(ValueError, match="on-nominal"):
        distill(DistillConfig(out_dir=tmp_path / "no", iterations=0, **base), progress=False)
    distill(DistillConfig(out_dir=tmp_path / "zero", iterations=0, on_nominal=True, **base), progress=False)
    zero, info = load_policy(tmp_path / "zero" / "policy.pt")  # deployable
    assert zero.cfg.occupancy_input and info["student_input"] == "occupancy" and info["nominal_prior"] is True
    assert torch.equal(zero.net[0].weight, teacher.net[0].weight)
    distill(DistillConfig(out_dir=tmp_path / "two", iterations=2, on_nominal=True, **base), progress=False)
    two, info2 = load_policy(tmp_path / "two" / "policy.pt")
    assert two.cfg.occupancy_input and info2["iterations"] == 2
    assert not torch.equal(two.net[0].weight, teacher.net[0].weight)  # the MLP learnt
    assert voxel_centres().shape == (int(np.prod(INDY7.workspace.dims)), 3)


def test_the_policy_file_decides_its_cells_size():
    """``PolicyConfig.occupancy_cube_half_m`` is what the core computes with (and out of range is refused)."""
    rng = np.random.default_rng(3)
    cells = _grid_bytes(rng)
    q = HOME + 0.05 * rng.standard_normal(6)
    joints = tuple(Stamped(q, 0.02 * k) for k in (3, 2, 1))
    seen = {}
    for h in (0.0, 0.025):
        torch.manual_seed(0)
        actor = Actor(PolicyConfig(latent_dim=feature_dim(), hidden=(8,), occupancy_input=True,
                                   occupancy_cube_half_m=h)).eval()
        core = PolicyCore(actor, ArmKinematics().fk, DT, PolicyCoreConfig(previous_action="own"))
        assert core.features.cube_half_m == h
        orig = core.observation

        def spy(latent, cmd, h=h, orig=orig):
            seen[h] = np.array(latent)
            return orig(latent, cmd)

        core.observation = spy
        core.step(PolicyInputs(0.06, None, 0, joints, CommandState(GOAL), occupancy=Stamped(cells, 0.06)))
    n = feature_dim() // 5
    assert (seen[0.0][:n] >= seen[0.025][:n] - 1e-6).all() and (seen[0.0][:n] > seen[0.025][:n] + 0.01).any()
    with pytest.raises(ValueError, match="half a voxel"):
        PolicyConfig(latent_dim=feature_dim(), occupancy_input=True, occupancy_cube_half_m=0.05)


def test_the_policy_file_decides_which_cells_count_as_occupied():
    """``PolicyConfig.occupancy_threshold``: cells of p = 0.7 count at 0.5, not at 0.9 (then as an empty grid)."""
    p = np.zeros(INDY7.workspace.dims)
    p[4:7, 8:12, 1:6] = 0.7
    joints = tuple(Stamped(HOME, 0.02 * k) for k in (3, 2, 1))
    seen = {}
    for thr, cells in ((0.5, p), (0.9, p), (0.9, np.zeros_like(p))):
        torch.manual_seed(0)
        actor = Actor(PolicyConfig(latent_dim=feature_dim(), hidden=(8,), occupancy_input=True,
                                   occupancy_threshold=thr)).eval()
        core = PolicyCore(actor, ArmKinematics().fk, DT, PolicyCoreConfig(previous_action="own"))
        orig, this = core.observation, (thr, float(cells.max()))

        def spy(latent, cmd, key=this, orig=orig):
            seen[key] = np.array(latent)
            return orig(latent, cmd)

        core.observation = spy
        core.step(PolicyInputs(0.06, None, 0, joints, CommandState(GOAL),
                               occupancy=Stamped(grid.occupancy_bytes(cells), 0.06)))
    np.testing.assert_array_equal(seen[(0.9, 0.7)], seen[(0.9, 0.0)])
    assert not np.allclose(seen[(0.5, 0.7)], seen[(0.9, 0.7)])
    with pytest.raises(ValueError, match="occupancy_threshold"):
        PolicyConfig(occupancy_threshold=1.0)


def test_the_clearance_window_reads_an_obstacles_speed_from_frames_every_third_tick():
    """``ClearanceWindow``: 1 tick is the one-tick change; over a camera's period (3) a clearance that moves only
    when a frame lands (0.03 m every 3rd tick: 0.01 m a tick) reads 0.01 m a tick at every tick once the window
    is full, where the one-tick change reads 0, 0, 0.03; an env's fresh start drops its history, the others keep
    theirs; a window under one whole tick is refused."""
    from cobotguard.learn.clearance import ClearanceWindow

    one, three = ClearanceWindow(1), ClearanceWindow(3)
    got1, got3 = [], []
    for t in range(10):
        c = torch.tensor([[0.5 - 0.03 * (t // 3)], [0.2]])  # env 0 sees frames every 3 ticks, env 1 stands
        got1.append(one.change(c)[:, 0].tolist())
        got3.append(three.change(c)[:, 0].tolist())
    np.testing.assert_allclose([g[0] for g in got1], [0, 0, 0, -0.03, 0, 0, -0.03, 0, 0, -0.03], atol=1e-7)
    np.testing.assert_allclose([g[0] for g in got3[3:]], [-0.01] * 7, atol=1e-7)
    assert got3[0] == [0.0, 0.0] and all(g[1] == 0.0 for g in got3)
    np.testing.assert_allclose(got3[1][0], 0.0, atol=1e-7)  # ticks 0-1 hold one frame: no change yet
    c = torch.tensor([[0.1], [0.3]])
    out = three.change(c, fresh=torch.tensor([True, False]))
    assert out[0, 0] == 0.0 and abs(float(out[1, 0]) - 0.1 / 3) < 1e-6  # env 1: (0.3 - 0.2) / 3
    out = three.change(torch.tensor([[0.16], [0.3]]))
    assert abs(float(out[0, 0]) - 0.06) < 1e-6  # one tick of history since its start: 0.06 / 1
    with pytest.raises(ValueError, match="whole ticks"):
        ClearanceWindow(0)
    with pytest.raises(ValueError, match="occupancy_change_ticks"):
        PolicyConfig(occupancy_change_ticks=2.5)


def test_the_policy_file_decides_the_change_window_and_the_evaluator_and_core_agree(rollout):
    """``PolicyConfig.occupancy_change_ticks`` reaches the policy core's features, and the training side's
    features with a window (``privileged_features(window=)``) are the core's ``OccupancyFeatures`` of the same
    grids, tick for tick, change included."""
    from cobotguard.learn.clearance import ClearanceWindow

    actor = Actor(PolicyConfig(latent_dim=feature_dim(), hidden=(8,), occupancy_input=True,
                               occupancy_change_ticks=3)).eval()
    core = PolicyCore(actor, ArmKinematics().fk, DT, PolicyCoreConfig(previous_action="own"))
    assert core.features.window.ticks == 3
    sim, states = rollout
    kin = TorchKinematics()
    window, ours = ClearanceWindow(3), OccupancyFeatures(kin, change_ticks=3)
    n = feature_dim() // 5
    for k, st in enumerate(states[:5]):
        fresh = torch.full((st.q.shape[0],), k == 0)
        a, _ = privileged_features(sim, st, None, fresh, occupied=st.occupancy, window=window)
        b = ours(st.occupancy, st.q, st.tool_size, st.tool_offset, fresh=fresh)
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
        if k >= 2:
            assert a[:, -n:].abs().max() > 0  # the arm moves: the change is read
