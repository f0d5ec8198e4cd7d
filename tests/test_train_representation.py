"""The scene representations of Table III's ablations (``perception/representation.py``): the Mapping + AE map
writes what a frame sees occupied except the robot and tool, clears what it sees free and keeps what it cannot
see; the AE reconstructs its input; models of either kind train, drive the policy's rollouts and the batched
evaluator, and are refused by the services."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from cobotguard.learn.perception import PerceptionConfig, PerceptionNet, check_deployable, load_model, save_model
from cobotguard_train.perception.representation import SceneInput
from cobotguard_train.sim.config import TASKS
from cobotguard_train.sim.env import BatchedSim


def _sim(E: int = 3) -> tuple[BatchedSim, object]:
    sim = BatchedSim(TASKS["static"], E, labels=True)
    return sim, sim.reset_aligned(torch.Generator().manual_seed(3))


def test_map_writes_the_frame_less_the_robot_clears_free_cells_and_keeps_unseen_ones():
    sim, st = _sim()
    rep = SceneInput("map", sim)
    robot = rep.robot_cells(st)
    seen = st.voxels > 0
    assert (robot & seen).any()  # the camera sees the arm: the filter has work to do
    first = rep.integrate(st, rep.initial(3)) > 0.5
    assert torch.equal(first, seen & ~robot)  # written: the frame's cells, the robot's filtered out
    assert (first & st.occupancy).sum() > 0.8 * first.sum()  # mostly the real scene (the rest: 5 cm cells, noise)
    full = rep.integrate(st, torch.ones(3, *sim.dims)) > 0.5  # a map that believed every cell occupied
    cleared = ~full
    assert cleared.any() and not (cleared & seen & ~robot).any()  # what the frame shows is never cleared
    assert (cleared & ~st.occupancy).sum() > 0.9 * cleared.sum()  # what it clears is free space (the rest:
    # cells an obstacle fills in part, whose centre's line of sight passes it by)
    assert (full & st.occluded & ~st.occupancy).any()  # cells it cannot see keep what the map held
    # the map is integrated on a new frame only (or at an episode's start) and carried otherwise
    mem = torch.zeros(3, *sim.dims)
    _, second, after = rep.inputs(st.replace(clock=torch.tensor(1)), mem, fresh=torch.tensor([True, False, False]))
    assert torch.equal(second, torch.zeros_like(mem))
    assert after[0].sum() > 0 and after[1:].sum() == 0


def test_each_representation_reads_and_reconstructs_its_own_grid():
    sim, st = _sim()
    mem = torch.rand(3, *sim.dims)
    for kind, second_is_memory, target in (("collidable", True, st.occupancy), ("input", False, st.voxels > 0)):
        rep = SceneInput(kind, sim)
        grid, second, _ = rep.inputs(st, mem)
        assert torch.equal(grid, st.voxels) and torch.equal(second, mem if second_is_memory else torch.zeros_like(mem))
        assert torch.equal(rep.target(st, grid), target)
    with pytest.raises(ValueError, match="representation"):
        PerceptionConfig(representation="voxblox")


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["input", "map"])
def test_an_ablation_trains_drives_the_rollouts_and_the_evaluator_and_is_refused_by_the_services(tmp_path, kind):
    from cobotguard.eval_stack import StackError
    from cobotguard_train.eval_batched import BatchedEvalArgs, evaluate
    from cobotguard_train.perception.train import PerceptionTrainConfig, train
    from cobotguard_train.policy.task import PolicyTask

    cfg = PerceptionTrainConfig(out_dir=tmp_path / kind, num_envs=2, unroll=2, iterations=2, device="cpu",
                                clearance_weight=0.0, task="static", camera_stride=8.0,
                                model=PerceptionConfig(representation=kind))
    row = train(cfg, progress=False)
    assert row["loss"] > 0 and row["iteration"] == 2
    model, info = load_model(tmp_path / kind / "perception.pt")
    assert model.cfg.representation == kind and info["representation"] == kind
    with pytest.raises(ValueError, match="ablation"):
        check_deployable(model, "m.pt")
    from cobotguard.learn.policy import Actor, PolicyConfig

    task = dataclasses.replace(TASKS["static"], camera=dataclasses.replace(TASKS["static"].camera, stride=8.0))
    env = PolicyTask(task, 2, torch.device("cpu"), PolicyConfig(), model, torch.Generator().manual_seed(0))
    for _ in range(4):
        env.step(torch.zeros(2, 6))
    assert torch.isfinite(env.obs).all()
    if kind == "map":
        assert env.prev_occ.sum() > 0  # the map carries what the frames showed
    from cobotguard.learn.policy import save_policy

    save_policy(tmp_path / "p.pt", Actor(PolicyConfig()), {})
    r = evaluate(BatchedEvalArgs(controller="ours", mode="protective", episodes=2, batch=2, seed=0, device="cpu",
                                 task="static", perception=str(tmp_path / kind / "perception.pt"),
                                 policy=str(tmp_path / "p.pt"), critic_threshold=0.65, episode_s=0.2),
                 progress=False)
    assert r["episodes"] == 2
    from cobotguard.eval_stack import DeployedStack, StackConfig

    with pytest.raises(StackError, match="ablation"):
        DeployedStack(StackConfig(perception_model=tmp_path / kind / "perception.pt", policy_model=tmp_path / "p.pt"),
                      0.02)


def test_a_collidable_model_is_deployable(tmp_path):
    save_model(tmp_path / "m.pt", PerceptionNet())
    model, _ = load_model(tmp_path / "m.pt")
    check_deployable(model, tmp_path / "m.pt")
