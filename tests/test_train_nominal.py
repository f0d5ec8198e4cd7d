"""Train-deploy parity of the nominal controller: the batched torch law equals the ik service's Pinocchio one
(the same joint targets to 1e-4 rad over random configurations and goals), as the law and as the refiner."""

import numpy as np
import pytest
import torch
from cobotguard.control.kinematics import ArmKinematics
from cobotguard.control.nominal import NominalConfig, NominalIk
from cobotguard.geometry import matrix_to_rpy, rpy_to_matrix
from cobotguard.interface.commands import Goal
from cobotguard.robot.table import INDY7
from cobotguard_train.sim.kinematics import TorchKinematics
from cobotguard_train.sim.nominal import BatchedNominal, log3

DT = 0.02


@pytest.fixture(scope="module")
def cases():
    """Random configurations inside the limits and random goals: near (5-30 cm away) and far (anywhere in
    the goal box, any tool-down-ish orientation)."""
    rng = np.random.default_rng(7)
    kin = ArmKinematics()
    lo, hi = kin.lower, kin.upper
    out = []
    while len(out) < 64:
        q_ref = np.asarray(INDY7.q_home_rad) + rng.uniform(-0.8, 0.8, 6)
        q_ref = np.clip(q_ref, lo, hi)
        if len(out) % 2:
            p = kin.fk(q_ref)[:3, 3] + rng.uniform(-0.3, 0.3, 3)
        else:
            p = rng.uniform(INDY7.goal_lower_m, INDY7.goal_upper_m)
        rpy = np.array([np.pi, 0.0, np.pi]) + rng.uniform(-0.6, 0.6, 3)
        out.append((q_ref, Goal(tuple(p), tuple(rpy))))
    return kin, out


def _batched(kin_t, cases):
    q_ref = torch.tensor(np.stack([c[0] for c in cases]), dtype=torch.float64)
    p = torch.tensor(np.stack([c[1].position for c in cases]), dtype=torch.float64)
    R = torch.tensor(np.stack([rpy_to_matrix(c[1].rpy) for c in cases]), dtype=torch.float64)
    return q_ref, p, R


def test_batched_nominal_law_equals_pinocchio(cases):
    kin, cs = cases
    ref = NominalIk(NominalConfig(), DT, kin=kin)
    kin_t = TorchKinematics(dtype=torch.float64)
    q_ref, p, R = _batched(kin_t, cs)
    q_t = BatchedNominal(kin_t, NominalConfig(), DT)(q_ref, p, R).numpy()
    worst = 0.0
    for i, (q0, goal) in enumerate(cs):
        ref.set_goal(goal)
        worst = max(worst, float(np.abs(ref.solve(q0, q0) - q_t[i]).max()))
    assert worst < 1e-4, worst
    # the law moves: targets differ from the previous command (a test that cannot pass by doing nothing)
    assert np.abs(q_t - q_ref.numpy()).max() > 1e-2


def test_batched_refinement_from_a_policy_seed_equals_pinocchio(cases):
    kin, cs = cases
    ref = NominalIk(NominalConfig(), DT, kin=kin)
    kin_t = TorchKinematics(dtype=torch.float64)
    q_ref, p, R = _batched(kin_t, cs)
    seed = q_ref + torch.tensor(np.random.default_rng(3).uniform(-0.05, 0.05, q_ref.shape))
    q_t = BatchedNominal(kin_t, NominalConfig(), DT)(q_ref, p, R, seed=seed).numpy()
    for i, (q0, goal) in enumerate(cs):
        ref.set_goal(goal)
        assert np.abs(ref.solve(seed[i].numpy(), q0) - q_t[i]).max() < 1e-4


