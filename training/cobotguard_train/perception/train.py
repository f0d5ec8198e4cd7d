"""``cobotguard train perception``: the encoder-decoder and safety critic (Section III-D-3), trained on rollouts
of the deployed nominal controller simulated on the device as training goes (no dataset crosses machines).

Each iteration rolls ``unroll`` control steps of ``num_envs`` envs of the batched simulator under the nominal
controller (the critic estimates *its* future violations, Eq. 1), then trains the recurrent model over that
window, its own occupancy prediction fed back step to step (BPTT within the window, carried detached across
windows, zeroed when an episode starts):
- occupancy: binary cross-entropy on the collidable-occupancy label (obstacles and table; robot and tool
  never; occluded obstacles kept), the rare occupied cells weighted by ``occ_pos_weight``; a Table III
  ablation (``model.representation`` ``input`` or ``map``, ``representation.py``) reconstructs what it reads
  instead, without memory of its own;
- critics: value iteration on Eq. 2, V(s) = c(s) + (1 - c(s)) gamma V(s'), for the body (collision) and the tool
  (tool-region violation: 0 in Engage, where the tool may touch), with lambda-returns over the window and a
  Polyak-averaged target network; at an episode's end the target bootstraps from the final state itself.
Resumable: a checkpoint (model, target, optimizer, generator, counters) after every ``checkpoint_every``
iterations and when the ``budget_min`` wall-clock budget of a chunk runs out; curves go to ``curves.jsonl``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from cobotguard.learn.checkpoint import load_checkpoint, save_checkpoint
from cobotguard.learn.device import select_device
from cobotguard.learn.perception import (
    PerceptionConfig,
    PerceptionNet,
    load_model,
    save_model,
)

from ..chunks import resume_stream, run_chunk
from ..sim.clearance import entity_columns, feature_scale, privileged_feature_dim, privileged_features
from ..sim.config import TASKS
from ..sim.env import BatchedSim, use_compiled
from ..sim.nominal import BatchedNominal, nominal_action
from .representation import SceneInput, near_robot, perception_proprio


@dataclass(frozen=True)
class PerceptionTrainConfig:
    """Perception training run (``cobotguard train perception --help``)."""

    out_dir: Path = Path("runs/perception")
    task: str = "default"
    """training distribution (cobotguard_train.sim.config.TASKS)"""
    num_envs: int = 1024
    camera_period: int = 3
    """render every n-th control step: 3 = 16.7 Hz, the deployed camera's ~15 Hz (the recurrent memory then
    learns to hold between frames, as it must on the bus)"""
    camera_stride: float = 0.0
    """camera ray stride in pixels; 0 keeps the task's (1.5). A coarser one trains faster (see docs/training_sim.md)"""
    camera_latency: int = 0
    """ticks from a frame's render to its delivery (``camera.latency_steps``, < camera_period; the deployed stack
    takes ~2, docs/training_sim.md); the model file records it and the policy trains with the same"""
    unroll: int = 16
    """control steps per iteration: the BPTT window of the recurrent prediction"""
    iterations: int = 2000
    """total iterations of the run (a resumed run continues to this number)"""
    lr: float = 3e-4
    gamma: float = 0.99
    """critic discount per 50 Hz tick: V >= 0.8 then flags a violation ~0.44 s ahead (log 0.8 / log gamma ticks)"""
    lam: float = 0.9
    """lambda of the critic's lambda-returns over the window"""
    target_tau: float = 0.01
    occ_pos_weight: float = 4.0
    near_weight: float = 8.0
    """extra loss weight of obstacle cells within ``near_m`` of the robot's collision spheres: the cells the
    avoidance depends on, rare, and next to robot points the model must filter out (without it the model learns
    to clear everything near the robot, obstacles included)"""
    near_m: float = 0.1
    epochs: int = 2
    """passes over each rollout (the simulator is the costly part: learning more from each frame is cheap)"""
    minibatches: int = 2
    """env groups per pass; each is one optimizer step over the whole window (epochs x minibatches steps per
    iteration)"""
    critic_weight: float = 2.0
    clearance_weight: float = 1.0
    """weight of the auxiliary clearance loss: a head regresses, from the latent and the proprioception, the
    ground-truth clearance features of the links and the tool corners (``sim/clearance.py``, the privileged
    teacher's observation), so that the latent the policy reads carries them. 0: no head (the paper's model)"""
    clearance_near_m: float = 0.2
    """links and corners closer than this to the scene weigh ``clearance_near_weight`` times more in that loss"""
    clearance_near_weight: float = 4.0
    grad_clip: float = 1.0
    seed: int = 0
    device: str = "auto"
    compile: bool = False
    compile_sim: bool = True
    """on CUDA, route the camera's ray tests through torch.compile (2.7x the simulator's speed at 4096 envs,
    docs/training_sim.md); ignored on the CPU"""
    compile_arm: bool = True
    """on CUDA, also compile the tick's fixed-shape part (``sim.env.use_compiled``; docs/training_sim.md)"""
    compile_nominal: bool = False
    """on CUDA, the nominal law's DLS iteration through torch.compile (``BatchedNominal(compiled=True)``; it drives
    every rollout tick here): off until ``bench/nominal_solve.py`` has measured it on a GPU"""
    checkpoint_every: int = 100
    budget_min: float = 0.0
    """stop (after a checkpoint) once this many wall-clock minutes have passed; 0 = no limit"""
    init_from: Path | None = None
    """start a new run from this model file's weights (not its optimizer): e.g. a candidate model"""
    model: PerceptionConfig = field(default_factory=PerceptionConfig)

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; known: {sorted(TASKS)}")
        if self.num_envs < 1 or self.unroll < 2 or self.iterations < 1 or self.camera_period < 1:
            raise ValueError("num_envs >= 1, unroll >= 2, iterations >= 1 and camera_period >= 1")
        if not 0 <= self.camera_latency < self.camera_period:
            raise ValueError(f"camera_latency must be in [0, camera_period = {self.camera_period}), got "
                             f"{self.camera_latency}")
        if not (0 < self.gamma < 1 and 0 <= self.lam <= 1 and 0 < self.target_tau <= 1):
            raise ValueError("gamma in (0, 1), lam in [0, 1], target_tau in (0, 1]")
        if self.epochs < 1 or self.minibatches < 1 or self.minibatches > self.num_envs:
            raise ValueError("epochs >= 1 and 1 <= minibatches <= num_envs")
        if self.near_weight < 0 or self.near_m < 0:
            raise ValueError("near_weight and near_m must be >= 0")
        if self.clearance_weight < 0 or self.clearance_near_weight < 1:
            raise ValueError("clearance_weight >= 0 and clearance_near_weight >= 1")


