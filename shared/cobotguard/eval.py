"""``cobotguard eval``: run scenarios in the MuJoCo sim, headless and faster than real time, and score them.

    cobotguard eval --scenario crossing_0.2 static_center --controller nominal --trials 10 --seed 0 [--detail]
    cobotguard eval --scenario crossing_0.2 --controller apf --perception hull   # convex hulls of the depth frames
    cobotguard eval --scenario crossing_0.2 --controller ours --perception-model P.pt --policy-model Q.pt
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
perception inputs the controller declared (``perception``) and counts the ticks of each active controller
(``active_share``: ``ik``, ``policy``, ``hold``).

A controller that requires the policy (``ours``) runs with the deployed stack in-process
(:mod:`cobotguard.eval_stack`: the sim's camera at its rate, the perception and policy services' cores on the
``--perception-model`` and ``--policy-model`` files), whose latent, critic and policy target enter the builder
as the ik's inputs; the report then names both model files. A baseline on the ``hull`` perception
(``--perception hull``) reads tracked convex hulls of the same camera's frames (:mod:`cobotguard.eval_camera`),
never ground truth; the report then gives the hull pipeline's parameters (``hull``).
"""

from __future__ import annotations

import json
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import tyro

from cobotguard.control import registry
from cobotguard.control.arbiter import ArbiterConfig
from cobotguard.control.observation import CommandState, ObservationBuilder, Stamped
from cobotguard.control.pipeline import ControlPipeline, PipelineConfig, TickOutput, make_pipeline
from cobotguard.interface.commands import Goal
from cobotguard.scenario import Scenario, ScenarioError, load_scenario
from cobotguard.sim.world import SimWorld

CONTROL_HZ = 50.0


class EvalRunner:
    """Runs a registry controller through the very pipeline and observation builder the ik service uses.

    The sim plays the bus's part: its joints are the joint state (received "now"), the scenario gives the
    command, and perception inputs come from sources the builder calls only for declared inputs (ground
    truth from the sim's own obstacles, for a controller that declares ``ground_truth``). ``stack``: the
    deployed perception + policy (:class:`cobotguard.eval_stack.DeployedStack`), required by a controller
    that requires the policy; its latent, critic and policy target are the ik's inputs of those names.
    ``perception``: a perception variant of the controller (``registry.perceptions``); one that reads ``hull``
    gets the hull pipeline on the sim's camera (``hull``: a :class:`cobotguard.eval_camera.HullSource`, else the
    default one)."""

    def __init__(self, controller: str, cfg: PipelineConfig | None = None, stack=None, perception: str | None = None,
                 hull=None, stack_delay_ticks: int = 0, sdf_model: Path = Path("models/sdf.pt")):
        if stack_delay_ticks < 0:
            raise ValueError(f"stack_delay_ticks must be >= 0, got {stack_delay_ticks}")
        self.stack_delay_ticks = stack_delay_ticks
        self._delayed: deque = deque(maxlen=stack_delay_ticks + 1)
        self.controller_name = controller
        self.pipeline: ControlPipeline = make_pipeline(controller, cfg or PipelineConfig(rate_hz=CONTROL_HZ),
                                                       perception=perception)
        self.observe = ObservationBuilder(self.pipeline.controller.needs)
        if registry.spec(controller).requires_policy and stack is None:
            raise ValueError(f"controller {controller!r} moves only on the policy's targets: it needs the deployed "
                             "stack (perception and policy models)")
        self.stack = stack
        self.hull = None  # the tracked-perception source of a baseline: hulls or learned fields
        self.hull_key = next((k for k in ("hull", "sdf") if k in self.observe.needs), None)
        if self.hull_key == "hull":
            from cobotguard.eval_camera import HullSource

            self.hull = hull or HullSource()
        elif self.hull_key == "sdf":
            from cobotguard.eval_camera import SdfSource

            self.hull = hull or SdfSource(sdf_model)

    def use(self, controller) -> EvalRunner:
        """Drive with ``controller`` instead of the registry's default build of the same entry (another config of
        it, for the gain sweeps in ``bench/``): it must be that entry's controller (name and inputs)."""
        old = self.pipeline.controller
        if (controller.name, controller.needs, registry.requires_policy(controller)) != (
                old.name, old.needs, registry.requires_policy(old)):
            raise ValueError(f"controller {controller.name!r} is not the registry's {old.name!r}")
        self.pipeline.controller = controller
        return self

    @property
    def perception(self) -> list[str]:
        return sorted(self.observe.needs)

    def reset(self, seed: int = 0) -> None:
        self.pipeline.reset()
        if self.stack is not None:
            self.stack.reset(seed)
        self._delayed.clear()
        if self.hull is not None:
            self.hull.reset(seed)

    def tick(self, world: SimWorld, t_s: float, command: CommandState) -> TickOutput:
        """One tick at sim time ``t_s``: the pipeline's output (command, active controller, events)."""
        joints = Stamped((world.q, world.qd), t_s)
        sources = {"ground_truth": lambda: Stamped(world.current_obstacles(), t_s)}
        if self.hull is not None:
            sources[self.hull_key] = lambda: self.hull.step(world, t_s, command)
        policy_target = critic = None
        if self.stack is not None:  # perception and the policy for this tick, then the ik's tick on their outputs
            s = self._delay(self.stack.step(world, t_s, command), t_s)
            policy_target, critic = s.policy_target, s.critic
            sources.update(latent=lambda: s.latent, critic=lambda: s.critic)
        obs = self.observe.build(t_s, command, joints, policy_target, critic, sources=sources)
        out = self.pipeline.step(obs)
        if self.stack is not None and out.q_cmd_rad is not None:
            self.stack.sent(out.q_cmd_rad, world.q, t_s)
        return out

    def _delay(self, s, t_s: float):
        """The stack's output of ``stack_delay_ticks`` ticks ago (the oldest held until there are that many),
        arriving now: restamped at ``t_s``, as the ik stamps a sample on arrival. 0: ``s`` itself."""
        if not self.stack_delay_ticks:
            return s
        self._delayed.append(s)
        old = self._delayed[0]

        def now(x: Stamped | None) -> Stamped | None:
            return None if x is None else Stamped(x.value, t_s)

        return replace(old, latent=now(old.latent), critic=now(old.critic), policy_target=now(old.policy_target))

    def act(self, world: SimWorld, t_s: float, command: CommandState) -> np.ndarray | None:
        """One tick at sim time ``t_s``: the (6,) safe joint command, or None (no command yet)."""
        return self.tick(world, t_s, command).q_cmd_rad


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
    active_ticks: dict = field(default_factory=dict)
    """Ticks per active controller the pipeline reported (``ik``, ``policy``, ``hold``); empty on the bus."""
    critic_unknown_ticks: int = 0


