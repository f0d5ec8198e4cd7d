"""``cobotguard train distill``: the deployable policy, distilled from a privileged teacher (DAgger).

The teacher (``cobotguard train policy --privileged``) is trained by P3O on ground-truth clearances
(``task.privileged_features``): no camera and no perception network, so it trains several times faster than
a policy over the latent, on the GPU or the CPU. The student is the deployable actor of
``cobotguard.learn.policy``: the same observation as the P3O policy, the frozen perception model's latent in
the latent's slot, and it learns the teacher's action at the states that it visits itself (DAgger, Ross et
al. 2011): each control step the executed action is the teacher's mean with probability ``beta`` (1 at the
start, decaying linearly to 0 over ``beta_iterations``) and the student's mean otherwise, plus Gaussian
exploration noise of std ``action_noise`` (actor units) so that the recovery states are visited; the loss is
the squared error between the student's mean and the teacher's mean, both clipped to the action range.
The perception model runs in the loop exactly as in policy training (``task.PolicyTask``).

``student_input="clearance"`` builds the student on the perception model's clearance head instead
(:func:`clearance_student`): its MLP reads the head's prediction of the very features the teacher reads, and
starts as the teacher (its weights copied), so that distillation only has to absorb the head's errors.

Resumable in chunks like the other pipelines (``checkpoint.pt``, ``curves.jsonl``), the student exported to
``policy.pt`` (with the teacher's and the perception model's sha256) at the end of every chunk.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from cobotguard.learn.checkpoint import file_sha256, load_checkpoint, save_checkpoint
from cobotguard.learn.clearance import OCCUPANCY_CUBE_HALF_M
from cobotguard.learn.device import select_device
from cobotguard.learn.perception import PerceptionConfig, PerceptionNet, load_model, save_model
from cobotguard.learn.policy import Actor, PolicyConfig, load_policy, save_policy, with_latent

from ..chunks import run_chunk
from ..perception.representation import perception_proprio
from ..sim.clearance import feature_scale
from ..sim.config import TASKS
from ..sim.env import use_compiled
from ..sim.scene import obstacle_sdf, scene_sdf
from .task import EpisodeTally, PolicyTask, StepTimer, check_run_sizes, task_for


@dataclass(frozen=True)
class DistillConfig:
    """Distillation run (``cobotguard train distill --help``)."""

    teacher: Path = Path("runs/teacher/policy.pt")
    """the privileged teacher's policy file (``cobotguard train policy --privileged``)"""
    perception: Path = Path("models/perception.pt")
    """the frozen perception model whose latent the student reads"""
    out_dir: Path = Path("runs/distill")
    task: str = "default"
    num_envs: int = 4096
    steps_per_env: int = 24
    iterations: int = 200
    """0: no training, the student exported as built (for a clearance student, the teacher on predicted
    clearances: its zero-shot rows)"""
    epochs: int = 2
    minibatches: int = 4
    lr: float = 1e-3
    grad_clip: float = 1.0
    beta_iterations: int = 20
    """the teacher drives with probability 1 -> 0 over these iterations (then the student alone)"""
    action_noise: float = 0.2
    """std of the exploration noise on the executed action [actor units] (the P3O policy's init std)"""
    student_input: str = "latent"
    """latent: an MLP over the latent; clearance: the teacher's MLP over the perception model's predicted
    clearances (:func:`clearance_student`; needs a model with a clearance head of the teacher's input size);
    e2e: Table III's End-to-End row, an MLP over the latent of a perception network of the same architecture,
    randomly initialised and trained by the student's own loss alone (no pretraining; it reads the raw voxels,
    no memory; ``perception`` is ignored, the network is exported beside the policy, its decoder and critic
    heads untrained: score the pair RL only, threshold 0); occupancy: the teacher's MLP over the clearance
    features of the perception model's decoded occupancy (:func:`occupancy_student`,
    ``PolicyConfig.occupancy_input``: the teacher itself at iteration 0, DAgger from there)"""
    occupancy_cube_half_m: float = OCCUPANCY_CUBE_HALF_M
    """an occupancy student's occupied cell as a cube of this half side [m] (``learn.clearance.OccupancySDF``;
    recorded in its ``PolicyConfig``)"""
    occupancy_threshold: float = 0.5
    """an occupancy student's occupied cells: decoded probability at least this (``PolicyConfig``)"""
    occupancy_change_ticks: int = 1
    """an occupancy student's change feature over this many ticks (``PolicyConfig.occupancy_change_ticks``;
    3: the training camera's period)"""
    previous_action: str = "measured"
    """the student's previous-action input (``task.PolicyTask``): measured, the last joint step, as the policy
    service feeds it; own, the executed action (the shipped student, policy-dagger-it188, trained on it)"""
    near_m: float = 0.1
    """a sample is *near* when a collision link is within this of an obstacle or, in Protective mode, the tool
    box is within it of anything collidable (:func:`near_obstacles`); the curves log the action error on those
    samples apart (``action_mse_near``): the decisions that avoid a collision are made there"""
    near_weight: float = 0.0
    """extra loss weight of a near sample (1 + near_weight against 1; the loss is the weighted mean): the
    shipped student's error is 2.5x higher on them, about 16 % of the samples on the default task
    (``bench/student_error.py``, docs/policy.md)"""
    on_nominal: bool = False
    """the student outputs a correction on the nominal law's step, as a ``nominal_prior`` teacher does (it needs
    one): its label is the teacher's own residual, not the sum, and it acts as clip(u_nominal + u). The file
    records ``nominal_prior``; the batched evaluator composes it, and so does the deployed ik (docs/policy.md, "A
    correction on the nominal step"; "The reaching teacher": the sum buries the teacher's correction)"""
    init_from: Path | None = None
    """start the student from this policy file (same latent size) instead of from scratch"""
    hidden: tuple[int, ...] = (256, 128, 64)
    seed: int = 0
    device: str = "auto"
    compile_sim: bool = True
    compile_arm: bool = True
    """on CUDA, also compile the tick's fixed-shape part (``sim.env.use_compiled``; docs/training_sim.md)"""
    checkpoint_every: int = 25
    budget_min: float = 0.0

    def __post_init__(self) -> None:
        check_run_sizes(self, min_iterations=0)  # 0: export the student as built (a clearance student: the teacher)
        if self.beta_iterations < 0 or self.action_noise < 0 or self.lr <= 0:
            raise ValueError("beta_iterations >= 0, action_noise >= 0, lr > 0")
        if self.near_m <= 0 or self.near_weight < 0:
            raise ValueError(f"near_m > 0 and near_weight >= 0, got {self.near_m}, {self.near_weight}")
        if self.student_input not in ("latent", "clearance", "e2e", "occupancy"):
            raise ValueError("student_input must be 'latent', 'clearance', 'e2e' or 'occupancy', got "
                             f"{self.student_input!r}")



