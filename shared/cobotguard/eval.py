"""``cobotguard eval``: run scenarios in the MuJoCo sim, headless and faster than real time, and score them.

    cobotguard eval --scenario crossing_0.2 static_center --controller nominal --trials 10 --seed 0 [--detail]
    cobotguard eval --scenario crossing_0.2 --realtime      # on the live services over Zenoh (eval_live.py)
    cobotguard eval --backend batched --mode protective --episodes 2000   # Table III on the training sim

Prints one JSON object: ``trials``, ``success_rate``, ``collision_rate``, ``tool_collision_rate`` (and
per-scenario figures; per-trial detail with ``--detail``). The loop is the paper's evaluation loop
(Section IV-F): every controller runs at 50 Hz and the simulation waits for it each step.

Trials of a scenario differ by seed: ``scenario.randomized(seed)`` jitters obstacles and goals, and the
seed drives sensor noise. Success = TCP within the scenario's ``position_tol`` of the final target at the
end, with no body collision during the episode and, in protective mode, no tool-region violation.
Controllers come from the one registry (:mod:`cobotguard.control.registry`) and run through the very
pipeline and observation builder of the ik service (:class:`EvalRunner`); each report names the
perception inputs the controller declared (``perception``).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import tyro

from cobotguard.control import registry
from cobotguard.control.observation import CommandState, ObservationBuilder, Stamped
from cobotguard.control.pipeline import ControlPipeline, PipelineConfig, make_pipeline
from cobotguard.interface.commands import Goal
from cobotguard.scenario import Scenario, ScenarioError, load_scenario
from cobotguard.sim.world import SimWorld

CONTROL_HZ = 50.0


class EvalRunner:
    """Runs a registry controller through the very pipeline and observation builder the ik service uses.

    The sim plays the bus's part: its joints are the joint state (received "now"), the scenario gives the
    command, and perception inputs come from sources the builder calls only for declared inputs (ground
    truth from the sim's own obstacles, for a controller that declares ``ground_truth``)."""

    def __init__(self, controller: str, cfg: PipelineConfig | None = None):
        self.controller_name = controller
        self.pipeline: ControlPipeline = make_pipeline(controller, cfg or PipelineConfig(rate_hz=CONTROL_HZ))
        self.observe = ObservationBuilder(self.pipeline.controller.needs)

    @property
    def perception(self) -> list[str]:
        return sorted(self.observe.needs)

    def reset(self) -> None:
        self.pipeline.reset()

    def act(self, world: SimWorld, t_s: float, command: CommandState) -> np.ndarray | None:
        """One tick at sim time ``t_s``: the (6,) safe joint command, or None (no command yet)."""
        joints = Stamped((world.q, world.qd), t_s)
        sources = {"ground_truth": lambda: Stamped(world.current_obstacles(), t_s)}
        obs = self.observe.build(t_s, command, joints, sources=sources)
        return self.pipeline.step(obs).q_cmd_rad


@dataclass(frozen=True)
class TrialResult:
    scenario: str
    seed: int
    success: bool
    final_error_m: float
    body_collision: bool
    tool_collision: bool
    body_collision_steps: int
    tool_collision_steps: int
    min_tool_sdf_m: float
    wall_s: float


def run_trial(scenario: Scenario, runner: EvalRunner, seed: int) -> TrialResult:
    sc = scenario.randomized(seed)
    world = SimWorld(sc, seed=seed)  # loading the scenario sets its mode and tool
    runner.reset()
    dt = 1.0 / CONTROL_HZ
    n = int(round(sc.duration_s * CONTROL_HZ))
    t0 = time.perf_counter()
    min_sdf = np.inf
    for k in range(n):
        t = k * dt
        p, rpy = sc.goal_path.target_at(t)
        goal = Goal(tuple(map(float, p)), tuple(map(float, rpy)))  # type: ignore[arg-type]
        q_cmd = runner.act(world, t, CommandState(goal, world.mode, world.tool))
        if q_cmd is not None:
            world.apply_command(q_cmd)
        world.step(dt)
        min_sdf = min(min_sdf, world.contacts().tool_sdf_m)
    r = world.episode_result()  # the sim's success rule (tool violations count only in protective mode)
    c = world.counts
    return TrialResult(sc.name, seed, r["success"], r["final_error_m"], c.body, c.tool, c.body_steps, c.tool_steps,
                       float(min_sdf), time.perf_counter() - t0)


def summarize(results: list[TrialResult]) -> dict:
    n = len(results)
    if n == 0:
        return {"trials": 0}
    return {
        "trials": n,
        "success_rate": sum(r.success for r in results) / n,
        "collision_rate": sum(r.body_collision for r in results) / n,
        "tool_collision_rate": sum(r.tool_collision for r in results) / n,
        "mean_final_error_mm": round(1000 * float(np.mean([r.final_error_m for r in results])), 4),
    }


@dataclass(frozen=True)
class EvalArgs:
    """Evaluate a controller on scenarios in the MuJoCo sim."""

    scenario: tuple[str, ...] = field(default=("static_center",))
    """scenario files or packaged names"""
    controller: str = "nominal"
    """a name from the controller registry (cobotguard.control.registry)"""
    trials: int = 10
    seed: int = 0
    detail: bool = False
    realtime: bool = False
    """run on the live services over Zenoh (router, sim, ik launched for the run), in real time: late
    answers count as late. Default: headless, faster than real time, the sim waiting for each tick."""
    goal_rate_hz: float = 10.0
    """--realtime only: rate at which the goal path is streamed on cmd/goal (as `cobotguard play` does)"""

    def __post_init__(self) -> None:
        if registry.spec(self.controller).requires_policy:  # unknown -> ValueError naming the known ones
            raise ValueError(f"controller {self.controller!r} moves only on the policy service's targets and eval "
                             "runs neither perception nor the policy yet: every trial would hold")
        if self.trials < 1:
            raise ValueError("trials must be >= 1")
        if self.goal_rate_hz <= 0:
            raise ValueError("goal_rate_hz must be > 0")


def _pop_backend(argv: list[str]) -> str:
    """Remove ``--backend X`` / ``--backend=X`` from argv; the backend (default ``mujoco``)."""
    for i, a in enumerate(argv):
        if a == "--backend" and i + 1 < len(argv):
            value = argv[i + 1]
            del argv[i:i + 2]
            return value
        if a.startswith("--backend="):
            del argv[i]
            return a.split("=", 1)[1]
    return "mujoco"


def run_live_trial(scenario: Scenario, live, seed: int, goal_rate_hz: float) -> TrialResult:
    sc = scenario.randomized(seed)
    r = live.run_trial(sc, goal_rate_hz)
    return TrialResult(sc.name, seed, r["success"], r["final_error_m"], r["body_collision"], r["tool_violation"],
                       r["counts_body_steps"], r["counts_tool_steps"], float("nan"), r["wall_s"])


def evaluate(args: EvalArgs) -> dict:
    scenarios = [load_scenario(s) for s in args.scenario]
    t0 = time.perf_counter()
    results: list[TrialResult] = []
    per_scenario = {}
    if args.realtime:
        from cobotguard.eval_live import LiveSystem

        with LiveSystem(args.controller) as live:
            for sc in scenarios:
                rs = [run_live_trial(sc, live, args.seed + i, args.goal_rate_hz) for i in range(args.trials)]
                per_scenario[sc.name] = summarize(rs)
                results += rs
    else:
        runner = EvalRunner(args.controller)
        for sc in scenarios:
            rs = [run_trial(sc, runner, args.seed + i) for i in range(args.trials)]
            per_scenario[sc.name] = summarize(rs)
            results += rs
    wall = time.perf_counter() - t0
    sim_s = sum(sc.duration_s for sc in scenarios) * args.trials
    out = {"controller": args.controller, "perception": sorted(registry.spec(args.controller).needs),
           "backend": "live" if args.realtime else "headless", "seed": args.seed, **summarize(results),
           "scenarios": per_scenario, "wall_s": round(wall, 2), "real_time_factor": round(sim_s / wall, 2)}
    if args.detail:
        out["detail"] = [r.__dict__ for r in results]
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    backend = _pop_backend(argv)
    if backend == "batched":  # the Table III protocol on the batched training simulator (torch)
        from cobotguard_train.eval_batched import main as batched_main

        return batched_main(argv)
    if backend != "mujoco":
        print(f"cobotguard eval: unknown backend {backend!r}; expected mujoco or batched", file=sys.stderr)
        return 2
    try:
        args = tyro.cli(EvalArgs, args=argv)
    except ValueError as exc:
        print(f"cobotguard eval: {exc}", file=sys.stderr)
        return 2
    try:
        report = evaluate(args)
    except (ScenarioError, RuntimeError) as exc:
        print(f"cobotguard eval: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=2))
    return 0
