"""``cobotguard eval``: run scenarios in the MuJoCo sim, headless and faster than real time, and score them.

    cobotguard eval --scenario crossing_0.2 static_center --controller nominal --trials 10 --seed 0 [--detail]

Prints one JSON object: ``trials``, ``success_rate``, ``collision_rate``, ``tool_collision_rate`` (and
per-scenario figures; per-trial detail with ``--detail``). The loop is the paper's evaluation loop
(Section IV-F): every controller runs at 50 Hz and the simulation waits for it each step.

Trials of a scenario differ by seed: ``scenario.randomized(seed)`` jitters obstacles and goals, and the
seed drives sensor noise. Success = TCP within the scenario's ``position_tol`` of the final target at the
end, with no body collision during the episode and, in protective mode, no tool-region violation.
Controllers are a registry (:data:`CONTROLLERS`): ``nominal`` (differential IK) now; later issues add
``ours``, ``apf`` and ``mppi``.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import tyro

from cobotguard.control.ik import IkConfig, IkCore, TickInputs
from cobotguard.interface.commands import Goal
from cobotguard.scenario import Scenario, ScenarioError, load_scenario
from cobotguard.sim.world import SimWorld

CONTROL_HZ = 50.0


class Controller(Protocol):
    name: str

    def reset(self, world: SimWorld, scenario: Scenario) -> None: ...

    def act(self, world: SimWorld, t_s: float, goal: Goal) -> np.ndarray | None:
        """Return the (6,) joint target for this tick, or None to hold."""


class NominalController:
    """The paper's nominal controller: differential IK toward the goal through the IK core (+ safety filter)."""

    name = "nominal"

    def __init__(self, cfg: IkConfig | None = None):
        self.core = IkCore(cfg or IkConfig())
        self._last_goal: Goal | None = None

    def reset(self, world: SimWorld, scenario: Scenario) -> None:
        self.core = IkCore(self.core.cfg, kin=self.core.kin)
        self._last_goal = None

    def act(self, world: SimWorld, t_s: float, goal: Goal) -> np.ndarray | None:
        if goal != self._last_goal:
            self.core.set_goal(goal)
            self._last_goal = goal
        return self.core.step(TickInputs(t_s, world.q, t_s)).q_cmd_rad


CONTROLLERS: dict[str, Callable[[], Controller]] = {"nominal": NominalController}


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


def run_trial(scenario: Scenario, controller: Controller, seed: int) -> TrialResult:
    sc = scenario.randomized(seed)
    world = SimWorld(sc, seed=seed)  # loading the scenario sets its mode and tool
    controller.reset(world, sc)
    dt = 1.0 / CONTROL_HZ
    n = int(round(sc.duration_s * CONTROL_HZ))
    t0 = time.perf_counter()
    min_sdf = np.inf
    for k in range(n):
        t = k * dt
        p, rpy = sc.goal_path.target_at(t)
        q_cmd = controller.act(world, t, Goal(tuple(map(float, p)), tuple(map(float, rpy))))  # type: ignore[arg-type]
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
    trials: int = 10
    seed: int = 0
    detail: bool = False

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}; known: {sorted(CONTROLLERS)}")
        if self.trials < 1:
            raise ValueError("trials must be >= 1")


def evaluate(args: EvalArgs) -> dict:
    controller = CONTROLLERS[args.controller]()
    scenarios = [load_scenario(s) for s in args.scenario]
    t0 = time.perf_counter()
    results: list[TrialResult] = []
    per_scenario = {}
    for sc in scenarios:
        rs = [run_trial(sc, controller, args.seed + i) for i in range(args.trials)]
        per_scenario[sc.name] = summarize(rs)
        results += rs
    wall = time.perf_counter() - t0
    sim_s = sum(sc.duration_s for sc in scenarios) * args.trials
    out = {"controller": args.controller, "seed": args.seed, **summarize(results),
           "scenarios": per_scenario, "wall_s": round(wall, 2), "real_time_factor": round(sim_s / wall, 2)}
    if args.detail:
        out["detail"] = [r.__dict__ for r in results]
    return out


def main(argv: list[str] | None = None) -> int:
    try:
        args = tyro.cli(EvalArgs, args=argv)
    except ValueError as exc:
        print(f"cobotguard eval: {exc}", file=sys.stderr)
        return 2
    try:
        report = evaluate(args)
    except ScenarioError as exc:
        print(f"cobotguard eval: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=2))
    return 0