def run_trial(scenario: Scenario, runner: EvalRunner, seed: int) -> TrialResult:
    sc = scenario.randomized(seed)
    world = SimWorld(sc, seed=seed)  # loading the scenario sets its mode and tool
    runner.reset(seed)
    dt = 1.0 / CONTROL_HZ
    n = int(round(sc.duration_s * CONTROL_HZ))
    t0 = time.perf_counter()
    min_sdf = np.inf
    active: Counter[str] = Counter()
    for k in range(n):
        t = k * dt
        p, rpy = sc.goal_path.target_at(t)
        goal = Goal(tuple(map(float, p)), tuple(map(float, rpy)))  # type: ignore[arg-type]
        out = runner.tick(world, t, CommandState(goal, world.mode, world.tool))
        active[out.controller] += 1
        if out.q_cmd_rad is not None:
            world.apply_command(out.q_cmd_rad)
        world.step(dt)
        min_sdf = min(min_sdf, world.contacts().tool_sdf_m)
    r = world.episode_result()  # the sim's success rule (tool violations count only in protective mode)
    c = world.counts
    unknown = 0 if runner.stack is None else runner.stack.unknown_ticks
    return TrialResult(sc.name, seed, r["success"], r["final_error_m"], c.body, c.tool, c.body_steps, c.tool_steps,
                       float(min_sdf), time.perf_counter() - t0, dict(sorted(active.items())), unknown)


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
        **active_share(results),
    }


def active_share(results: list[TrialResult]) -> dict:
    """``active_share``: the share of all ticks of ``results`` on which each active controller drove (``policy``:
    the policy target passed through, ``ik``: refined by the IK, or the nominal law; ``hold``); ``{}`` without
    tick counts (the live backend)."""
    total: Counter[str] = Counter()
    for r in results:
        total.update(r.active_ticks)
    n = sum(total.values())
    return {"active_share": {k: round(v / n, 4) for k, v in sorted(total.items())}} if n else {}


