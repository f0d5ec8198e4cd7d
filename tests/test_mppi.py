"""The MPPI baseline (cobotguard.control.mppi): the torch FK and distances pinned to the numpy / Pinocchio ones, the
cost terms, cost-to-go and softmax on hand-built cases, the sampler in a kinematic loop (reaches, keeps clear), and
the registry entry through the pipeline (bad inputs hold) and headless eval. Small sample counts throughout."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from cobotguard import eval as ev
from cobotguard.control import mppi_costs as costs
from cobotguard.control import registry
from cobotguard.control.apf import Apf, ApfConfig
from cobotguard.control.distance import scene_distances
from cobotguard.control.distance_torch import box_sdf, cylinder_sdf, scene_min_sdf, scene_tensors
from cobotguard.control.kinematics import ArmKinematics
from cobotguard.control.mppi import Mppi, MppiConfig, MppiController, bspline_basis, sample_bank, shift
from cobotguard.control.observation import CommandState, ObservationBuilder, Stamped
from cobotguard.control.pipeline import make_pipeline
from cobotguard.geometry import rpy_to_matrix
from cobotguard.interface.commands import Goal
from cobotguard.robot.table import INDY7
from cobotguard.robot.torch_fk import TorchArm
from cobotguard.scenario import Obstacle, load_scenario

HOME = np.asarray(INDY7.q_home_rad)
DOWN = (math.pi, 0.0, math.pi)  # tool z pointing down, as in every scenario
SMALL = MppiConfig(samples=64)
GOAL = Goal((0.5, 0.0, 0.3), DOWN)
F32 = dict(dtype=torch.float32)


@pytest.fixture(scope="module")
def kin():
    return ArmKinematics()


def test_torch_fk_and_spheres_match_pinocchio(kin):
    arm = TorchArm()
    q = np.random.default_rng(0).uniform(kin.lower, kin.upper, (32, 6))
    R, p = arm.links(torch.tensor(q, **F32))
    R_tcp, p_tcp = arm.tcp(R, p)
    spheres = arm.spheres(R, p)
    apf = Apf(ApfConfig(), kin)  # the APF baseline's control points: the same sphere model in numpy
    for i in range(len(q)):
        T, _, T_tcp, _ = kin.link_jacobians(q[i])
        np.testing.assert_allclose(R[i].numpy(), T[:, :3, :3], atol=1e-5)
        np.testing.assert_allclose(p[i].numpy(), T[:, :3, 3], atol=1e-5)
        np.testing.assert_allclose(R_tcp[i].numpy(), T_tcp[:3, :3], atol=1e-5)
        np.testing.assert_allclose(p_tcp[i].numpy(), T_tcp[:3, 3], atol=1e-5)
        centres, radius, _ = apf.control_points(T, T_tcp, None)
        np.testing.assert_allclose(spheres[i].numpy(), centres, atol=1e-5)
    np.testing.assert_allclose(arm.sphere_radius.numpy(), radius, atol=1e-7)


def test_torch_distances_match_the_numpy_ones_and_move_obstacles_along_their_velocity():
    rng = np.random.default_rng(1)
    P = rng.uniform([-0.4, -0.9, -0.1], [1.2, 0.9, 0.6], (4000, 3))
    obstacles = (Obstacle("box", (0.1, 0.2, 0.3), (0.5, -0.1, 0.15), yaw=0.4),
                 Obstacle("cylinder", (0.08, 0.35), (0.4, 0.3, 0.175), velocity=(0.0, -0.2, 0.0)),
                 Obstacle("box", (0.15, 0.1, 0.2), (0.2, 0.2, 0.1), yaw=-1.2))
    d_np, _ = scene_distances(P, obstacles, INDY7.table)  # (4, N): the obstacles, then the table
    Pt = torch.tensor(P, dtype=torch.float64)
    kw = dict(dtype=torch.float64)
    np.testing.assert_allclose(box_sdf(Pt, torch.tensor(obstacles[0].position, **kw), torch.tensor((0.05, 0.1, 0.15),
                                                                                                    **kw), 0.4),
                               d_np[0], atol=1e-12)
    np.testing.assert_allclose(cylinder_sdf(Pt, torch.tensor(obstacles[1].position, **kw), 0.08, 0.175), d_np[1],
                               atol=1e-12)
    scene = scene_tensors(obstacles, INDY7.table, "cpu", torch.float64)
    t_s = torch.tensor([0.0, 0.5], **kw)
    got = scene_min_sdf(Pt.view(1, 1, -1, 3).expand(1, 2, -1, 3), scene, t_s)  # (1, 2, N)
    np.testing.assert_allclose(got[0, 0].numpy(), d_np.min(axis=0), atol=1e-12)
    later = tuple(Obstacle(ob.shape, ob.size, tuple(ob.position_at(0.5)), ob.velocity, ob.yaw) for ob in obstacles)
    np.testing.assert_allclose(got[0, 1].numpy(), scene_distances(P, later, INDY7.table)[0].min(axis=0), atol=1e-12)
    still = scene_min_sdf(Pt.view(1, 1, -1, 3).expand(1, 2, -1, 3),
                          scene_tensors(obstacles, INDY7.table, "cpu", torch.float64, predict_motion=False), t_s)
    np.testing.assert_allclose(still[0, 1].numpy(), d_np.min(axis=0), atol=1e-12)  # held where it is now
    table_off = scene_min_sdf(Pt.view(1, 1, -1, 3), scene, t_s[:1], torch.zeros(len(P), dtype=torch.bool))
    np.testing.assert_allclose(table_off[0, 0].numpy(), d_np[:3].min(axis=0), atol=1e-12)


def test_collision_term_on_a_sphere_inside_a_box():
    """Spheres of radius 0.04 against a 0.2 m cube, threshold 0.05: at its centre (distance -0.1, clearance -0.14)
    the term is clamp(0.05 + 0.14, 0, 0.2) / 0.25 = 0.76; 0.02 m above the top (clearance -0.02) 0.28; 0.3 m above
    nothing; a sphere deep inside saturates at 0.2 / 0.25."""
    box = Obstacle("box", (0.2, 0.2, 0.2), (0.5, 0.0, 0.3))
    scene = scene_tensors((box,), None, "cpu", torch.float64)
    centres = torch.tensor([[0.5, 0.0, 0.3], [0.5, 0.0, 0.42], [0.5, 0.0, 0.7]], dtype=torch.float64)
    sdf = scene_min_sdf(centres.view(1, 1, 3, 3), scene, torch.zeros(1, dtype=torch.float64))
    clearance = sdf - 0.04
    np.testing.assert_allclose(clearance[0, 0].numpy(), [-0.14, -0.02, 0.26], atol=1e-12)
    per_sphere = [costs.collision(clearance[..., i:i + 1], 0.05).item() for i in range(3)]
    assert per_sphere == pytest.approx([0.76, 0.28, 0.0])
    assert costs.collision(clearance, 0.05).item() == pytest.approx(1.04)
    assert costs.collision(torch.tensor([[[-1.0]]]), 0.05).item() == pytest.approx(0.8)  # saturates


def test_joint_bound_and_stop_terms_by_hand():
    lower, upper = torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 2.0])
    vmax = torch.tensor([1.0, 1.0])
    # band 0.1: angles allowed in [-0.9, 0.9] and [-1.8, 1.8], speeds in [-0.9, 0.9]
    q = torch.tensor([[[0.0, 0.0], [1.2, 0.0], [0.0, -2.1], [1.2, -2.1]]])
    qd = torch.zeros_like(q)
    got = costs.joint_bounds(q, qd, lower, upper, vmax, 0.1)
    np.testing.assert_allclose(got[0].numpy(), [0.0, 0.3, 0.3, math.hypot(0.3, 0.3)], atol=1e-6)
    qd = torch.tensor([[[0.5, 0.0], [1.3, -1.2], [0.0, 0.0], [0.0, 0.0]]])
    got = costs.joint_bounds(torch.zeros_like(qd), qd, lower, upper, vmax, 0.1)
    np.testing.assert_allclose(got[0].numpy(), [0.0, 0.5, 0.0, 0.0], atol=1e-6)
    # stop: decel 1.5 over steps of 0.1 s, 3 steps -> stoppable speeds 0.45, 0.3, 0.15
    v_stop = costs.stop_speeds(torch.full((3,), 0.1), 1.5)
    np.testing.assert_allclose(v_stop.numpy(), [0.45, 0.3, 0.15], atol=1e-6)
    qd = torch.tensor([[[0.45, -0.5], [0.4, 0.0], [0.0, 0.15]]])  # (1, 3, 2)
    np.testing.assert_allclose(costs.stop(qd, v_stop)[0].numpy(), [0.05**2, 0.1**2, 0.0], atol=1e-7)


def test_goal_terms_vanish_at_the_goal_and_grow_off_it(kin):
    arm = TorchArm(dtype=torch.float64)
    q = torch.tensor(HOME[None], dtype=torch.float64)
    R_tcp, p_tcp = arm.tcp(*arm.links(q))
    p_goal, R_goal = p_tcp[0], R_tcp[0]
    assert costs.goal_position(p_tcp.view(1, 1, 3), p_goal).item() == pytest.approx(0.0, abs=1e-12)
    assert costs.goal_orientation(R_tcp.view(1, 1, 3, 3), R_goal).item() == pytest.approx(0.0, abs=1e-12)
    off = p_goal + torch.tensor([0.03, 0.04, 0.0], dtype=torch.float64)
    assert costs.goal_position(p_tcp.view(1, 1, 3), off).item() == pytest.approx(0.05)
    # turned by theta about the goal's z: rows of I - Rz(theta) have norms 2 sin(theta/2), 2 sin(theta/2), 0
    theta = 0.3
    Rz = torch.tensor(rpy_to_matrix((0.0, 0.0, theta)), dtype=torch.float64)
    got = costs.goal_orientation((R_goal @ Rz).view(1, 1, 3, 3), R_goal).item()
    assert got == pytest.approx(4 * math.sin(theta / 2))


def test_cost_to_go_and_softmax_weights_by_hand():
    c = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 4.0]], dtype=torch.float64)
    # gamma 0.5: C_0 = 1 + 0.5 * 2 + 0.25 * 3, C_1 = 2 + 0.5 * 3, C_2 = 3
    np.testing.assert_allclose(costs.discounted_cost_to_go(c, 0.5).numpy(), [[2.75, 3.5, 3.0], [1.0, 2.0, 4.0]])
    w = costs.softmax_weights(torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64), 1.0)
    e = np.exp([0.0, -1.0, -2.0])
    np.testing.assert_allclose(w.numpy(), e / e.sum())
    w = costs.softmax_weights(torch.tensor([1000.0, 1002.0], dtype=torch.float64), 2.0)  # no 0 / 0 at large costs
    np.testing.assert_allclose(w.numpy(), [1 / (1 + math.exp(-1)), math.exp(-1) / (1 + math.exp(-1))])
    # the mean update of one step on a hand-built batch: two samples, the cheaper one weighs e / (1 + e)
    m = Mppi(MppiConfig(samples=8, horizon_s=0.04, knot_scale=1, mean_step=1.0))
    u = torch.stack([torch.ones(2, 6), -torch.ones(2, 6)])
    w = costs.softmax_weights(torch.tensor([0.0, 1.0]), m.cfg.beta)
    np.testing.assert_allclose(torch.einsum("n,nhj->hj", w, u).numpy(), np.full((2, 6), (1 - math.exp(-1)) /
                                                                                 (1 + math.exp(-1))), atol=1e-6)


def test_sample_bank_is_smooth_fixed_and_the_rows_start_with_mean_null_brake():
    B = bspline_basis(25, 6)
    np.testing.assert_allclose(B.sum(axis=1), 1.0, atol=1e-12)
    assert B[0, 0] == pytest.approx(1.0) and B[-1, -1] == pytest.approx(1.0)
    bank = sample_bank(256, 25, 6, 4, seed=0)
    assert bank.shape == (256, 25, 6) and torch.equal(bank, sample_bank(256, 25, 6, 4, seed=0))
    assert bank.std().item() == pytest.approx(0.6, abs=0.2)  # knots ~ N(0, 1), smoothed
    # smooth along the horizon: white noise would have |step change| ~ 1.4 |value|
    assert (bank.diff(dim=1).abs().mean() < 0.7 * bank.abs().mean()).item()
    m = Mppi(SMALL)
    qd0 = torch.tensor([0.5, -0.05, 0.0, 0.0, 0.0, 0.0])
    mean = 0.1 * torch.ones(SMALL.steps, 6)
    u = m.controls(mean, qd0)
    assert u.shape == (64, SMALL.steps, 6) and u.abs().max() <= SMALL.max_accel_rad_s2
    assert torch.equal(u[0], mean) and torch.equal(u[1], torch.zeros_like(mean))
    _, qd = m.rollout(torch.zeros(6), qd0, u[2:3])
    assert qd[0, -1].abs().max() < 1e-6  # the brake row ends at rest
    assert torch.equal(shift(mean)[:-1], mean[1:]) and torch.equal(shift(mean)[-1], mean[-1])


def _loop(ctl: MppiController, q0, goal: Goal, obstacles=(), ticks=100, mode="engage"):
    """Closed kinematic loop (the arm at each command) -> joint angles per tick (ticks + 1, 6)."""
    build = ObservationBuilder(ctl.needs)
    q, out = np.asarray(q0, dtype=float), [np.asarray(q0, dtype=float)]
    for k in range(ticks):
        t = 0.02 * k
        obs = build.build(t, CommandState(goal, mode), Stamped((q, None), t),
                          sources={"ground_truth": lambda t=t: Stamped(obstacles, t)})
        q = ctl.act(obs, q)
        assert q is not None
        out.append(q)
    return np.asarray(out)


def _controller(cfg: MppiConfig = SMALL) -> MppiController:
    return MppiController(make_pipeline("nominal").nominal, cfg)


def test_small_mppi_drives_the_arm_to_a_goal_in_free_space(kin):
    q0 = np.array([-0.300185, -0.666367, -1.428796, 0.0, -1.04643, -0.300185])  # TCP at (0.5, -0.35, 0.25)
    goal = Goal((0.5, -0.1, 0.3), DOWN)
    qs = _loop(_controller(), q0, goal, ticks=100)
    err = [np.linalg.norm(kin.fk(q)[:3, 3] - goal.position) for q in qs]
    assert err[0] > 0.25 and err[-1] < 0.02 and err[50] < err[0]
    assert np.abs(np.diff(qs, axis=0)).max() / 0.02 <= 0.8 * INDY7.vmax_rad_s.max()


def test_small_mppi_keeps_clear_of_a_box_on_the_straight_path(kin):
    """static_center's geometry: the straight TCP path from y = +0.35 to y = -0.35 runs through a box; the body's
    spheres and the tool box (Protective) keep clear of it at every tick."""
    sc = load_scenario("static_center")
    box = sc.obstacles[0]
    goal = Goal(tuple(map(float, sc.goal_path.final_target()[0])), DOWN)
    ctl = _controller(MppiConfig(samples=64))
    qs = _loop(ctl, sc.q0_rad, goal, (box,), ticks=150, mode="protective")
    apf = Apf(ApfConfig(), kin)
    worst = np.inf
    for q in qs:
        T, _, T_tcp, _ = kin.link_jacobians(q)
        p, r, _ = apf.control_points(T, T_tcp, sc.tool)
        d, _ = scene_distances(p, (box,), None)
        worst = min(worst, float((d[0] - r).min()))
    err = [np.linalg.norm(kin.fk(q)[:3, 3] - goal.position) for q in qs]
    assert worst > 0.0, worst
    assert err[-1] < err[0] - 0.1  # it comes closer (and stops in front of the box: the 0.5 s horizon's local minimum)


def _tick(pipe, now, obstacles, goal=GOAL, gt_stamp=None, mode="engage"):
    obs = ObservationBuilder(pipe.controller.needs).build(
        now, CommandState(goal, mode), Stamped((HOME, None), now),
        sources={"ground_truth": (lambda: None) if obstacles is None
                 else (lambda: Stamped(obstacles, now if gt_stamp is None else gt_stamp))})
    return pipe.step(obs)


def _pipeline():
    pipe = make_pipeline("nominal")  # the mppi entry with a small config: same pipeline, cheap ticks
    pipe.controller = MppiController(pipe.nominal, SMALL)
    return pipe


def test_registry_entry_defaults_and_bad_inputs_never_move_the_arm():
    s = registry.spec("mppi")
    assert s.needs == frozenset({"ground_truth"}) and not s.requires_policy
    cfg = MppiConfig()
    assert (cfg.samples, cfg.horizon_s, cfg.steps, cfg.step_s) == (4000, 0.5, 25, 0.02)  # the paper's
    with pytest.raises(ValueError, match="whole number"):
        MppiConfig(horizon_s=0.51)
    with pytest.raises(ValueError, match="device"):
        MppiConfig(device="tpu")
    pipe = _pipeline()
    assert pipe.controller.active in registry.ACTIVE_LABELS and pipe.controller.name == "mppi"
    out = _tick(pipe, 0.0, ())
    assert out.controller == "mppi" and np.abs(out.q_cmd_rad - HOME).max() > 1e-6  # it moves on good input
    nan = Obstacle("box", (0.1, 0.1, 0.1), (0.5, 0.0, 0.2))
    object.__setattr__(nan, "position", (float("nan"), 0.0, 0.2))  # as a bad ground-truth sample would be
    cases = {"nan obstacle": dict(obstacles=(nan,)), "no ground truth": dict(obstacles=None),
             "stale ground truth": dict(obstacles=(), gt_stamp=-1.0),
             "goal outside the goal box": dict(obstacles=(), goal=Goal((2.0, 0.0, 0.3), DOWN)),
             "nan goal": dict(obstacles=(), goal=Goal((float("nan"), 0.0, 0.3), DOWN))}
    for what, kw in cases.items():
        pipe = _pipeline()
        for k in range(3):
            out = _tick(pipe, 0.02 * k, **kw)
            assert out.controller == "hold", what
            np.testing.assert_array_equal(out.q_cmd_rad, HOME, err_msg=what)


def test_the_tool_box_counts_in_protective_mode_only(kin):
    """A box just below the tool box (clear of the body): its clearance shows in Protective, not in Engage."""
    T_tcp = kin.fk(HOME)
    under = Obstacle("box", (0.1, 0.1, 0.1), (float(T_tcp[0, 3]), float(T_tcp[1, 3]), float(T_tcp[2, 3]) - 0.2))
    seen = {}
    for mode in ("engage", "protective"):
        pipe = _pipeline()
        _tick(pipe, 0.0, (under,), mode=mode)
        seen[mode] = pipe.controller.last.best_min_clearance_m
    assert seen["protective"] < 0.05 < seen["engage"]


def test_eval_free_space_runs_mppi_through_the_pipeline():
    runner = ev.EvalRunner("mppi")
    runner.use(MppiController(runner.pipeline.nominal, SMALL))
    r = ev.run_trial(load_scenario("free_space"), runner, seed=0)
    assert not r.body_collision and r.final_error_m < 0.01
    assert set(r.active_ticks) <= {"mppi", "hold"} and r.active_ticks["mppi"] > 0


def test_cli_eval_runs_the_default_mppi(tmp_path, capsys):
    """The paper's config (4000 samples) through ``cobotguard eval``, on a 0.1 s scenario (5 ticks)."""
    sc = tmp_path / "short.yaml"
    sc.write_text("name: short\nduration: 0.1\ngoal_path: {waypoints: [[0.45, -0.2, 0.4]]}\n"
                  "robot: {q0: [-0.029807, -0.274061, -1.600547, 0.0, -1.266985, -0.029807]}\n")
    assert ev.main(["--scenario", str(sc), "--controller", "mppi", "--trials", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["controller"] == "mppi" and report["perception"] == ["ground_truth"]
    assert report["active_share"].get("mppi", 0) > 0