def observation(state) -> tuple[torch.Tensor, torch.Tensor]:
    """State -> (voxels (E, X, Y, Z) uint8, proprio (E, P)); the joint history is the sim's (newest first)."""
    return state.voxels, perception_proprio(state)


def lambda_targets(c: torch.Tensor, v_next: torch.Tensor, end: torch.Tensor, v_self: torch.Tensor,
                   gamma: float, lam: float) -> torch.Tensor:
    """Eq. 2 with lambda-returns over a window, per critic.

    c (T, E, K) costs of s_t; v_next (T, E, K) target-network values of s_{t+1}; end (T, E) bool: s_t is the
    last state of its episode (then s_t bootstraps from itself, v_self (T, E, K)). Returns y (T, E, K):
    y_t = c_t + (1 - c_t) gamma [(1 - lam) V(s_{t+1}) + lam y_{t+1}], and y_{T-1} uses V(s_T) alone."""
    T = c.shape[0]
    y = torch.empty_like(c)
    nxt = v_next[T - 1]
    for t in range(T - 1, -1, -1):
        boot = v_next[t] if t == T - 1 else (1.0 - lam) * v_next[t] + lam * nxt
        boot = torch.where(end[t].unsqueeze(-1), v_self[t], boot)
        y[t] = c[t] + (1.0 - c[t]) * gamma * boot
        nxt = y[t]
    return y