def near_clearances(sim, st) -> tuple[torch.Tensor, torch.Tensor]:
    """(body, tool), each (E,) [m]: the collision links' smallest sphere clearance to an obstacle (the table
    left out: the first link's spheres sit on it), and the tool-box corners' smallest distance to an obstacle or
    the table. Ground truth, for the distillation's near rule and ``bench/student_error.py`` only."""
    kin = sim.kin
    centres, radii = kin.spheres(kin.link_transforms(st.q))
    body = (obstacle_sdf(st.scene, centres) - radii).min(-1).values
    return body, scene_sdf(st.scene, st.tool_corners).min(-1).values


def near_obstacles(sim, st, near_m: float, clearances: tuple[torch.Tensor, torch.Tensor] | None = None
                   ) -> torch.Tensor:
    """(E,) bool: :func:`near_clearances`' body clearance under ``near_m``, or, in Protective mode, its tool
    clearance (``clearances``: those of ``st``, if already computed)."""
    body, tool = clearances if clearances is not None else near_clearances(sim, st)
    return (body < near_m) | (st.protective & (tool < near_m))


def clearance_student(teacher: Actor, perception) -> Actor:
    """A deployable actor that is the privileged ``teacher`` on ``perception``'s predicted clearances: its
    :class:`ClearanceFront` holds the perception model's clearance head (and the features' scale), its normalizer,
    MLP and log std are the teacher's. ``perception``: a ``PerceptionNet`` whose clearance head predicts the
    teacher's input (``clearance_dim`` = the teacher's ``latent_dim``), else ValueError."""
    tcfg, pcfg = teacher.cfg, perception.cfg
    if pcfg.clearance_dim != tcfg.latent_dim:
        raise ValueError(f"the perception model's clearance head predicts {pcfg.clearance_dim} features; the "
                         f"teacher reads {tcfg.latent_dim} (train the perception model with its clearance head)")
    cfg = PolicyConfig(**{**tcfg.to_dict(), "latent_dim": pcfg.latent_dim, "clearance_input": tcfg.latent_dim,
                          "clearance_hidden": pcfg.critic_hidden})
    student = Actor(cfg).to(next(teacher.parameters()).device)
    for name in ("norm", "net"):
        getattr(student, name).load_state_dict(getattr(teacher, name).state_dict())
    assert student.front is not None
    student.front.head.load_state_dict(perception.clearance_head.state_dict())
    with torch.no_grad():
        student.log_std.copy_(teacher.log_std)
        student.front.scale.copy_(feature_scale(tcfg.latent_dim // 5, student.front.scale.device))
    return student


def occupancy_student(teacher: Actor, cube_half_m: float = OCCUPANCY_CUBE_HALF_M, threshold: float = 0.5,
                      change_ticks: int = 1) -> Actor:
    """A deployable actor that is the privileged ``teacher`` on the clearance features of the perception model's
    decoded occupancy (``PolicyConfig.occupancy_input``: the batched evaluator and the policy service compute
    them, ``cobotguard.learn.clearance.OccupancyFeatures``): the teacher's normalizer, MLP and log std as they
    are. ValueError unless the teacher reads those features (its ``latent_dim`` is their number)."""
    from cobotguard.learn.clearance import feature_dim

    tcfg = teacher.cfg
    if tcfg.latent_dim != feature_dim() or tcfg.clearance_input:
        raise ValueError(f"the teacher reads {tcfg.latent_dim} values; the occupancy features are {feature_dim()}")
    student = Actor(PolicyConfig(**{**tcfg.to_dict(), "occupancy_input": True, "occupancy_cube_half_m": cube_half_m,
                                 "occupancy_threshold": threshold, "occupancy_change_ticks": change_ticks}))
    student.load_state_dict(teacher.state_dict())
    return student.to(next(teacher.parameters()).device)


class Distiller:
    def __init__(self, cfg: DistillConfig):
        self.cfg = cfg
        self.device = select_device(cfg.device)
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.teacher, self.teacher_info = load_policy(cfg.teacher, self.device, allow_privileged=True)
        if not self.teacher_info.get("privileged"):
            raise ValueError(f"{cfg.teacher}: not a privileged teacher (train it with --privileged)")
        self.teacher.requires_grad_(False)
        self.e2e = cfg.student_input == "e2e"
        if self.e2e:  # the End-to-End row: an untrained network of the same architecture, learnt by this loss
            perception = PerceptionNet(PerceptionConfig(representation="input")).to(self.device)
            info = {"camera_stride": TASKS[cfg.task].camera.stride,
                    "camera_period_steps": TASKS[cfg.task].camera.period_steps}
        else:
            perception, info = load_model(cfg.perception, self.device)
            perception.requires_grad_(False)
        self.perception, self.perception_info = perception, info
        tcfg = self.teacher.cfg
        if cfg.student_input == "clearance":
            self.student = clearance_student(self.teacher, perception)
            self.policy_cfg = self.student.cfg
        elif cfg.student_input == "occupancy":
            if perception.cfg.representation != "collidable":
                raise ValueError(f"{cfg.perception}: a {perception.cfg.representation!r} model; the occupancy "
                                 "features need the decoded collidable occupancy")
            self.student = occupancy_student(self.teacher, cfg.occupancy_cube_half_m, cfg.occupancy_threshold,
                                             cfg.occupancy_change_ticks)
            self.policy_cfg = self.student.cfg
        else:
            self.policy_cfg = PolicyConfig(latent_dim=perception.cfg.latent_dim, hidden=tuple(cfg.hidden),
                                           action_scale_rad=tcfg.action_scale_rad, action_clip=tcfg.action_clip,
                                           init_std=float(self.teacher.log_std.exp().mean()))
            self.student = Actor(self.policy_cfg).to(self.device)
        if cfg.init_from is not None:
            init, _ = load_policy(cfg.init_from, self.device)
            if init.cfg != self.policy_cfg:
                raise ValueError(f"{cfg.init_from}: policy config {init.cfg} != the student's {self.policy_cfg}")
            self.student.load_state_dict(init.state_dict())
        params = [p for p in self.student.parameters() if p.requires_grad]
        if self.e2e:
            params += list(perception.parameters())
        self.opt = torch.optim.Adam(params, lr=cfg.lr)
        task = task_for(TASKS[cfg.task], info)
        if cfg.compile_sim and self.device.type == "cuda":
            use_compiled(camera=True, arm=cfg.compile_arm)
        self.env = PolicyTask(task, cfg.num_envs, self.device, self.policy_cfg, perception, self.gen,
                              teacher_obs=True, previous_action=cfg.previous_action,
                              teacher_previous_action=self.teacher_info.get("previous_action", "own"))
        self.teacher_prior = bool(self.teacher_info.get("nominal_prior"))
        if cfg.on_nominal and not self.teacher_prior:
            raise ValueError(f"on_nominal needs a teacher trained with --nominal-prior; {cfg.teacher} was not")
        if cfg.student_input == "occupancy" and self.teacher_prior and not cfg.on_nominal:
            raise ValueError("an occupancy student starts as its teacher, a correction on the nominal step: "
                             "distill it --on-nominal")
        self.perception_sha = None if self.e2e else file_sha256(cfg.perception)
        self.teacher_sha = file_sha256(cfg.teacher)
        self.iteration = 0
        self.env_steps = 0

    # --------------------------------------------------------------------------------------- checkpoints
    def save(self, path: Path) -> None:
        """``path`` (the student, its optimizer, the counters); an End-to-End student's network in
        ``checkpoint-e2e.pt`` beside it and its two Adam moments in one file each, so that every file stays under
        the 16 MiB one device call brings back (in one file they were 23 MB, which the call of 2026-12-22 could
        not bring back)."""
        opt = self.opt.state_dict()
        n_student = len(opt["param_groups"][0]["params"]) - (len(list(self.perception.parameters())) if self.e2e
                                                              else 0)
        mine = {k: v for k, v in opt["state"].items() if k < n_student}
        save_checkpoint(path, {"student": self.student.state_dict(), "opt": {**opt, "state": mine},
                               "iteration": self.iteration, "env_steps": self.env_steps,
                               "config": json.loads(json.dumps(asdict(self.cfg), default=str))})
        if self.e2e:
            theirs = {k: v for k, v in opt["state"].items() if k >= n_student}
            save_checkpoint(_e2e_part(path), {"perception": self.perception.state_dict(),
                                              "iteration": self.iteration,
                                              "steps": {k: v["step"] for k, v in theirs.items()}})
            for m in _MOMENTS:
                save_checkpoint(_e2e_part(path, m), {k: v[m] for k, v in theirs.items()})

    def load(self, path: Path) -> None:
        ck = load_checkpoint(path, map_location=self.device, weights_only=False)
        self.student.load_state_dict(ck["student"])
        opt = ck["opt"]
        if self.e2e:
            part = load_checkpoint(_e2e_part(path), map_location=self.device, weights_only=False)
            if part["iteration"] != ck["iteration"]:
                raise ValueError(f"{_e2e_part(path)}: iteration {part['iteration']}, {path}: {ck['iteration']}")
            self.perception.load_state_dict(part["perception"])
            moments = {m: load_checkpoint(_e2e_part(path, m), map_location=self.device) for m in _MOMENTS}
            theirs = {k: {"step": step, **{m: moments[m][k] for m in _MOMENTS}} for k, step in part["steps"].items()}
            opt = {**opt, "state": {**opt["state"], **theirs}}
        self.opt.load_state_dict(opt)
        self.iteration, self.env_steps = ck["iteration"], ck["env_steps"]
        self.gen.manual_seed(self.cfg.seed + self.iteration)

    def beta(self) -> float:
        n = self.cfg.beta_iterations
        return 0.0 if n <= 0 or self.iteration >= n else 1.0 - self.iteration / n

    # --------------------------------------------------------------------------------------- one iteration
    @torch.no_grad()
    def rollout(self) -> tuple[torch.Tensor, torch.Tensor, dict]:
        cfg, env = self.cfg, self.env
        beta = self.beta()
        clip = self.policy_cfg.action_clip
        obs_buf, label_buf, near_buf, vox_buf, prop_buf = [], [], [], [], []
        tally = EpisodeTally()
        timer = StepTimer(self.device)
        for _ in range(cfg.steps_per_env):
            obs = env.obs
            self.student.update_norm(obs)
            if cfg.on_nominal:  # labels and actions both corrections on the nominal step
                u_teacher = self.teacher(env.teacher_obs).clamp(-clip, clip)
            else:
                u_teacher = env.teacher_action(self.teacher, self.teacher_prior)
            u_student = self.student(obs)
            drive = torch.rand(env.E, 1, device=self.device, generator=self.gen) < beta
            u = torch.where(drive, u_teacher, u_student)
            if cfg.on_nominal:
                u = env.nominal_u() + u
            if cfg.action_noise > 0:
                u = u + cfg.action_noise * torch.randn(u.shape, device=self.device, generator=self.gen)
            obs_buf.append(obs)
            label_buf.append(u_teacher)
            near_buf.append(near_obstacles(env.sim, env.state, cfg.near_m))
            if self.e2e:  # what the network read, to learn it again with gradients in the update
                vox_buf.append(env.state.voxels)
                prop_buf.append(perception_proprio(env.state))
            with timer:  # the sim's share of the loop, on CUDA by events: no sync each step
                tr = env.step(u)
            tally.add(tr)
        self.env_steps += cfg.steps_per_env * cfg.num_envs
        self._e2e_inputs = (torch.cat(vox_buf), torch.cat(prop_buf)) if self.e2e else None
        self._near = torch.cat(near_buf)
        return torch.cat(obs_buf), torch.cat(label_buf), {**tally.rates(), "sim_s": timer.total_s(), "beta": beta}

    def update(self, obs: torch.Tensor, labels: torch.Tensor) -> dict:
        """Epochs of minibatch steps on the rollout, on the weighted mean of the samples' action errors
        (``near_weight``); returns the unweighted errors as they were before each step, averaged over the
        minibatches of all epochs: ``action_mse`` over all samples, ``action_mse_near`` over the near ones
        (NaN without any), and the near samples' share ``near_fraction``."""
        cfg = self.cfg
        clip = self.policy_cfg.action_clip
        near = self._near.float()
        weight = 1.0 + cfg.near_weight * near
        sums: list[torch.Tensor] = []  # per minibatch: mean error, summed near error, near count (read once)
        for _ in range(cfg.epochs):
            perm = torch.randperm(obs.shape[0], device=self.device, generator=self.gen)
            for idx in perm.chunk(cfg.minibatches):
                x = obs[idx]
                if self.e2e:  # the latent again, now with gradients into the network
                    vox, prop = (t[idx] for t in self._e2e_inputs)
                    latent = self.perception(vox, torch.zeros_like(vox, dtype=prop.dtype), prop)[0]
                    x = with_latent(x, latent)
                err = ((self.student(x).clamp(-clip, clip) - labels[idx]) ** 2).sum(-1)
                w = weight[idx]
                loss = (w * err).sum() / w.sum()
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.student.parameters(), cfg.grad_clip)
                if self.e2e:
                    torch.nn.utils.clip_grad_norm_(self.perception.parameters(), cfg.grad_clip)
                self.opt.step()
                e = err.detach()
                sums.append(torch.stack([e.mean(), (e * near[idx]).sum(), near[idx].sum()]))
        per = torch.stack(sums)
        mse, near_err, n_near, fraction = torch.stack([per[:, 0].mean(), per[:, 1].sum(), per[:, 2].sum(),
                                                       near.mean()]).tolist()  # one read-back
        return {"action_mse": mse, "action_mse_near": near_err / n_near if n_near else float("nan"),
                "near_fraction": fraction}

    def train_iteration(self) -> dict:
        t0 = time.perf_counter()
        obs, labels, stats = self.rollout()
        t1 = time.perf_counter()
        errors = self.update(obs, labels)
        t2 = time.perf_counter()
        self.iteration += 1
        return {"iteration": self.iteration, "env_steps": self.env_steps, **errors, **stats,
                "steps_per_s": obs.shape[0] / (t2 - t0), "rollout_s": t1 - t0, "update_s": t2 - t1}

    def export(self, path: Path, extra: dict | None = None) -> None:
        cfg = self.cfg
        info = {"iterations": self.iteration, "env_steps": self.env_steps, "task": cfg.task, "seed": cfg.seed,
                "num_envs": cfg.num_envs, "steps_per_env": cfg.steps_per_env, "method": "dagger",
                "perception": str(cfg.perception), "perception_sha256": self.perception_sha,
                "teacher": str(cfg.teacher), "teacher_sha256": self.teacher_sha,
                "teacher_train": {k: v for k, v in self.teacher_info.items() if k != "device"},
                "beta_iterations": cfg.beta_iterations, "action_noise": cfg.action_noise,
                "near_m": cfg.near_m, "near_weight": cfg.near_weight,
                "student_input": cfg.student_input, "previous_action": cfg.previous_action,
                "nominal_prior": cfg.on_nominal, "device": str(self.device), **(extra or {})}
        if self.e2e:  # the pair is the row: the network beside the policy, its sha256 in the policy file
            net = path.parent / "perception.pt"
            save_model(net, self.perception, {"method": "e2e", "iterations": self.iteration,
                                              "camera_stride": self.perception_info["camera_stride"],
                                              "camera_period_steps": self.perception_info["camera_period_steps"],
                                              "note": "End-to-End row: decoder and critic heads untrained"})
            info = {**info, "perception": str(net), "perception_sha256": file_sha256(net)}
        save_policy(path, self.student.cpu(), info)
        self.student.to(self.device)


_MOMENTS = ("exp_avg", "exp_avg_sq")


def _e2e_part(path: Path, moment: str = "") -> Path:
    """An End-to-End checkpoint's other files: ``checkpoint-e2e.pt``, ``checkpoint-e2e-exp_avg.pt``, ..."""
    return path.with_name(f"{path.stem}-e2e{'-' + moment if moment else ''}{path.suffix}")


def distill(cfg: DistillConfig, progress: bool = True) -> dict:
    """Run (or resume) to ``cfg.iterations``; returns the last logged row."""
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    d = Distiller(cfg)
    ckpt = cfg.out_dir / "checkpoint.pt"
    if ckpt.exists():
        d.load(ckpt)
    row = run_chunk(d.train_iteration, lambda: d.iteration, lambda: d.save(ckpt), total=cfg.iterations,
                    out_dir=cfg.out_dir, budget_min=cfg.budget_min, checkpoint_every=cfg.checkpoint_every,
                    desc="distill", progress=progress,
                    postfix=lambda r: {"mse": f"{r['action_mse']:.3f}", "near": f"{r['action_mse_near']:.3f}",
                                       "beta": f"{r['beta']:.2f}",
                                       "coll": f"{r['collision_episode_rate']:.2f}",
                                       "sps": f"{r['steps_per_s']:.0f}"})
    d.export(cfg.out_dir / "policy.pt")
    return row


def main(argv: list[str] | None = None) -> int:
    import tyro

    cfg = tyro.cli(DistillConfig, args=argv, prog="cobotguard train distill")
    row = distill(cfg)
    print(json.dumps(row))
    return 0
