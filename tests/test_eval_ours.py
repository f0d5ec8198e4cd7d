"""``cobotguard eval --controller ours``: the deployed stack (the sim's camera, the perception and policy cores) runs
in-process, and its outputs drive the ik's very pipeline, on random models (``camera_stride`` 8: cheap)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("warp")
from cobotguard import eval as ev  # noqa: E402
from cobotguard.control.observation import CommandState, ObservationBuilder  # noqa: E402
from cobotguard.control.pipeline import make_pipeline  # noqa: E402
from cobotguard.eval_stack import DeployedStack, StackConfig  # noqa: E402
from cobotguard.interface.commands import Goal  # noqa: E402
from cobotguard.learn.perception import PerceptionNet, save_model  # noqa: E402
from cobotguard.learn.policy import Actor, PolicyConfig, save_policy  # noqa: E402
from cobotguard.scenario import load_scenario  # noqa: E402
from cobotguard.sim.world import SimWorld  # noqa: E402

DT = 1.0 / ev.CONTROL_HZ
SHORT = Path(__file__).parent / "data" / "free_space_short.yaml"


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> tuple[Path, Path]:
    """A randomly initialised perception model (camera_stride 8) and a policy on its latent, saved as files."""
    d = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    net = PerceptionNet()
    save_model(d / "perception.pt", net, {"camera_stride": 8.0, "iterations": 0})
    save_policy(d / "policy.pt", Actor(PolicyConfig(latent_dim=net.cfg.latent_dim, hidden=(32, 16))),
                {"iterations": 0})
    return d / "perception.pt", d / "policy.pt"


@pytest.fixture(scope="module")
def stack(models) -> DeployedStack:
    return DeployedStack(StackConfig(*models), DT)


def _argv(models, *extra: str) -> list[str]:
    return ["--scenario", "free_space", "--controller", "ours", "--trials", "1", "--perception-model",
            str(models[0]), "--policy-model", str(models[1]), *extra]


def test_eval_ours_runs_the_deployed_stack_and_reports_it(models, capsys):
    assert ev.main(_argv(models, "--detail")) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["controller"] == "ours" and report["perception"] == ["critic", "latent"]
    m = report["models"]
    assert m["perception_model"]["path"] == str(models[0]) and m["policy_model"]["path"] == str(models[1])
    assert m["camera"]["deploy_stride"] == 8 and m["camera"]["depth_hz"] == 15.0 and m["recurrence"] == "tick"
    trial = report["detail"][0]
    n = int(round(load_scenario("free_space").duration_s * ev.CONTROL_HZ))
    assert sum(trial["active_ticks"].values()) == n and set(trial["active_ticks"]) <= {"ik", "policy", "hold"}
    assert trial["critic_unknown_ticks"] == 0  # a frame at tick 0, then one every 3-4 ticks
    share = report["scenarios"]["free_space"]["active_share"]
    assert abs(sum(share.values()) - 1.0) < 1e-3 and share.get("hold", 0.0) < 0.05  # the stack drives the arm


@pytest.mark.parametrize("which", [0, 1])
def test_a_missing_model_file_is_exit_2_naming_it(models, tmp_path, capsys, which):
    paths = list(models)
    paths[which] = tmp_path / f"missing-{which}.pt"
    argv = ["--scenario", "free_space", "--controller", "ours", "--perception-model", str(paths[0]),
            "--policy-model", str(paths[1])]
    for extra in ((), ("--realtime",)):  # before anything loads or launches, on both backends
        assert ev.main([*argv, *extra]) == 2
        err = capsys.readouterr().err
        assert f"missing-{which}.pt" in err and ("--perception-model" if which == 0 else "--policy-model") in err


def _replay(models, stack, delay: int, ticks: int, check=None) -> list[str]:
    """Run ``EvalRunner("ours", stack_delay_ticks=delay)`` on static_center for ``ticks`` ticks beside a reference:
    its own stack, the ik's builder and pipeline fed the stack's outputs of ``delay`` ticks before (restamped
    now); asserts every command equal; ``check(k, s)`` per tick on the reference stack's output. The controllers."""
    sc = load_scenario("static_center")
    world = SimWorld(sc, seed=0)
    runner = ev.EvalRunner("ours", stack=stack, stack_delay_ticks=delay)
    runner.reset(0)
    reference_stack = DeployedStack(StackConfig(*models), DT)
    reference_stack.reset(0)
    reference = make_pipeline("ours")
    build = ObservationBuilder(reference.controller.needs)
    goal = Goal(*map(lambda v: tuple(map(float, v)), sc.goal_path.target_at(0.0)))
    history, seen = [], []
    for k in range(ticks):
        t = k * DT
        command = CommandState(goal, world.mode, world.tool)
        out = runner.tick(world, t, command)
        history.append(reference_stack.step(world, t, command))
        if check is not None:
            check(k, history[-1])
        s = history[max(0, k - delay)]
        now = {name: ev.Stamped(getattr(s, name).value, t) for name in ("latent", "critic", "policy_target")}
        obs = build.build(t, command, ev.Stamped((world.q, world.qd), t), now["policy_target"], now["critic"],
                          sources={"critic": lambda now=now: now["critic"], "latent": lambda now=now: now["latent"]})
        ref = reference.step(obs)
        assert np.array_equal(out.q_cmd_rad, ref.q_cmd_rad) and out.controller == ref.controller, k
        seen.append(out.controller)
        world.apply_command(out.q_cmd_rad)
        world.step(DT)
    return seen


def test_an_eval_step_of_ours_issues_exactly_the_pipelines_commands(models, stack):
    """The runner's tick is the ik's tick on the stack's outputs: the same builder call as ``IkService.tick``
    (policy target and critic, the critic as a source too) and the same pipeline give the same commands."""
    frames = []

    def check(k, s):
        assert s.critic.stamp_s == k * DT and s.policy_target is not None and s.policy_target.stamp_s == k * DT
        if s.new_frame:
            frames.append(k)

    seen = _replay(models, stack, 0, 30, check)
    assert set(seen) <= {"ik", "policy"}  # never held: a fresh critic and policy target every tick
    assert frames == [0, 4, 7, 10, 14, 17, 20, 24, 27]  # the sim's 15 Hz camera schedule on sim time


def test_stack_delay_hands_the_ik_the_stack_outputs_of_n_ticks_ago(models, stack):
    """--stack-delay-ticks N: each tick the ik's inputs are the stack's outputs of N ticks before (the first
    one until there are N), restamped on arrival; the same pipeline on those gives the same commands."""
    _replay(models, stack, 3, 20)
    with pytest.raises(ValueError, match="stack_delay_ticks"):
        ev.EvalRunner("ours", stack=stack, stack_delay_ticks=-1)
    with pytest.raises(ValueError, match="headless"):
        ev.EvalArgs(controller="ours", realtime=True, stack_delay_ticks=2)


def test_ours_needs_the_stack():
    with pytest.raises(ValueError, match="moves only on the policy"):
        ev.EvalRunner("ours")


@pytest.mark.slow
@pytest.mark.serial
def test_realtime_eval_of_ours_on_live_services(models):
    """--realtime launches perception and policy on the model files beside router, sim and ik --controller ours."""
    argv = _argv(models, "--critic-threshold", "0.7")
    argv[argv.index("free_space")] = str(SHORT)  # 2 s of free space: the launch is what is tested
    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "eval", "--realtime", *argv], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout)
    assert report["backend"] == "live" and report["trials"] == 1 and report["critic_threshold"] == 0.7
    assert report["models"]["policy_model"]["path"] == str(models[1])
