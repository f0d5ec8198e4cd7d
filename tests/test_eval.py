"""``cobotguard eval``: it runs the ik service's own pipeline, headless and on the live services."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cobotguard import eval as ev
from cobotguard.control.observation import CommandState, ObservationBuilder, Stamped
from cobotguard.control.pipeline import make_pipeline
from cobotguard.interface.commands import Goal
from cobotguard.scenario import load_scenario
from cobotguard.sim.world import SimWorld


def test_eval_runner_issues_exactly_the_pipelines_commands():
    """The eval runner is the ik service's pipeline fed by the same builder: same inputs, same commands."""
    sc = load_scenario("free_space")
    world = SimWorld(sc, seed=0)
    runner = ev.EvalRunner("nominal")
    reference = make_pipeline("nominal")
    goal = Goal(*map(lambda v: tuple(map(float, v)), sc.goal_path.target_at(0.0)))
    for k in range(30):
        t = k * 0.02
        command = CommandState(goal, world.mode, world.tool)
        q_eval = runner.act(world, t, command)
        obs = ObservationBuilder().build(t, command, Stamped((world.q, world.qd), t))
        q_ref = reference.step(obs).q_cmd_rad
        assert np.array_equal(q_eval, q_ref)
        world.apply_command(q_eval)
        world.step(0.02)


def test_report_names_the_perception_used():
    report = ev.evaluate(ev.EvalArgs(scenario=("free_space",), trials=1))
    assert report["perception"] == [] and report["backend"] == "headless"
    assert report["success_rate"] == 1.0 and report["mean_final_error_mm"] < 0.01


def test_an_unknown_controller_is_refused():
    """Names come from the registry (``ours`` runs with the deployed stack: tests/test_eval_ours.py)."""
    with pytest.raises(ValueError, match="unknown controller"):
        ev.EvalArgs(controller="nope")


@pytest.mark.slow
@pytest.mark.serial
def test_realtime_eval_on_live_services():
    """--realtime launches router + sim + ik, plays the scenario over Zenoh and scores it with the same rule."""
    short = Path(__file__).parent / "data" / "free_space_short.yaml"  # 2.5 s: the launch is what is tested
    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "eval", "--realtime", "--scenario", str(short),
                        "--trials", "1", "--detail"], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout)
    assert report["backend"] == "live" and report["trials"] == 1
    trial = report["detail"][0]
    assert trial["success"] and not trial["body_collision"], trial
    assert trial["final_error_m"] < 1e-3


def test_batched_table3_evaluator_smoke():
    """The batched backend (training sim, Table III protocol) through the one CLI: JSON with rates and CIs."""
    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "eval", "--backend", "batched", "--controller",
                        "nominal", "--mode", "engage", "--episodes", "3", "--batch", "3", "--device", "cpu",
                        "--episode-s", "0.1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout)
    assert report["backend"] == "batched" and report["episodes"] == 3 and report["mode"] == "engage"
    for k in ("success_rate", "collision_rate", "tool_collision_rate"):
        lo, hi = report[k]["ci95"]
        assert 0.0 <= lo <= report[k]["value"] <= hi <= 1.0
    assert report["tool_collision_rate"]["count"] == 0  # Engage: the tool may touch
    bad = subprocess.run([sys.executable, "-m", "cobotguard.cli", "eval", "--backend", "batched", "--controller",
                          "nope"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unknown controller" in bad.stderr


def test_batched_rows_split_by_scene_and_the_observer_sees_every_tick():
    """Table III rows split into scenes with only standing obstacles and scenes with a moving one: the parts add
    up to the row, ``static`` without crossing obstacles has no moving scene, and the per-tick hook that the
    collision anatomy uses sees every tick of every batch without changing the rows."""
    import dataclasses

    import torch
    from cobotguard_train.eval_batched import BatchedEvalArgs, evaluate, has_moving_obstacle
    from cobotguard_train.sim.config import TASKS
    from cobotguard_train.sim.env import BatchedSim

    args = BatchedEvalArgs(controller="nominal", task="default", episodes=24, batch=12, device="cpu", episode_s=0.2)
    ticks = []
    rows = evaluate(args, progress=False, observer=lambda sim, before, after: ticks.append(int(after.t.max())))
    assert ticks == list(range(1, 11)) * 2
    plain = evaluate(args, progress=False)
    assert {k: v for k, v in rows.items() if k != "wall_s"} == {k: v for k, v in plain.items() if k != "wall_s"}
    parts = rows["by_scene"]
    assert parts["standing_only"]["episodes"] + parts["with_moving_obstacle"]["episodes"] == 24
    assert parts["with_moving_obstacle"]["episodes"] > 0  # default: 30 % of obstacles bounce
    for key in ("success", "collision", "tool_collision"):
        assert sum((p[f"{key}_rate"] or {"count": 0})["count"] for p in parts.values()) == rows[f"{key}_rate"]["count"]

    def scenes(task):
        sim = BatchedSim(task, 16, "cpu", render=False, labels=False)
        return sim.reset_aligned(torch.Generator().manual_seed(0)).scene

    assert not has_moving_obstacle(scenes(dataclasses.replace(TASKS["static"], crossing_prob=0.0))).any()
    assert has_moving_obstacle(scenes(TASKS["dynamic"])).all()