@dataclass(frozen=True)
class EvalArgs:
    """Evaluate a controller on scenarios in the MuJoCo sim."""

    scenario: tuple[str, ...] = field(default=("static_center",))
    """scenario files or packaged names"""
    controller: str = "nominal"
    """a name from the controller registry (cobotguard.control.registry)"""
    perception: str | None = None
    """the controller's perception variant (apf, mppi: ground_truth, the default, or hull: tracked convex hulls of
    the sim camera's depth frames; apf: sdf, learned signed distance fields of the same clusters, ``--sdf-model``)"""
    sdf_model: Path = Path("models/sdf.pt")
    """--perception sdf: the learned-SDF model file (``cobotguard train sdf``)"""
    trials: int = 10
    seed: int = 0
    detail: bool = False
    realtime: bool = False
    """run on the live services over Zenoh (router, sim, ik launched for the run), in real time: late
    answers count as late. Default: headless, faster than real time, the sim waiting for each tick."""
    goal_rate_hz: float = 10.0
    """--realtime only: rate at which the goal path is streamed on cmd/goal (as `cobotguard play` does)"""
    arm: str = "sim"
    """--realtime only: sim (the sim's arm on the bus) or fake (the real robot's path: the Indy7 bridge to the sim
    behind a fake Indy7 controller over IndyDCP3; docs/real_robot.md)"""
    perception_model: Path = Path("models/perception.pt")
    """ours: the perception model file (its camera_stride strides the frame for the voxelizer)"""
    policy_model: Path = Path("models/policy.pt")
    """ours: the policy model file"""
    device: str = "cpu"
    """ours: cpu, cuda, cuda:N or auto, for the networks and the voxelizer (the services' default: cpu)"""
    critic_threshold: float = ArbiterConfig().critic_threshold
    """ours: the arbiter's switch (the policy passes through at critic >= this, else the IK refines it;
    the ik's default, ``ArbiterConfig``; the paper's 0.8). 1e-6 scores the policy alone (RL only), 0.999999 the
    IK refinement alone."""
    release_ticks: int = ArbiterConfig().release_ticks
    """ours: the policy keeps the arm until V has stayed below the threshold this many ticks in a row (the ik's
    default, ``ArbiterConfig.release_ticks``; 0: the paper's memoryless switch)"""
    previous_action: str = "auto"
    """ours: the policy's previous-action input (the policy service's ``--core.previous-action``,
    ``PolicyCoreConfig.previous_action``): auto (the model file's, ``learn.policy.previous_action_for``),
    measured, commanded or own"""
    stack_delay_ticks: int = 0
    """ours, headless: deliver the latent, critic and policy target this many control ticks late, a probe of the
    live system's latency (on 2 cores a depth frame reaches the joint command ~3 ticks after it is taken)"""

    def arbiter(self) -> ArbiterConfig:
        return ArbiterConfig(critic_threshold=self.critic_threshold, release_ticks=self.release_ticks)

    def __post_init__(self) -> None:
        registry.spec(self.controller, self.perception)  # unknown -> ValueError naming the known ones
        if self.trials < 1:
            raise ValueError("trials must be >= 1")
        if self.goal_rate_hz <= 0:
            raise ValueError("goal_rate_hz must be > 0")
        if self.stack_delay_ticks < 0:
            raise ValueError("stack_delay_ticks must be >= 0")
        if registry.spec(self.controller).requires_policy:  # torch only for ours
            from cobotguard.learn.policy import check_previous_action

            check_previous_action(self.previous_action, allow_auto=True)
        self.arbiter()  # its own checks: threshold in (0, 1), release_ticks in range, else ValueError
        if self.realtime and self.stack_delay_ticks:
            raise ValueError("--stack-delay-ticks is a headless option: live, the latency is the system's own")
        if self.arm not in ("sim", "fake"):
            raise ValueError(f"arm must be sim or fake, got {self.arm!r}")
        if self.arm != "sim" and not self.realtime:
            raise ValueError("--arm fake runs on the live services: add --realtime")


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


def _stack(args: EvalArgs):
    """The deployed stack for a controller that requires the policy, else None (torch is imported only then)."""
    if not registry.spec(args.controller).requires_policy:
        return None
    from cobotguard.eval_stack import DeployedStack, StackConfig
    from cobotguard.policy.core import PolicyCoreConfig

    return DeployedStack(StackConfig(args.perception_model, args.policy_model, args.device,
                                     policy=PolicyCoreConfig(previous_action=args.previous_action)), 1.0 / CONTROL_HZ)


