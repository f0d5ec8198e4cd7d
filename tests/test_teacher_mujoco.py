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
