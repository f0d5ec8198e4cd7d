"""A privileged teacher on MuJoCo (``cobotguard_train.policy.teacher_mujoco``, the diagnostic of
``bench/teacher_mujoco.py``): a nominal-prior teacher whose residual is zero drives the MuJoCo arm exactly as the
nominal controller does (the composition and the plumbing); its features are training's for the sim's obstacles;
only a privileged teacher file is taken."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from cobotguard.control.observation import ObservationBuilder  # noqa: E402
from cobotguard.eval import EvalRunner, run_trial  # noqa: E402
from cobotguard.learn.policy import Actor, PolicyConfig, save_policy  # noqa: E402
from cobotguard.scenario import load_scenario  # noqa: E402
from cobotguard_train.policy.teacher_mujoco import TeacherController  # noqa: E402
from cobotguard_train.sim.clearance import privileged_feature_dim  # noqa: E402


def _teacher(path, prior: bool = True, privileged: bool = True, gain: float = 0.0):
    actor = Actor(PolicyConfig(latent_dim=privileged_feature_dim()))
    with torch.no_grad():
        actor.net[-1].weight.mul_(gain)
        actor.net[-1].bias.zero_()
    save_policy(path, actor, {"privileged": privileged, "nominal_prior": prior})
    return path


def _runner(controller) -> EvalRunner:
    runner = EvalRunner("nominal")
    if controller is not None:
        runner.pipeline.controller = controller(runner.pipeline.nominal)
        runner.observe = ObservationBuilder(runner.pipeline.controller.needs)
    return runner


def test_a_zero_residual_prior_teacher_drives_as_the_nominal_controller(tmp_path):
    """Free space (no contact to push the arm off its command, where the composition's step limit would bite):
    the same trial, to the micrometre."""
    path = _teacher(tmp_path / "t.pt")
    sc = load_scenario("free_space")
    a = run_trial(sc, _runner(None), 3)
    b = run_trial(sc, _runner(lambda n: TeacherController(path, n)), 3)
    assert a.success and b.success and abs(a.final_error_m - b.final_error_m) < 1e-6
    assert b.active_ticks.get("policy", 0) > 250 and a.active_ticks.get("ik", 0) > 250


def test_the_features_are_trainings_and_only_a_teacher_is_taken(tmp_path):
    from cobotguard.sim.world import SimWorld
    from cobotguard_train.sim.camera_check import scene_from_obstacles
    from cobotguard_train.sim.clearance import privileged_features, split_clearance

    runner = _runner(lambda n: TeacherController(_teacher(tmp_path / "t.pt", gain=300.0), n))
    teacher = runner.pipeline.controller
    sc = load_scenario("static_center").randomized(0)
    world = SimWorld(sc, seed=0)
    from cobotguard.control.observation import CommandState
    from cobotguard.interface.commands import Goal

    p, rpy = sc.goal_path.target_at(0.0)
    command = CommandState(Goal(tuple(map(float, p)), tuple(map(float, rpy))), world.mode, world.tool)
    runner.tick(world, 0.0, command)
    st = teacher._state(world.q, runner.observe.build(0.0, command, None, None, None,
                                                      sources={"ground_truth": lambda: None}),
                        world.current_obstacles())
    feats, clearance = privileged_features(teacher.sim, st, None)
    assert torch.allclose(clearance, teacher._prev_clearance)  # what act computed, from the same obstacles
    links, corners = split_clearance(clearance)
    assert float(corners.min()) < 0.5 and feats.shape[1] == privileged_feature_dim()
    assert st.scene.box_centre.shape[1] == 1  # the scenario's box, where the sim has it
    np.testing.assert_allclose(st.scene.box_centre[0, 0].numpy(), world.current_obstacles()[0].position, atol=1e-6)
    assert scene_from_obstacles([tuple(world.current_obstacles())]).box_half[0, 0, 2] == pytest.approx(0.15)
    with pytest.raises(ValueError, match="not a privileged teacher"):
        TeacherController(_teacher(tmp_path / "s.pt", privileged=False), runner.pipeline.nominal)


def test_the_features_can_be_fed_at_a_cameras_rate_and_late(tmp_path):
    """The probe of the camera's rate: at 50 / 15 ticks the fed features change every 3 or 4 ticks (10 refreshes in
    the first 31 ticks), each the exact ones of its refresh tick, and a delay feeds those of K ticks before."""
    path = _teacher(tmp_path / "t.pt")
    nominal = EvalRunner("nominal").pipeline.nominal
    held = TeacherController(path, nominal, feature_period_ticks=50 / 15)
    fed = [float(held._seen(torch.full((1, 3), float(t)))[0, 0]) for t in range(31)]
    refresh = [t for t in range(31) if fed[t] == t]
    assert refresh[0] == 0 and len(refresh) == 10 and {b - a for a, b in zip(refresh, refresh[1:])} == {3, 4}
    assert all(fed[t] == max(r for r in refresh if r <= t) for t in range(31))
    late = TeacherController(path, nominal, feature_delay_ticks=2)
    assert [float(late._seen(torch.full((1, 3), float(t)))[0, 0]) for t in range(5)] == [0, 0, 0, 1, 2]
    with pytest.raises(ValueError, match="period_ticks must be"):
        TeacherController(path, nominal, feature_period_ticks=-1)
    # a teacher trained on such features is fed them by default (its file's train info)
    actor = Actor(PolicyConfig(latent_dim=privileged_feature_dim()))
    save_policy(tmp_path / "cam.pt", actor, {"privileged": True, "nominal_prior": True,
                                             "teacher_feature_period_ticks": 3, "teacher_feature_delay_ticks": 2})
    own = TeacherController(tmp_path / "cam.pt", nominal)
    assert (own.feature_period_ticks, own.feature_delay_ticks) == (3, 2)
    assert TeacherController(tmp_path / "cam.pt", nominal, 0.0, 0, 0).feature_period_ticks == 0
    assert (held.feature_period_ticks, TeacherController(path, nominal).feature_delay_ticks) == (50 / 15, 0)
