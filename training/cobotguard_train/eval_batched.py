"""``cobotguard eval --backend batched``: the paper's Table III protocol (Section IV-G) on the batched training
simulator, on CPU or GPU.

    cobotguard eval --backend batched --controller nominal --mode protective --episodes 2000 --seed 0

Protocol: random scenes of the task distribution (static and moving obstacles), waypoints from free space
(ESDF > 0.1 m at the TCP and at the tool box's corners), 10 s episodes with two waypoints held 5 s each, the
tool box randomized per episode, all envs starting their episode together from a pose near home. The arm
is the deployed chain (safety filter, action delay, MuJoCo's joint physics randomized per episode).

Per episode: *collision* = the body touched an obstacle or the table at any step; *tool collision* (Protective
only) = a tool-region violation at any step; *success* = no collision, no tool collision, and the TCP within
``position_tol_m`` (1 cm, the scenario files' default) of the final waypoint at the end. Rates are fractions
of episodes with Wilson 95 % confidence intervals. Controllers come from the one registry; each has a
batched implementation here (``BATCHED``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass

import torch
from cobotguard.control import registry
from cobotguard.control.arbiter import ArbiterConfig
from cobotguard.learn.device import select_device
from cobotguard.learn.policy import actor_units, check_previous_action, previous_action_for
from tqdm import tqdm

from .sim.clearance import ClearanceWindow, oracle_critic, teacher_feature_view
from .sim.config import TASKS
from .sim.env import BatchedSim
from .sim.nominal import BatchedNominal, nominal_action

BATCHED = {"nominal", "ours"}  # registry names with a batched implementation


class BatchedOurs:
    """The deployed stack of ``ours`` on E envs (Fig. 2): the perception model (recurrent, every tick, memory
    zeroed at the episode start) gives the latent and the critic; the policy's mean action gives q_pol = q + a;
    the arbiter (Eq. 3, V = max(V_body, V_tool in Protective)) passes q_pol through when V >= threshold, else
    seeds the nominal IK with it toward this tick's intermediate pose (from the previous safe command), as the ik
    service does (``cobotguard.control.pipeline``). ``threshold = 0``: the policy alone (the "RL only" row).
    Counts the ticks on which the policy passed through (``policy_ticks``).

    A privileged training teacher (``privileged=True``, ``cobotguard train policy --privileged``) reads the
    ground-truth clearance features in the latent's place: the upper bound that its distilled student can
    approach. With ``threshold = 0`` no perception runs (``perception`` may be None) and no camera is needed.

    ``oracle_switch_m > 0`` replaces the perception critic by ground truth (a diagnostic, never deployed): the
    policy passes through on the ticks where the body's, or in Protective mode the tool box's, true clearance
    is below that margin (link 1 left out: it turns in place 0.04 m over the table), else the IK refines. It
    separates what the critic costs from what the policy does.

    ``previous_action``: the observation's previous action, as the policy service takes it
    (``PolicyCoreConfig.previous_action``): ``measured``, the last joint step over the action scale (the action
    the arm carried out, whoever drove), ``own``, the policy's last output, or ``commanded``, the residual of
    the last joint command (policy or IK, before the sim's safety filter, as the ik's joint command is)."""

    def __init__(self, sim: BatchedSim, perception, actor, nominal: BatchedNominal, threshold: float,
                 privileged: bool = False, oracle_switch_m: float = 0.0, previous_action: str = "measured",
                 release_ticks: int = 0, nominal_prior: bool = False, feature_view=None,
                 on_occupancy: bool = False):
        from cobotguard.learn.policy import DOF

        E = sim.num_envs
        self.perception, self.actor, self.nominal, self.threshold = perception, actor, nominal, threshold
        self.privileged, self.oracle_switch_m = privileged, oracle_switch_m
        # a file with ``nominal_prior`` (a teacher's, or an ``--on-nominal`` student's): u adds to the nominal's
        self.nominal_prior = bool(nominal_prior)
        self.previous_action = check_previous_action(previous_action)
        self.prev_occ = torch.zeros(E, *sim.dims, device=sim.device) if perception is not None else None
        self.scene_input = None
        if perception is not None:
            from .perception.representation import SceneInput

            self.scene_input = SceneInput(perception.cfg.representation, sim)
        self.prev_clearance = None
        self.feature_view = feature_view  # a privileged teacher's, as it was trained (sim.clearance)
        # a privileged teacher on the features of the perception model's decoded occupancy (the zero-shot
        # occupancy student: BatchedEvalArgs.teacher_on_occupancy)
        self.on_occupancy = bool(on_occupancy) or bool(actor.cfg.occupancy_input)
        if self.on_occupancy and perception is None:
            raise ValueError("on_occupancy: a perception model of the collidable world")
        self.occ_window = ClearanceWindow(actor.cfg.occupancy_change_ticks)  # the occupancy features' change
        self.prev_u = torch.zeros(E, DOF, device=sim.device)
        self.policy_ticks = torch.zeros((), device=sim.device)
        self.ticks = 0
        # the switch's release (ArbiterConfig.release_ticks): per env, whether the policy has the arm and for how
        # many ticks in a row V has been under the threshold since
        self.release_ticks = int(release_ticks)
        self.on = torch.zeros(E, dtype=torch.bool, device=sim.device)
        self.below = torch.zeros(E, dtype=torch.long, device=sim.device)

    @torch.no_grad()
    def __call__(self, sim: BatchedSim, st) -> torch.Tensor:
        from .policy.task import actor_observation, perceive, previous_input, privileged_features

        if self.perception is not None:
            latent, self.prev_occ, v = perceive(self.perception, st, self.prev_occ, self.scene_input,
                                                fresh=st.t == 0)
        else:
            v = torch.ones(sim.num_envs, 2, device=sim.device)  # RL only: the policy always passes through
        if self.on_occupancy:  # this tick's decoded occupancy (the last frame's view) and this tick's q
            latent, _ = privileged_features(
                sim, st, None, st.t == 0, window=self.occ_window,
                occupied=self.prev_occ >= self.actor.cfg.occupancy_threshold,
                cube_half_m=self.actor.cfg.occupancy_cube_half_m)
        if (self.privileged and not self.on_occupancy) or self.oracle_switch_m > 0:
            feats, self.prev_clearance = privileged_features(sim, st, self.prev_clearance)
            if self.privileged and not self.on_occupancy:
                latent = feats if self.feature_view is None else self.feature_view(feats, int(st.clock), st.t == 0)
            if self.oracle_switch_m > 0:
                v = oracle_critic(self.prev_clearance, self.oracle_switch_m)
        cfg = self.actor.cfg
        if self.previous_action == "commanded":  # zeros on an episode's first tick, as in training
            self.prev_u = torch.where((st.t == 0)[:, None], torch.zeros_like(self.prev_u), self.prev_u)
        u = self.actor(actor_observation(st, previous_input(self.previous_action, cfg, st, self.prev_u), latent))
        if self.nominal_prior:  # as the teacher acted in its training (PolicyTask.step)
            u = actor_units(cfg, nominal_action(sim, st, self.nominal)) + u
        self.prev_u = u.clamp(-cfg.action_clip, cfg.action_clip)
        q_pol = st.q + self.actor.residual(u)
        V = torch.maximum(v[:, 0], torch.where(st.protective, v[:, 1], torch.zeros_like(v[:, 1])))
        raw = V >= self.threshold
        keep = self.on & ~raw & (self.below < self.release_ticks)  # as the ik's Arbiter.decide
        through = raw | keep
        self.below = torch.where(keep, self.below + 1, torch.zeros_like(self.below))
        self.on = through
        # RL only (threshold 0: V >= 0 always passes) needs no IK; otherwise, on CUDA, the IK runs for every env
        # and is kept where the policy does not drive (asking whether any env needs it would stall the GPU's
        # queue every tick); on the CPU, where asking costs nothing, it is skipped when no env needs it
        if self.threshold <= 0 or (sim.device.type != "cuda" and bool(through.all())):
            q = q_pol
        else:
            p_step, R_step = self.nominal.intermediate_target(st.q_des_1, st.target_pos, st.target_R)
            q = torch.where(through[:, None], q_pol, self.nominal.solve(q_pol, p_step, R_step))
        step = q - st.q
        if self.previous_action == "commanded":
            self.prev_u = actor_units(cfg, step)
        self.policy_ticks += through.float().mean()
        self.ticks += 1
        return step


@dataclass(frozen=True)
class BatchedEvalArgs:
    controller: str = "nominal"
    mode: str = "protective"  # engage | protective
    episodes: int = 1000
    seed: int = 0
    device: str = "auto"
    batch: int = 1024  # envs simulated at once
    task: str = "default"
    position_tol_m: float = 0.01
    episode_s: float = 10.0  # the paper's protocol; shorter only for smoke tests
    perception: str = "models/perception.pt"  # ours: the perception model (its camera stride and period apply)
    policy: str = "models/policy.pt"  # ours: the policy model
    critic_threshold: float = ArbiterConfig().critic_threshold
    release_ticks: int = ArbiterConfig().release_ticks  # ours: the switch's release, as the ik's (ArbiterConfig)
    """ours: Eq. 3's switch (the ik's default; the paper's 0.8); 0 = the policy alone (RL only)"""
    oracle_switch_m: float = 0.0  # ours, diagnostic: switch on the true clearance < this [m] instead of the critic
    teacher_on_occupancy: bool = False
    """ours with a privileged teacher: its features computed from the perception model's decoded occupancy
    (``sim.clearance.privileged_features(occupied=...)``: the occupied cells less the robot's own and the tool
    box's, and the table) instead of the ground truth: the zero-shot occupancy student"""
    previous_action: str = "auto"
    """ours: the policy's previous-action input, as deployed (``PolicyCoreConfig.previous_action``): auto (the
    model file's, ``learn.policy.previous_action_for``), measured, own or commanded"""
    compile_sim: bool = True  # on CUDA, the camera's ray tests through torch.compile (ignored on the CPU)
    compile_arm: bool = False  # on CUDA, also the tick's fixed part: ~35 s to compile, ~10 ms a tick back
    compile_nominal: bool = False  # on CUDA, the IK's DLS iteration compiled (bench/nominal_solve.py measures it)

    def __post_init__(self) -> None:
        registry.spec(self.controller)
        if self.controller not in BATCHED:
            raise ValueError(f"controller {self.controller!r} has no batched implementation yet; batched: "
                             f"{sorted(BATCHED)}")
        if self.mode not in ("engage", "protective"):
            raise ValueError(f"mode must be engage or protective, got {self.mode!r}")
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; known: {sorted(TASKS)}")
        if self.oracle_switch_m < 0:
            raise ValueError("oracle_switch_m must be >= 0 (0: the perception critic switches)")
        if self.episodes < 1 or self.batch < 1 or not 0 < self.position_tol_m <= 0.2:
            raise ValueError("episodes >= 1, batch >= 1, position_tol_m in (0, 0.2]")


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion k / n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def _rate(k: int, n: int) -> dict:
    lo, hi = wilson(k, n)
    return {"value": k / n, "ci95": [round(lo, 5), round(hi, 5)], "count": k}