def _trials(args: EvalArgs, scenarios: list[Scenario], run) -> tuple[list[TrialResult], dict]:
    """``run(scenario, seed)`` for each scenario and trial: (all results, per-scenario summaries)."""
    results: list[TrialResult] = []
    per_scenario = {}
    for sc in scenarios:
        rs = [run(sc, args.seed + i) for i in range(args.trials)]
        per_scenario[sc.name] = summarize(rs)
        results += rs
    return results, per_scenario


def evaluate(args: EvalArgs) -> dict:
    spec = registry.spec(args.controller, args.perception)
    uses_policy = spec.requires_policy
    if "sdf" in spec.needs and not Path(args.sdf_model).is_file():
        raise FileNotFoundError(f"sdf model file {args.sdf_model} not found (train one with `cobotguard train sdf`; "
                                "set it with --sdf-model)")
    if uses_policy:  # before anything loads or launches: a missing model file is named, exit 2
        from cobotguard.eval_stack import require_model_files
        from cobotguard.learn.checkpoint import file_sha256

        require_model_files(args.perception_model, args.policy_model)
    scenarios = [load_scenario(s) for s in args.scenario]
    models: dict = {}
    hull: dict = {}
    if args.realtime:
        from cobotguard.eval_live import LiveSystem

        t0 = time.perf_counter()
        if uses_policy:
            models = {name: {"path": str(path), "sha256": file_sha256(path)} for name, path in
                      (("perception_model", args.perception_model), ("policy_model", args.policy_model))}
        ik_args = ("--pipeline.arbiter.critic-threshold", repr(args.critic_threshold),
                   "--pipeline.arbiter.release-ticks", str(args.release_ticks)) if uses_policy else ()
        with LiveSystem(args.controller, models=(args.perception_model, args.policy_model) if uses_policy else None,
                        device=args.device, ik_args=ik_args, arm=args.arm, perception=args.perception,
                        policy_args=("--core.previous-action", args.previous_action) if uses_policy else (),
                        sdf_model=args.sdf_model if "sdf" in spec.needs else None) as live:
            results, per_scenario = _trials(args, scenarios,
                                            lambda sc, seed: run_live_trial(sc, live, seed, args.goal_rate_hz))
            if spec.needs & {"hull", "sdf"}:  # what the ik's tracked perception did over the run
                hull = {"on": "the ik service, from sensor/depth", "counts": live.ik_status().get("tracked")}
    else:
        stack = _stack(args)
        cfg = PipelineConfig(rate_hz=CONTROL_HZ, arbiter=args.arbiter())
        runner = EvalRunner(args.controller, cfg, stack=stack, perception=args.perception,
                            stack_delay_ticks=args.stack_delay_ticks, sdf_model=args.sdf_model)
        if runner.hull is not None:
            hull = runner.hull.describe()
        if stack is not None:
            models = stack.describe()
            if models["policy_model"]["trained_on_this_perception"] is False:
                print(f"cobotguard eval: warning: policy {args.policy_model} was trained on another perception "
                      f"model's latent than {args.perception_model}", file=sys.stderr)
        t0 = time.perf_counter()  # the trials only: loading the models and Warp's kernels is not sim time
        results, per_scenario = _trials(args, scenarios, lambda sc, seed: run_trial(sc, runner, seed))
    wall = time.perf_counter() - t0
    sim_s = sum(sc.duration_s for sc in scenarios) * args.trials
    out = {"controller": args.controller, "perception": sorted(spec.needs),
           **({"critic_threshold": args.critic_threshold, "release_ticks": args.release_ticks,
               "stack_delay_ticks": args.stack_delay_ticks, "previous_action": args.previous_action}
              if uses_policy else {}),
           **({"models": models} if models else {}), **({"hull": hull} if hull else {}),
           "backend": "live" if args.realtime else "headless", **({"arm": args.arm} if args.realtime else {}),
           "seed": args.seed, **summarize(results),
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
    except (ScenarioError, RuntimeError, FileNotFoundError) as exc:  # RuntimeError: a model file's CheckpointError too
        print(f"cobotguard eval: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=2))
    return 0
