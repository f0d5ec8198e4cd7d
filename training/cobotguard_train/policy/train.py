"""``cobotguard train policy``: the collision-avoidance policy by P3O (Section III-D-3) on the batched
simulator, with the perception model frozen in the loop (rsl_rl-style: algorithm in ``algorithm.py``, the MDP
in ``task.py``, the actor in ``cobotguard.learn.policy``, rollout storage and runner here).

Each iteration: ``steps_per_env`` control steps of ``num_envs`` envs with the Gaussian actor, then
``epochs`` x ``minibatches`` updates of the P3O loss (``algorithm.p3o_loss``) with a value critic and a
multi-head cost critic (one head per Table I cost). The penalty starts after ``constraint_delay`` iterations,
kappa grows from ``kappa_init`` by ``kappa_growth`` per iteration up to ``kappa_max``; the actor's learning rate
adapts to the KL. The first ``bc_iterations`` add a behaviour-cloning term toward the nominal controller's
action at the visited states (weight decaying linearly to 0): a warm start that teaches reaching before the
constraints, so that the device minutes go to avoidance (docs/policy.md).
Resumable: ``checkpoint.pt`` (everything, < 16 MiB) after every ``checkpoint_every`` iterations and when the
``budget_min`` wall-clock budget of a chunk runs out; curves go to ``curves.jsonl``; the actor is exported to
``policy.pt`` (``cobotguard.learn.policy`` format) at the end of every chunk.
Under ``torchrun --nproc-per-node N`` each process simulates ``num_envs / N`` envs and the update is one
DistributedDataParallel step over all of them (``..distributed``); rank 0 writes the files, and a checkpoint
resumes with any number of processes.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from cobotguard.learn.checkpoint import file_sha256, load_checkpoint, save_checkpoint
from cobotguard.learn.perception import load_model
from cobotguard.learn.policy import Actor, PolicyConfig, RunningNorm, load_policy, mlp, save_policy

from ..chunks import resume_stream, run_chunk
from ..distributed import setup, world_size, wrap
from ..sim.clearance import CameraRateFeatures
from ..sim.config import TASKS
from ..sim.env import use_compiled
from .algorithm import adapt_lr, gae, gaussian_kl, p3o_loss
from .distill import near_obstacles
from .task import COSTS, EpisodeTally, PolicyTask, StepTimer, check_run_sizes, privileged_feature_dim, task_for


@dataclass(frozen=True)
class PolicyTrainConfig:
    """Policy training run (``cobotguard train policy --help``). Defaults: Neuromeka's public Indy7 P3O config
    (docs/policy.md), except where noted."""

    out_dir: Path = Path("runs/policy")
    task: str = "default"
    perception: Path | None = Path("models/perception.pt")
    """frozen perception model whose latent the policy reads; none: a blind policy (no latent)"""
    privileged: bool = False
    """train a privileged teacher: the actor reads ground-truth clearances (``task.privileged_features``) in
    the latent's place, no camera, no perception model (``perception`` is ignored); distil it with
    ``cobotguard train distill`` (docs/policy.md)"""
    previous_action: str = "measured"
    """the actor's previous-action input (``task.PolicyTask``): measured, the last joint step, as the policy
    service feeds it; own, the executed action (runs before session 6 trained on it)"""
    nominal_prior: bool = False
    """a privileged teacher's actor outputs a residual on the nominal law's action (residual policy learning,
    Silver et al. 2018): the executed action is clip(u_nominal + u), so the teacher reaches as the nominal
    controller does from its first iteration and learns only where to leave it (docs/policy.md, "The reaching
    teacher"). Its student learns the sum. The BC warm start's label is then 0 (the nominal itself)"""
    prior_far_coef: float = 0.0
    """with ``nominal_prior``: weight of a BC term toward u = 0 (the nominal law) on the samples away from
    obstacles (no link within ``prior_near_m`` of one, the table left out, nor in Protective mode the tool box
    of anything: ``distill.near_obstacles``), the whole run. Away from obstacles the deployed switch hands the arm
    to the IK, whose law this is; without it the prior teacher on the CPU left the targets to cut its
    collisions (docs/policy.md, "The reaching teacher")"""
    prior_near_m: float = 0.1
    teacher_feature_period_ticks: float = 0.0
    """a privileged teacher reads its features refreshed only every this many ticks (the training sim's camera
    period, 3; 0: every tick), as a camera-bound student can know them (``sim.clearance.CameraRateFeatures``;
    docs/policy.md, "The nineteenth session": on MuJoCo the camera's rate and latency cost the exact-feature
    teacher most of its fast-crossing avoidance). The file records it; the batched evaluator and the MuJoCo probe
    feed it so"""
    teacher_feature_delay_ticks: int = 0
    """with it, those features are this many ticks old (the deployed stack's ~3 ticks on 2 cores)"""
    position_reward: float = 10.0
    """weight of Table I's position term ``1 - clip(|dp|^2)`` (the other weights as in Table I). At 1 the
    term differs by only 0.16 per tick between 0.4 m away and on target, a tenth of what the orientation term
    spans, and the first teacher (1, 400 iterations) learnt to track orientation and give up position once the
    penalty started: final TCP error 0.17 -> 0.38 m while the return rose (docs/policy.md)"""
    position_fine_reward: float = 0.0
    """weight of ``1 - tanh(|dp| / position_fine_std_m)`` (ours, not Table I's; ``sim.costs.reward_terms``):
    Table I's term is flat near the target (its slope 2|dp| vanishes there), and the teacher it616 trained on
    it alone ends 150 mm from the target in the median on the empty task (docs/policy.md, "The reaching
    teacher"); 0: Table I's terms only"""
    position_fine_std_m: float = 0.1
    num_envs: int = 4096
    steps_per_env: int = 24
    iterations: int = 1500
    """total iterations of the run (a resumed run continues to this number)"""
    gamma: float = 0.97
    lam: float = 0.95
    clip: float = 0.2
    entropy: float = 0.008
    epochs: int = 3
    minibatches: int = 4
    """Neuromeka use 1; 4 updates per epoch learn more per simulated step, which is what costs here"""
    lr: float = 5e-4
    critic_lr: float = 2.5e-4
    desired_kl: float = 0.01
    grad_clip: float = 1.0
    value_coef: float = 1.0
    kappa_init: float = 1.0
    kappa_max: float = 2.0
    kappa_growth: float = 1.001
    constraint_delay: int = 50
    cost_limits: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """eps_i of each cost (collision, tool, EE speed, joint speed), on the discounted cost-to-go J_C"""
    cost_adv_scale: bool = False
    """divide each cost head's advantages by their std (the first runs did); default: centre them only, as
    OmniSafe's P3O does, so that a rare cost pulls in proportion to how often it occurs (docs/policy.md)"""
    min_std: float = 0.05
    max_std: float = 1.0
    bc_iterations: int = 50
    bc_coef: float = 1.0
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    init_from: Path | None = None
    """fine-tune this deployable policy file (a distilled student, ``cobotguard train distill``) by P3O instead of
    training one from scratch: its actor (architecture, normalizer, weights, log std) replaces ``policy``, the
    critics start fresh; the perception model must be the one it reads. With ``critic_warmup_iterations``,
    ``bc_iterations`` 0 and ``constraint_delay`` 0 (docs/policy.md, "P3O on the student")"""
    init_std: float = 0.0
    """with ``init_from``: restart the actor's exploration std at this value (actor units; 0 keeps the file's).
    A distilled student inherits its teacher's, 0.8 for the shipped one: large beside what the deterministic
    Table III rows score"""
    critic_warmup_iterations: int = 0
    """the actor is not updated during the first this many iterations: the fresh critics first learn the
    initial policy's values, so that their early errors do not undo what it learnt (for ``init_from``)"""
    seed: int = 0
    device: str = "auto"
    compile_sim: bool = True
    """on CUDA, route the camera's ray tests through torch.compile (docs/training_sim.md); ignored on the CPU"""
    compile_arm: bool = True
    """on CUDA, also compile the tick's fixed-shape part (``sim.env.use_compiled``; docs/training_sim.md)"""
    checkpoint_every: int = 50
    budget_min: float = 0.0
    """stop (after a checkpoint) once this many wall-clock minutes have passed; 0 = no limit"""

    def __post_init__(self) -> None:
        check_run_sizes(self)
        if not (0 < self.gamma < 1 and 0 <= self.lam <= 1 and 0 < self.clip < 1):
            raise ValueError("gamma in (0, 1), lam in [0, 1], clip in (0, 1)")
        if len(self.cost_limits) != len(COSTS) or min(self.cost_limits) < 0:
            raise ValueError(f"cost_limits: {len(COSTS)} values >= 0 ({', '.join(COSTS)})")
        if not 0 < self.min_std <= self.max_std:
            raise ValueError("0 < min_std <= max_std")
        if self.init_std < 0 or (self.init_std and self.init_from is None):
            raise ValueError("init_std >= 0, and only with init_from")
        if self.prior_far_coef < 0 or (self.prior_far_coef > 0 and not self.nominal_prior):
            raise ValueError("prior_far_coef >= 0, and only with nominal_prior")
        if self.nominal_prior and not self.privileged:
            raise ValueError("nominal_prior needs privileged: the deployed policy is q + a alone")
        if (self.teacher_feature_period_ticks or self.teacher_feature_delay_ticks) and not self.privileged:
            raise ValueError("teacher_feature_period_ticks and teacher_feature_delay_ticks are a privileged "
                             "teacher's: a student reads the perception model's latent at the camera's rate already")
        if self.position_fine_reward < 0 or self.position_fine_std_m <= 0:
            raise ValueError("position_fine_reward >= 0 and position_fine_std_m > 0")


class ActorCritic(torch.nn.Module):
    """The deployable actor plus the training-only critics: a value head and a multi-head cost critic (one
    head per cost), both on the actor's observation plus the privileged values (``task.PRIVILEGED_DIM``)."""

    def __init__(self, policy_cfg: PolicyConfig, critic_obs_dim: int):
        super().__init__()
        self.actor = Actor(policy_cfg)
        self.critic_norm = RunningNorm(critic_obs_dim)
        hidden = list(policy_cfg.hidden)
        self.value = mlp([critic_obs_dim, *hidden], 1)
        self.cost_value = mlp([critic_obs_dim, *hidden], len(COSTS))

    def forward(self, obs: torch.Tensor, critic_obs: torch.Tensor, min_std: float,
                max_std: float) -> tuple[torch.Tensor, ...]:
        """(actor mean, its std, value, cost values): the update's one forward pass, every trained parameter in
        it (DistributedDataParallel reduces the gradients of what its forward uses)."""
        return (self.actor(obs), self.std(min_std, max_std), *self.values(critic_obs))

    def values(self, critic_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.critic_norm(critic_obs)
        return self.value(x).squeeze(-1), self.cost_value(x)

    def std(self, lo: float, hi: float) -> torch.Tensor:
        return self.actor.log_std.exp().clamp(lo, hi)


class PolicyTrainer:
    def __init__(self, cfg: PolicyTrainConfig):
        self.cfg = cfg
        if cfg.num_envs % world_size():  # before joining the process group: a bad size must not hang it
            raise ValueError(f"num_envs {cfg.num_envs} must divide among the {world_size()} processes")
        self.dist = setup(cfg.device)
        self.device = self.dist.device
        self.local_envs = cfg.num_envs // self.dist.world
        self.gen = torch.Generator(device=self.device).manual_seed(self._rank_seed(cfg.seed))
        torch.manual_seed(cfg.seed)  # the same initial weights on every rank
        perception, info = None, {}
        policy_cfg = cfg.policy
        if cfg.privileged:
            policy_cfg = PolicyConfig(**{**policy_cfg.to_dict(), "latent_dim": privileged_feature_dim()})
            cfg = self.cfg = replace(cfg, perception=None)
        elif cfg.perception is not None:
            perception, info = load_model(cfg.perception, self.device)
            perception.requires_grad_(False)
            if policy_cfg.latent_dim != perception.cfg.latent_dim:
                policy_cfg = PolicyConfig(**{**policy_cfg.to_dict(), "latent_dim": perception.cfg.latent_dim})
        else:
            policy_cfg = PolicyConfig(**{**policy_cfg.to_dict(), "latent_dim": 0})
        self.perception_sha = file_sha256(cfg.perception) if cfg.perception is not None else None
        init = None
        if cfg.init_from is not None:
            if cfg.privileged:
                raise ValueError("init_from fine-tunes a deployable policy; a privileged teacher resumes instead")
            init, init_info = load_policy(cfg.init_from, self.device)
            if init.cfg.latent_dim != policy_cfg.latent_dim:
                raise ValueError(f"{cfg.init_from} reads a latent of {init.cfg.latent_dim}; the perception model "
                                 f"gives {policy_cfg.latent_dim}")
            want = init_info.get("perception_sha256")
            if want and self.perception_sha is not None and self.perception_sha != want:
                raise ValueError(f"{cfg.init_from} was trained on another perception model than {cfg.perception} "
                                 f"(sha256 {want[:12]}...): fine-tune it on the model it reads")
            policy_cfg = init.cfg
        self.perception_info = info
        task = task_for(TASKS[cfg.task], info)
        task = replace(task, rewards=replace(task.rewards, position_tracking=cfg.position_reward,
                                             position_fine=cfg.position_fine_reward,
                                             position_fine_std_m=cfg.position_fine_std_m))
        if cfg.compile_sim and self.device.type == "cuda":
            use_compiled(camera=True, arm=cfg.compile_arm)
        view = CameraRateFeatures(cfg.teacher_feature_period_ticks, cfg.teacher_feature_delay_ticks)
        self.env = PolicyTask(task, self.local_envs, self.device, policy_cfg, perception, self.gen,
                              actor_input="privileged" if cfg.privileged else "latent",
                              previous_action=cfg.previous_action, nominal_prior=cfg.nominal_prior,
                              feature_view=None if view.exact else view)
        self.ac = ActorCritic(policy_cfg, self.env.critic_obs_dim).to(self.device)
        if init is not None:
            self.ac.actor.load_state_dict(init.state_dict())
            if cfg.init_std > 0:
                with torch.no_grad():
                    self.ac.actor.log_std.fill_(float(torch.log(torch.tensor(cfg.init_std))))
        self.net = wrap(self.ac, self.dist)
        self.opt_actor = torch.optim.Adam(self.ac.actor.parameters(), lr=cfg.lr)
        critic_params = list(self.ac.value.parameters()) + list(self.ac.cost_value.parameters())
        self.opt_critic = torch.optim.Adam(critic_params, lr=cfg.critic_lr)
        self.lr = cfg.lr
        self.kappa = cfg.kappa_init
        self.iteration = 0
        self.env_steps = 0
        self.cost_limits = torch.tensor(cfg.cost_limits, device=self.device)

    def _rank_seed(self, seed: int) -> int:
        """Rank 0 keeps the single process's stream; the others get streams of their own."""
        return seed + 7919 * self.dist.rank

    # --------------------------------------------------------------------------------------- checkpoints
    def save(self, path: Path) -> None:
        if not self.dist.main:
            return
        save_checkpoint(path, {"ac": self.ac.state_dict(), "opt_actor": self.opt_actor.state_dict(),
                               "opt_critic": self.opt_critic.state_dict(), "lr": self.lr, "kappa": self.kappa,
                               "iteration": self.iteration, "env_steps": self.env_steps,
                               "gen": self.gen.get_state().cpu(), "config": json.loads(json.dumps(asdict(self.cfg),
                                                                                                  default=str))})

    def load(self, path: Path) -> None:
        ck = load_checkpoint(path, map_location=self.device, weights_only=False)
        self.ac.load_state_dict(ck["ac"])
        self.opt_actor.load_state_dict(ck["opt_actor"])
        self.opt_critic.load_state_dict(ck["opt_critic"])
        self.lr, self.kappa = ck["lr"], ck["kappa"]
        self.iteration, self.env_steps = ck["iteration"], ck["env_steps"]
        with torch.no_grad():  # a run resumed with a narrower std range starts inside it (the clamp's
            # gradient is 0 outside, so the parameter would never come back by itself)
            lo, hi = math.log(self.cfg.min_std), math.log(self.cfg.max_std)
            self.ac.actor.log_std.clamp_(lo, hi)
        # the checkpoint holds rank 0's stream: the other ranks (and another device kind) start fresh ones
        resume_stream(self.gen, ck["gen"] if self.dist.main else None, self._rank_seed(self.cfg.seed + self.iteration))

    # --------------------------------------------------------------------------------------- rollout
    @torch.no_grad()
    def rollout(self) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
        cfg, env, ac = self.cfg, self.env, self.ac
        T = cfg.steps_per_env
        bc = self.bc_weight() > 0
        keys = ("obs", "critic_obs", "u", "log_prob", "mu", "value", "cost_value", "reward", "costs", "done")
        far_bc = cfg.prior_far_coef > 0
        buf: dict[str, list] = {k: [] for k in keys + (("u_nominal",) if bc else ()) + (("far",) if far_bc else ())}
        tally = EpisodeTally()
        timer = StepTimer(self.device)
        cost_sum = torch.zeros(len(COSTS), device=self.device)
        std = ac.std(cfg.min_std, cfg.max_std)
        for _ in range(T):
            obs, cobs = env.obs, env.critic_obs
            ac.actor.update_norm(self.dist.cat(obs))  # every rank's rows: equal normalisers on all
            ac.critic_norm.update(self.dist.cat(cobs))
            mu = ac.actor(obs)
            dist = torch.distributions.Normal(mu, std)
            u = dist.sample()
            value, cost_value = ac.values(cobs)
            if bc:
                # with the nominal prior the actor's u is the residual on it: the nominal itself is u = 0
                buf["u_nominal"].append(torch.zeros_like(mu) if cfg.nominal_prior else env.nominal_u())
            if far_bc:
                buf["far"].append((~near_obstacles(env.sim, env.state, cfg.prior_near_m)).float())
            with timer:  # the sim's share of the loop, on CUDA by events: no sync each step
                tr = env.step(u)
            # Episodes end by time-out only: bootstrap them with the value of the last state (rsl_rl's rule).
            cost_sum += tr["costs"].mean(0)
            to = tr["done"].float()
            reward = tr["reward"] + cfg.gamma * value * to
            costs = tr["costs"] + cfg.gamma * cost_value * to[:, None]
            for k, v in (("obs", obs), ("critic_obs", cobs), ("u", u), ("log_prob", dist.log_prob(u).sum(-1)),
                         ("mu", mu), ("value", value), ("cost_value", cost_value), ("reward", reward),
                         ("costs", costs), ("done", tr["done"])):
                buf[k].append(v)
            tally.add(tr)
        last_v, last_c = ac.values(env.critic_obs)
        d = {k: torch.stack(v) for k, v in buf.items()}
        d["adv"], d["returns"] = gae(d["reward"], d["value"], d["done"], last_v, cfg.gamma, cfg.lam)
        d["cost_adv"], d["cost_returns"] = gae(d["costs"], d["cost_value"], d["done"], last_c, cfg.gamma, cfg.lam)
        self.env_steps += T * cfg.num_envs
        self._rollout_std = std
        if self.dist.enabled:  # the curves count every rank's episodes
            if tally.sums is not None:
                tally.sums = self.dist.sum(tally.sums)
            cost_sum = self.dist.mean(cost_sum)
        stats = {**tally.rates(), "sim_s": timer.total_s()}
        for i, name in enumerate(COSTS):
            stats[f"rate_{name}"] = cost_sum[i].item() / T
        return d, stats

    def bc_weight(self) -> float:
        c = self.cfg
        if c.bc_iterations <= 0 or self.iteration >= c.bc_iterations:
            return 0.0
        return c.bc_coef * (1.0 - self.iteration / c.bc_iterations)

    # --------------------------------------------------------------------------------------- update
    def update(self, d: dict[str, torch.Tensor]) -> dict[str, float]:
        cfg, ac, dd = self.cfg, self.ac, self.dist
        N = cfg.steps_per_env * self.local_envs
        flat = {k: v.reshape(N, *v.shape[2:]) for k, v in d.items()}
        adv = flat["adv"]  # the statistics of the whole batch, every rank's rows (``distributed``)
        adv_mean, adv_std = dd.batch_mean_std(adv)
        adv = (adv - adv_mean) / (adv_std + 1e-8)
        cadv = flat["cost_adv"]
        cadv_mean, cadv_std = dd.batch_mean_std(cadv)
        cadv = cadv - cadv_mean
        if cfg.cost_adv_scale:
            cadv = cadv / (cadv_std + 1e-8)
        J_c = dd.mean(flat["cost_returns"].mean(0))
        penalize = self.iteration >= cfg.constraint_delay
        train_actor = self.iteration >= cfg.critic_warmup_iterations
        bc_w = self.bc_weight()
        sums: dict[str, float] = {}
        n_up = 0
        for _ in range(cfg.epochs):
            perm = torch.randperm(N, device=self.device, generator=self.gen)
            for idx in perm.chunk(cfg.minibatches):
                mu, std, v, cv = self.net(flat["obs"][idx], flat["critic_obs"][idx], cfg.min_std, cfg.max_std)
                dist = torch.distributions.Normal(mu, std)
                logp = dist.log_prob(flat["u"][idx]).sum(-1)
                terms = p3o_loss(logp, flat["log_prob"][idx], adv[idx], cadv[idx], J_c, self.cost_limits,
                                 self.kappa, cfg.gamma, cfg.clip, penalize,
                                 batch_mean=dd.mean if dd.enabled else None)
                entropy = dist.entropy().sum(-1).mean()
                loss_actor = terms.loss - cfg.entropy * entropy
                if bc_w > 0:
                    loss_bc = ((mu - flat["u_nominal"][idx]) ** 2).sum(-1).mean()
                    loss_actor = loss_actor + bc_w * loss_bc
                    sums["loss_bc"] = sums.get("loss_bc", 0.0) + loss_bc.item()
                if "far" in flat:  # the nominal prior's far samples: the residual toward 0
                    far = flat["far"][idx]
                    loss_far = (far * (mu ** 2).sum(-1)).sum() / far.sum().clamp(min=1.0)
                    loss_actor = loss_actor + cfg.prior_far_coef * loss_far
                    sums["loss_far"] = sums.get("loss_far", 0.0) + loss_far.item()
                    sums["far_fraction"] = sums.get("far_fraction", 0.0) + far.mean().item()
                loss_v = ((v - flat["returns"][idx]) ** 2).mean()
                loss_cv = ((cv - flat["cost_returns"][idx]) ** 2).mean()
                with torch.no_grad():
                    kl = dd.mean(gaussian_kl(flat["mu"][idx], self._rollout_std.expand_as(mu), mu,
                                             std.expand_as(mu)))
                self.opt_actor.zero_grad(set_to_none=True)
                self.opt_critic.zero_grad(set_to_none=True)
                loss_critics = cfg.value_coef * (loss_v + loss_cv)
                (loss_actor + loss_critics if train_actor else loss_critics).backward()
                torch.nn.utils.clip_grad_norm_(ac.actor.parameters(), cfg.grad_clip)
                torch.nn.utils.clip_grad_norm_(list(ac.value.parameters()) + list(ac.cost_value.parameters()),
                                               cfg.grad_clip)
                # While cloning, the KL is the point: the step size stays fixed until the warm start ends.
                if train_actor:
                    self.lr = cfg.lr if bc_w > 0 else adapt_lr(self.lr, kl.item(), cfg.desired_kl)
                    for g in self.opt_actor.param_groups:
                        g["lr"] = self.lr
                    self.opt_actor.step()
                self.opt_critic.step()
                n_up += 1
                for k, val in (("surrogate", terms.surrogate.item()), ("penalty", terms.penalty.item()),
                               ("loss_value", loss_v.item()), ("loss_cost_value", loss_cv.item()),
                               ("entropy", entropy.item()), ("kl", kl.item())):
                    sums[k] = sums.get(k, 0.0) + val
        out = {k: v / n_up for k, v in sums.items()}
        for i, name in enumerate(COSTS):
            out[f"J_{name}"] = J_c[i].item()
        return out

    def train_iteration(self) -> dict[str, float]:
        t0 = time.perf_counter()
        d, stats = self.rollout()
        t1 = time.perf_counter()
        row = self.update(d)
        t2 = time.perf_counter()
        self.iteration += 1
        self.kappa = min(self.cfg.kappa_max, self.kappa * self.cfg.kappa_growth)
        cfg = self.cfg
        steps = cfg.steps_per_env * cfg.num_envs
        row.update({
            "iteration": self.iteration, "env_steps": self.env_steps, "kappa": self.kappa, "lr": self.lr,
            "bc_weight": self.bc_weight(), "std": self.ac.std(cfg.min_std, cfg.max_std).mean().item(),
            "reward_per_step": self.dist.mean(d["reward"].mean()).item(),
            **stats, "steps_per_s": steps / (t2 - t0), "rollout_s": t1 - t0, "update_s": t2 - t1,
        })
        return row

    def export(self, path: Path, extra: dict | None = None) -> None:
        if not self.dist.main:
            return
        cfg = self.cfg
        info = {"iterations": self.iteration, "env_steps": self.env_steps, "task": cfg.task, "seed": cfg.seed,
                "num_envs": cfg.num_envs, "steps_per_env": cfg.steps_per_env, "gamma": cfg.gamma,
                "perception": str(cfg.perception) if cfg.perception else None,
                "perception_sha256": self.perception_sha, "bc_iterations": cfg.bc_iterations,
                "privileged": cfg.privileged, "previous_action": cfg.previous_action,
                "nominal_prior": cfg.nominal_prior, "prior_far_coef": cfg.prior_far_coef,
                "prior_near_m": cfg.prior_near_m,
                "teacher_feature_period_ticks": cfg.teacher_feature_period_ticks,
                "teacher_feature_delay_ticks": cfg.teacher_feature_delay_ticks,
                "cost_adv_scale": cfg.cost_adv_scale,
                "position_reward": cfg.position_reward, "position_fine_reward": cfg.position_fine_reward,
                "position_fine_std_m": cfg.position_fine_std_m,
                "init_from": str(cfg.init_from) if cfg.init_from else None,
                "critic_warmup_iterations": cfg.critic_warmup_iterations,
                "device": str(self.device), "processes": self.dist.world, **(extra or {})}
        save_policy(path, self.ac.actor.cpu(), info)
        self.ac.actor.to(self.device)


def train(cfg: PolicyTrainConfig, progress: bool = True) -> dict:
    """Run (or resume) to ``cfg.iterations``; returns the last logged row."""
    trainer = PolicyTrainer(cfg)
    if trainer.dist.main:
        cfg.out_dir.mkdir(parents=True, exist_ok=True)
    ckpt = cfg.out_dir / "checkpoint.pt"
    if ckpt.exists():
        trainer.load(ckpt)
    row = run_chunk(trainer.train_iteration, lambda: trainer.iteration, lambda: trainer.save(ckpt),
                    total=cfg.iterations, out_dir=cfg.out_dir, budget_min=cfg.budget_min,
                    checkpoint_every=cfg.checkpoint_every, desc="policy", progress=progress, dist=trainer.dist,
                    postfix=lambda r: {"ret": f"{r['episode_return']:.0f}", "succ": f"{r['success_rate']:.2f}",
                                       "coll": f"{r['collision_episode_rate']:.2f}",
                                       "sps": f"{r['steps_per_s']:.0f}"})
    trainer.export(cfg.out_dir / "policy.pt")
    return row


def main(argv: list[str] | None = None) -> int:
    import tyro

    from ..distributed import teardown

    cfg = tyro.cli(PolicyTrainConfig, args=argv, prog="cobotguard train policy")
    try:
        row = train(cfg)  # progress and files from rank 0 alone (run_chunk)
    except BaseException:
        teardown(ok=False)
        raise
    teardown()
    if os.environ.get("RANK", "0") == "0":
        print(json.dumps(row))
    return 0