def iou(pred: torch.Tensor, label: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """Intersection over union of two bool grids, over the cells in ``mask`` (all if None)."""
    if mask is not None:
        pred, label = pred & mask, label & mask
    union = (pred | label).sum().item()
    return float((pred & label).sum().item() / union) if union else float("nan")


class PerceptionTrainer:
    def __init__(self, cfg: PerceptionTrainConfig):
        self.cfg = cfg
        self.device = select_device(cfg.device)
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        task = TASKS[cfg.task]
        cam_cfg = dataclasses.replace(task.camera, period_steps=cfg.camera_period, latency_steps=cfg.camera_latency)
        if cfg.camera_stride > 0:
            cam_cfg = dataclasses.replace(cam_cfg, stride=cfg.camera_stride)
        task = dataclasses.replace(task, camera=cam_cfg)
        if cfg.compile_sim and self.device.type == "cuda":
            use_compiled(camera=True, arm=cfg.compile_arm)
        self.sim = BatchedSim(task, cfg.num_envs, self.device)
        self.nominal = BatchedNominal(self.sim.kin, dt_s=self.sim.cfg.control_dt_s,
                                      compiled=cfg.compile_nominal and self.device.type == "cuda")
        model_cfg = cfg.model
        if cfg.clearance_weight > 0:
            n_feat = privileged_feature_dim(self.sim.kin)
            if model_cfg.clearance_dim not in (0, n_feat):
                raise ValueError(f"the clearance head has {n_feat} outputs, the model config says "
                                 f"{model_cfg.clearance_dim}")
            model_cfg = dataclasses.replace(model_cfg, clearance_dim=n_feat)
        self.n_entities = model_cfg.clearance_dim // 5
        self.scale = feature_scale(self.n_entities, self.device)
        self.model = PerceptionNet(model_cfg).to(self.device)
        if cfg.init_from is not None:
            init, _ = load_model(cfg.init_from, self.device)
            missing, unexpected = self.model.load_state_dict(init.state_dict(), strict=False)
            if unexpected or any(not k.startswith("clearance_head.") for k in missing):
                raise ValueError(f"{cfg.init_from} does not fit this model: missing {missing}, unexpected "
                                 f"{unexpected}")  # a new clearance head alone may start from scratch
        self.target = PerceptionNet(model_cfg).to(self.device)
        self.target.load_state_dict(self.model.state_dict())
        self.target.requires_grad_(False)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.iteration = 0
        self.frames = 0
        self.state = self.sim.reset(self.gen)
        self.prev_occ = torch.zeros(cfg.num_envs, *self.sim.dims, device=self.device)
        self.scene_input = SceneInput(model_cfg.representation, self.sim)
        self.recurrent = model_cfg.representation == "collidable"  # the ablations read no prediction of their own
        self.map = self.scene_input.initial(cfg.num_envs)  # the Mapping + AE ablation's map, carried like the sim
        self.prev_clearance: torch.Tensor | None = None
        self.step_fn = self.model
        if cfg.compile:
            self.step_fn = torch.compile(self.model)

    # --------------------------------------------------------------------------------------- checkpoints
    # A checkpoint is a folder of parts, each well under 16 MiB (what one device call can bring back per file):
    # model, target, the two Adam moments, and the counters / generator / config.
    def save(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        opt = self.opt.state_dict()
        moments = {k: {n: v[n] for n in ("exp_avg", "exp_avg_sq")} for k, v in opt["state"].items()}
        steps = {k: v["step"] for k, v in opt["state"].items()}
        save_checkpoint(folder / "model.pt", self.model.state_dict())
        save_checkpoint(folder / "target.pt", self.target.state_dict())
        for n in ("exp_avg", "exp_avg_sq"):
            save_checkpoint(folder / f"adam_{n}.pt", {k: m[n] for k, m in moments.items()})
        save_checkpoint(folder / "meta.pt", {"iteration": self.iteration, "frames": self.frames,
                                             "gen": self.gen.get_state().cpu(), "config": asdict(self.cfg),
                                             "model_config": self.model.cfg.to_dict(), "adam_steps": steps,
                                             "param_groups": opt["param_groups"]})

    def load(self, folder: Path) -> None:
        dev = self.device
        meta = load_checkpoint(folder / "meta.pt", weights_only=False)
        self.model.load_state_dict(load_checkpoint(folder / "model.pt", map_location=dev))
        self.target.load_state_dict(load_checkpoint(folder / "target.pt", map_location=dev))
        parts = [folder / f"adam_{n}.pt" for n in ("exp_avg", "exp_avg_sq")]
        if all(p.exists() for p in parts):  # else (a chunk that brought back only the weights) Adam restarts
            m = {n: load_checkpoint(p, map_location=dev) for n, p in zip(("exp_avg", "exp_avg_sq"), parts)}
            state = {k: {"step": meta["adam_steps"][k], "exp_avg": m["exp_avg"][k],
                         "exp_avg_sq": m["exp_avg_sq"][k]} for k in meta["adam_steps"]}
            self.opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
        self.iteration, self.frames = meta["iteration"], meta["frames"]
        resume_stream(self.gen, meta["gen"], self.cfg.seed + self.iteration)

    # --------------------------------------------------------------------------------------- rollouts
    @torch.no_grad()
    def rollout(self) -> dict[str, torch.Tensor]:
        """``unroll + 1`` steps of the nominal controller: observations, labels, costs and episode starts."""
        cfg = self.cfg
        keys = ("voxels", "proprio", "occupancy", "occluded", "near", "cost", "start", "end")
        if self.n_entities:
            keys += ("clearance",)
        buf: dict[str, list] = {k: [] for k in keys}
        for _ in range(cfg.unroll + 1):
            prev_done = self.state.done
            self.state = self.sim.step(self.state, nominal_action(self.sim, self.state, self.nominal), self.gen,
                                       auto_reset=False)
            st = self.state
            vox, prop = observation(st)
            if self.scene_input.kind == "map":
                vox, _, self.map = self.scene_input.inputs(st, self.scene_input.forget(self.map, prev_done),
                                                           fresh=prev_done)
            label = self.scene_input.target(st, vox)
            c_body = st.costs["collision"]
            c_tool = st.costs["tool_violation"] * st.protective.float()
            near = near_robot(self.sim.kin, st.q, self.sim.centres, self.sim.dims, cfg.near_m) & st.occupancy
            for k, v in (("voxels", vox), ("proprio", prop), ("occupancy", label),
                         ("occluded", st.occluded), ("near", near), ("cost", torch.stack([c_body, c_tool], -1)),
                         ("start", prev_done), ("end", st.done)):
                buf[k].append(v)
            if self.n_entities:
                feats, self.prev_clearance = privileged_features(self.sim, st, self.prev_clearance, prev_done)
                buf["clearance"].append(feats)
            self.state = self.sim.reset_done(st, self.gen)  # the next step starts the new episodes
        self.frames += cfg.unroll * cfg.num_envs
        return {k: torch.stack(v) for k, v in buf.items()}

    # --------------------------------------------------------------------------------------- learning
    def train_iteration(self) -> dict[str, float]:
        """One rollout, then ``epochs`` x ``minibatches`` optimizer steps over it (each over a group of envs,
        the whole window unrolled); the recurrent memory carried to the next window is the last pass's."""
        cfg = self.cfg
        d = self.rollout()
        E = cfg.num_envs
        prev0 = self.prev_occ
        carried = torch.empty_like(prev0)
        metrics: dict[str, float] = {}
        for epoch in range(cfg.epochs):
            perm = torch.randperm(E, device=self.device, generator=self.gen)
            for idx in perm.chunk(cfg.minibatches):
                last, m = self._learn({k: v[:, idx] for k, v in d.items()}, prev0[idx])
                if epoch == cfg.epochs - 1:
                    carried[idx] = last
                for k, v in m.items():
                    metrics[k] = metrics.get(k, 0.0) + v / (cfg.epochs * cfg.minibatches)
        self.prev_occ = carried
        self.iteration += 1
        return {"iteration": self.iteration, "frames": self.frames, **metrics,
                "collision_rate": d["cost"][:cfg.unroll, :, 0].mean().item(),
                "tool_rate": d["cost"][:cfg.unroll, :, 1].mean().item()}

    def _learn(self, d: dict[str, torch.Tensor], prev: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """One optimizer step over the window ``d`` of a group of envs from memory ``prev``; returns the
        memory after the window (detached) and the step's metrics."""
        cfg = self.cfg
        T = cfg.unroll
        logits_all, critic_all, v_tgt, clear_all = [], [], [], []
        for t in range(T + 1):
            prev = torch.where(d["start"][t][:, None, None, None], torch.zeros_like(prev), prev)
            if t < T:
                latent, logits, critic = self.step_fn(d["voxels"][t], prev, d["proprio"][t])
                logits_all.append(logits)
                critic_all.append(critic)
                if self.n_entities:
                    clear_all.append(self.model.clearance(latent, d["proprio"][t]))
            with torch.no_grad():
                _, _, v = self.target(d["voxels"][t], prev.detach(), d["proprio"][t])
                v_tgt.append(v)
            if t < T and self.recurrent:
                prev = torch.sigmoid(logits)
        logits = torch.stack(logits_all)
        critic = torch.stack(critic_all)
        v_tgt = torch.stack(v_tgt)
        label = d["occupancy"][:T].float()
        weight = 1.0 + (cfg.occ_pos_weight - 1.0) * label + cfg.near_weight * d["near"][:T].float()
        loss_occ = F.binary_cross_entropy_with_logits(logits, label, weight=weight) / weight.mean()
        with torch.no_grad():
            y = lambda_targets(d["cost"][:T], v_tgt[1:], d["end"][:T], v_tgt[:T], cfg.gamma, cfg.lam)
        loss_critic = F.binary_cross_entropy(critic.clamp(1e-6, 1 - 1e-6), y)
        loss = loss_occ + cfg.critic_weight * loss_critic
        if self.n_entities:
            loss_clear, clear_mae = self._clearance_loss(torch.stack(clear_all), d["clearance"][:T])
            loss = loss + cfg.clearance_weight * loss_clear
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.opt.step()
        with torch.no_grad():
            for p_t, p in zip(self.target.parameters(), self.model.parameters()):
                p_t.lerp_(p, cfg.target_tau)
            pred = logits > 0
            lab = label > 0.5
            occl = d["occluded"][:T]
            near = d["near"][:T]
            n_near = near.sum().item()
            metrics = {
                "loss": loss.item(), "loss_occupancy": loss_occ.item(), "loss_critic": loss_critic.item(),
                "grad_norm": float(gnorm), "iou": iou(pred, lab), "iou_visible": iou(pred, lab, ~occl),
                "iou_occluded": iou(pred, lab, occl),
                "near_recall": (pred & near).sum().item() / n_near if n_near else float("nan"),
                "v_body_mean": critic[..., 0].mean().item(), "v_tool_mean": critic[..., 1].mean().item(),
                "target_body_mean": y[..., 0].mean().item(),
            }
            if self.n_entities:
                metrics["loss_clearance"] = loss_clear.item()
                metrics["clearance_mae_near_m"] = clear_mae
        return prev.detach(), metrics

    def _clearance_loss(self, pred: torch.Tensor, feats: torch.Tensor) -> tuple[torch.Tensor, float]:
        """Smooth-L1 between the head's output and the scaled ground-truth features (T, E, F), the links and
        corners near the scene weighted up; and the mean absolute clearance error [m] of those near ones."""
        cfg, n = self.cfg, self.n_entities
        clear = feats[..., :n]
        near = clear < cfg.clearance_near_m
        w = entity_columns(1.0 + (cfg.clearance_near_weight - 1.0) * near.float())
        per = F.smooth_l1_loss(pred, feats / self.scale, reduction="none")
        loss = (per * w).sum() / w.sum()
        with torch.no_grad():
            err = (pred[..., :n] * self.scale[:n] - clear).abs()
            mae = float(err[near].mean()) if near.any() else float("nan")
        return loss, mae


def train(cfg: PerceptionTrainConfig, progress: bool = True) -> dict:
    """Run (or resume) to ``cfg.iterations``; returns the last logged row."""
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    trainer = PerceptionTrainer(cfg)
    ckpt = cfg.out_dir / "checkpoint"
    if (ckpt / "meta.pt").exists():
        trainer.load(ckpt)
    row = run_chunk(trainer.train_iteration, lambda: trainer.iteration, lambda: trainer.save(ckpt),
                    total=cfg.iterations, out_dir=cfg.out_dir, budget_min=cfg.budget_min,
                    checkpoint_every=cfg.checkpoint_every, desc="perception", progress=progress,
                    postfix=lambda r: {"occ": f"{r['loss_occupancy']:.3f}", "iou": f"{r['iou']:.2f}",
                                       "critic": f"{r['loss_critic']:.3f}",
                                       "clear": f"{r.get('clearance_mae_near_m', float('nan')):.3f}"})
    info = {"iterations": trainer.iteration, "frames": trainer.frames, "task": cfg.task, "seed": cfg.seed,
            "camera_stride": trainer.sim.cfg.camera.stride, "camera_period_steps": cfg.camera_period,
            "camera_latency_steps": cfg.camera_latency,
            "gamma": cfg.gamma, "lam": cfg.lam, "num_envs": cfg.num_envs, "unroll": cfg.unroll, "lr": cfg.lr,
            "epochs": cfg.epochs, "minibatches": cfg.minibatches, "occ_pos_weight": cfg.occ_pos_weight,
            "near_weight": cfg.near_weight, "near_m": cfg.near_m, "clearance_weight": cfg.clearance_weight,
            "representation": trainer.model.cfg.representation,
            "init_from": str(cfg.init_from) if cfg.init_from else None,
            "device": str(trainer.device)}
    save_model(cfg.out_dir / "perception.pt", trainer.model, info)
    return row


def main(argv: list[str] | None = None) -> int:
    import tyro

    cfg = tyro.cli(PerceptionTrainConfig, args=argv, prog="cobotguard train perception")
    row = train(cfg)
    print(json.dumps(row))
    return 0