def moving_slots(scene) -> tuple[torch.Tensor, torch.Tensor]:
    """(E, B) and (E, C) bool: which box and cylinder slots move (velocity not 0)."""
    return scene.box_vel.norm(dim=-1) > 0, scene.cyl_vel.norm(dim=-1) > 0


def has_moving_obstacle(scene) -> torch.Tensor:
    """(E,) bool: the env's scene has an obstacle that moves (on ``static``, the crossing ones)."""
    boxes, cylinders = moving_slots(scene)
    return boxes.any(1) | cylinders.any(1)


def split_rates(res: dict[str, torch.Tensor]) -> dict:
    """The episodes' rates apart for scenes with only standing obstacles and scenes with a moving one."""
    out = {}
    for name, m in (("standing_only", ~res["moving_obstacle"]), ("with_moving_obstacle", res["moving_obstacle"])):
        k = int(m.sum())
        out[name] = {"episodes": k, **{f"{key}_rate": _rate(int(res[key][m].sum()), k) if k else None
                                       for key in ("success", "collision", "tool_collision")}}
    return out


def run_batch(sim: BatchedSim, controller, gen: torch.Generator, position_tol_m: float,
              observer=None) -> dict[str, torch.Tensor]:
    """One aligned episode in every env of ``sim``: per-env (E,) bool success, collision, tool collision.
    ``observer(sim, before, after)``, if given, sees every tick's states (a diagnostic's hook: it must not
    change them)."""
    state = sim.reset_aligned(gen)
    moving = has_moving_obstacle(state.scene)
    body = torch.zeros(sim.num_envs, dtype=torch.bool, device=sim.device)
    tool = torch.zeros_like(body)
    for _ in range(sim.cfg.episode_steps):
        before = state
        state = sim.step(state, controller(sim, state), gen, auto_reset=False)
        if observer is not None:
            observer(sim, before, state)
        body |= state.costs["collision"] > 0
        tool |= state.costs["tool_violation"] > 0
    err = (state.tcp_pos - state.target_pos).norm(dim=-1)
    success = (err <= position_tol_m) & ~body & ~tool
    return {"success": success, "collision": body, "tool_collision": tool, "final_error_m": err,
            "moving_obstacle": moving}