def test_the_iks_composition_of_a_nominal_step_correction_is_trainings(cases):
    """A policy on the nominal law's step (``train distill --on-nominal``) acts in training and in the batched
    evaluator as ``q + residual(actor_units(q_nominal - q) + u)``; deployed, the policy core publishes
    ``clip(action_scale * u, +-2L)`` and the ik composes it with its own law's target
    (``NominalCorrection.joints``). The two agree to the law's 1e-4 rad, for measured joints that lag the
    previous command and outputs u beyond the action clip."""
    from cobotguard.control.observation import NominalCorrection
    from cobotguard.learn.policy import PolicyConfig, actor_units, residual

    kin, cs = cases
    cfg = PolicyConfig()
    L = cfg.action_scale_rad * cfg.action_clip
    ref = NominalIk(NominalConfig(), DT, kin=kin)
    kin_t = TorchKinematics(dtype=torch.float64)
    q_ref, p, R = _batched(kin_t, cs)
    rng = np.random.default_rng(11)
    q = q_ref + torch.tensor(rng.uniform(-0.04, 0.04, q_ref.shape))  # the arm behind or ahead of its command
    u = torch.tensor(rng.uniform(-3.0, 3.0, q_ref.shape))
    q_nom = BatchedNominal(kin_t, NominalConfig(), DT)(q_ref, p, R)
    trained = (q + residual(cfg, actor_units(cfg, q_nom - q) + u)).numpy()
    worst = 0.0
    for i, (q0, goal) in enumerate(cs):
        ref.set_goal(goal)
        c = NominalCorrection(np.clip(cfg.action_scale_rad * u[i].numpy(), -2 * L, 2 * L), L)
        worst = max(worst, float(np.abs(c.joints(q[i].numpy(), ref.solve(q0, q0)) - trained[i]).max()))
    assert worst < 1e-4, worst
    assert np.abs(trained - q_nom.numpy()).max() > 1e-2  # the correction moved the targets off the law's


def test_intermediate_pose_is_a_speed_limited_step_on_the_line(cases):
    kin, cs = cases
    ref = NominalIk(NominalConfig(), DT, kin=kin)
    kin_t = TorchKinematics(dtype=torch.float64)
    q_ref, p, R = _batched(kin_t, cs)
    p_step, R_step = BatchedNominal(kin_t, NominalConfig(), DT).intermediate_target(q_ref, p, R)
    for i, (q0, goal) in enumerate(cs):
        ref.set_goal(goal)
        T = ref.intermediate_target(q0)
        assert np.allclose(T[:3, 3], p_step[i].numpy(), atol=1e-9)
        assert np.allclose(T[:3, :3], R_step[i].numpy(), atol=1e-9)
        assert np.linalg.norm(T[:3, 3] - kin.fk(q0)[:3, 3]) <= 0.25 * DT + 1e-9


@pytest.mark.parametrize("angle", [0.0, 1e-7, 1e-3, 0.5, 2.0, np.pi - 1e-4, np.pi])
def test_log3_matches_the_library(angle):
    from cobotguard.geometry import rotation_error

    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    R = rpy_to_matrix(matrix_to_rpy(_rot(axis, angle)))
    w = log3(torch.tensor(R)).numpy()
    w_ref = rotation_error(R, np.eye(3))
    if angle < np.pi - 1e-3:
        assert np.allclose(w, w_ref, atol=1e-7)
    else:  # at pi the sign of the axis is a convention: the rotation is what must agree
        assert np.isclose(np.linalg.norm(w), np.linalg.norm(w_ref), atol=1e-6)
        assert np.allclose(np.abs(w), np.abs(w_ref), atol=1e-4)


def _rot(axis, a):
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def test_the_compiled_iteration_is_one_graph_and_solves_as_eager(cases):
    """``BatchedNominal(compiled=True)``: one DLS iteration through torch.compile (``aot_eager`` here: it checks
    the capture, as one graph, without inductor's minutes of code generation on two cores) gives the eager
    solve's joints, as the law and as the refiner, over the random cases."""
    import torch._dynamo

    kin_t = TorchKinematics(dtype=torch.float64)
    q_ref, p, R = _batched(kin_t, cases[1])
    torch._dynamo.reset()
    eager = BatchedNominal(kin_t, NominalConfig(), DT)
    fused = BatchedNominal(kin_t, NominalConfig(), DT, compiled=True, backend="aot_eager")
    fused._step = torch.compile(fused._iteration, dynamic=False, backend="aot_eager", fullgraph=True)  # one graph
    for seed in (None, q_ref + 0.05):
        a, b = eager(q_ref, p, R, seed=seed), fused(q_ref, p, R, seed=seed)
        assert torch.allclose(a, b, atol=1e-9), (a - b).abs().max()
        assert (a - q_ref).abs().max() > 1e-2  # it moved