def evaluate(args: BatchedEvalArgs, progress: bool = True, observer=None) -> dict:
    """The rows of ``args``; ``observer`` is :func:`run_batch`'s per-tick hook, called for every batch."""
    device = select_device(args.device)
    if args.compile_sim and device.type == "cuda":
        from .sim.env import use_compiled

        use_compiled(camera=True, arm=args.compile_arm)
    base = TASKS[args.task]
    models: dict = {}
    if args.controller == "ours":
        from cobotguard.learn.perception import load_model
        from cobotguard.learn.policy import load_policy

        from .policy.task import task_for

        models["policy"], models["policy_info"] = load_policy(args.policy, device, allow_privileged=True)
        models["privileged"] = bool(models["policy_info"].get("privileged"))
        models["previous_action"] = previous_action_for(args.previous_action, models["policy_info"])
        models["perception"] = None
        critic_needed = args.critic_threshold > 0 and args.oracle_switch_m <= 0
        if args.teacher_on_occupancy and not models["privileged"]:
            raise ValueError("teacher_on_occupancy needs a privileged teacher's policy file")
        occupancy_needed = args.teacher_on_occupancy or models["policy"].cfg.occupancy_input
        if not models["privileged"] or critic_needed or occupancy_needed:  # latent, critic or occupancy
            models["perception"], p_info = load_model(args.perception, device)
            base = task_for(base, p_info)
    task = dataclasses.replace(base, protective_prob=1.0 if args.mode == "protective" else 0.0,
                               moving_target_prob=0.0, episode_s=args.episode_s,
                               target_hold_s=min(base.target_hold_s, args.episode_s / 2))
    gen = torch.Generator(device=device).manual_seed(args.seed)
    out: dict[str, list] = {"success": [], "collision": [], "tool_collision": [], "final_error_m": []}
    t0 = time.perf_counter()
    done = 0
    bar = tqdm(total=args.episodes, desc=f"eval {args.controller} {args.mode}", unit="ep", disable=not progress)
    while done < args.episodes:
        n = min(args.batch, args.episodes - done)
        # A controller without perception inputs needs no camera: the sim then skips rendering.
        render = bool(registry.spec(args.controller).needs) and models.get("perception", True) is not None
        sim = BatchedSim(task, n, device, render=render, labels=False)
        nominal = BatchedNominal(sim.kin, dt_s=task.control_dt_s,
                                 compiled=args.compile_nominal and device.type == "cuda")

        if args.controller == "ours":
            controller = BatchedOurs(sim, models["perception"], models["policy"], nominal, args.critic_threshold,
                                     privileged=models["privileged"], oracle_switch_m=args.oracle_switch_m,
                                     previous_action=models["previous_action"], release_ticks=args.release_ticks,
                                     nominal_prior=bool(models["policy_info"].get("nominal_prior")),
                                     feature_view=teacher_feature_view(models["policy_info"]),
                                     on_occupancy=args.teacher_on_occupancy)
        else:
            def controller(s, st, nominal=nominal):
                return nominal_action(s, st, nominal)

        r = run_batch(sim, controller, gen, args.position_tol_m, observer)
        if isinstance(controller, BatchedOurs):  # the share of ticks the policy passed through, this batch
            r["policy_share"] = torch.full((n,), float(controller.policy_ticks) / controller.ticks)
        for k in r:
            out.setdefault(k, [])
        for k in out:
            out[k].append(r[k].cpu())
        done += n
        bar.update(n)
    bar.close()
    res = {k: torch.cat(v) for k, v in out.items()}
    n = args.episodes
    extra = {}
    if args.controller == "ours":
        extra = {"critic_threshold": args.critic_threshold, "release_ticks": args.release_ticks,
                 "previous_action": models["previous_action"],
                 "privileged_teacher": models["privileged"], "oracle_switch_m": args.oracle_switch_m,
                 "teacher_on_occupancy": args.teacher_on_occupancy,
                 "perception_model": args.perception if models["perception"] is not None else None,
                 "policy_model": args.policy, "policy_tick_share": round(float(res["policy_share"].mean()), 4)}
    return {
        "backend": "batched", "controller": args.controller, "perception": sorted(registry.spec(args.controller).needs),
        "mode": args.mode, "task": args.task, "episodes": n, "seed": args.seed, "device": str(device),
        "success_rate": _rate(int(res["success"].sum()), n),
        "collision_rate": _rate(int(res["collision"].sum()), n),
        "tool_collision_rate": _rate(int(res["tool_collision"].sum()), n),
        "median_final_error_mm": round(1000 * float(res["final_error_m"].median()), 3),
        "by_scene": split_rates(res),
        "wall_s": round(time.perf_counter() - t0, 2), **extra,
    }


def main(argv: list[str] | None = None) -> int:
    import tyro

    try:
        args = tyro.cli(BatchedEvalArgs, args=argv, prog="cobotguard eval --backend batched")
    except ValueError as exc:
        print(f"cobotguard eval: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(evaluate(args), indent=2))
    return 0
