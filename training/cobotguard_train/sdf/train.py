"""``cobotguard train sdf``: the learned SDF of the baselines' third perception variant (ReDSDF,
``cobotguard.learn.sdf``), from obstacle clusters of the MuJoCo sim's camera (``collect.py``).

    cobotguard train sdf --out-dir runs/sdf   # the shipped recipe: 1600 scenes, 5500 iterations, hidden 128

Runs on the CPU: the data comes from MuJoCo ray casting and the scipy hull pipeline (``collect.py``, resumable
shards under ``data_dir``); only the network's step is torch, which would move to a GPU unchanged, but the
model is small enough that a CPU trains it in minutes. Scenes are split by index: scene ``s`` is held out for
validation when ``s % val_every == 0``.

Per iteration: ``batch_clusters`` training clusters, each with ``SDF_POINTS`` points drawn afresh from all its
observed points (``sample_cluster``: an augmentation the fixed stored draw would not give) and ``batch_queries``
of its stored query points. Loss (ReDSDF, Liu et al. 2022; docs/baselines.md):

    L = mean((d - d*)^2) / unit^2  +  w_n mean_{|d*| < near}(1 - cos(grad d, n*))  +  w_rho mean(rho)

with ``unit`` = ``mse_unit_m`` (1 cm: in metres^2 the distance term of cm-sized objects is ~1e-5 and the other
two terms swamp it), the normal term through double back-propagation (``create_graph``). Adam with a cosine
decay of the learning rate; a resumable ``checkpoint.pt`` (net, optimizer, generator); every row in
``curves.jsonl`` (via ``chunks.run_chunk``); ``metrics.json`` and ``sdf.pt`` at the end. Metrics on the
held-out clusters, for the model and for the convex hull of the same clusters (the baseline, labelled at
collection): MAE of d overall, within ``near_m`` of the surface (|d*| < near_m) and beyond it, and the median
angle between normals near the surface.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from cobotguard.learn.checkpoint import load_checkpoint, save_checkpoint
from cobotguard.learn.sdf import SDF_POINTS, RedSdfNet, SdfConfig, parameter_count, sample_cluster, save_sdf_model

from ..chunks import run_chunk
from .collect import SdfCollectConfig, collect, load_shards


@dataclass(frozen=True)
class SdfTrainConfig:
    """Learned-SDF training run (``cobotguard train sdf --help``)."""

    out_dir: Path = Path("runs/sdf")
    data_dir: Path | None = None
    """the dataset's folder (collected, or completed, first); default ``out_dir/data``"""
    collect: SdfCollectConfig = field(default_factory=lambda: SdfCollectConfig(scenes=1600))
    model: SdfConfig = field(default_factory=lambda: SdfConfig(hidden=128))
    """the shipped model's: hidden 128 rather than SdfConfig's 256. On the 2-core machine it steps 2.4x faster,
    and in equal wall time (100 s vs 123 s) it reached 4.6 mm MAE where 256 reached 6.9 (models/README.md)"""
    iterations: int = 5500
    """total iterations of the run (a resumed run continues to this number)"""
    batch_clusters: int = 32
    batch_queries: int = 256
    normal_queries: int = 128
    """of each cluster's ``batch_queries``, how many also get the normal term: its double back-propagation costs
    ~3x a plain step per point, so the rest get the distance term alone"""
    lr: float = 1e-3
    lr_final_fraction: float = 0.05
    """cosine decay from ``lr`` to this fraction of it at ``iterations``"""
    mse_unit_m: float = 0.01
    normal_weight: float = 0.1
    normal_within_m: float = 0.15
    rho_weight: float = 0.02
    """per metre of mean rho"""
    grad_clip: float = 1.0
    val_every: int = 10
    near_m: float = 0.1
    """the metrics' near-surface band"""
    eval_every: int = 500
    checkpoint_every: int = 250
    budget_min: float = 0.0
    """stop (after a checkpoint) once this many wall-clock minutes of training have passed; 0 = no limit"""
    threads: int = 1
    """torch intra-op threads. 1: on the 2-core dev machine with another process busy on one core, a step of
    32 x 256 queries took 0.6 s on 1 thread and 1.8 s on 2 (they fight over the busy core)"""
    seed: int = 0
    half: bool = False
    """float16 weights in the model file"""

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.batch_clusters < 1 or self.batch_queries < 1 or self.threads < 1:
            raise ValueError("iterations, batch_clusters, batch_queries and threads must be >= 1")
        if not (self.lr > 0 and 0 < self.lr_final_fraction <= 1 and self.mse_unit_m > 0):
            raise ValueError("lr > 0, lr_final_fraction in (0, 1], mse_unit_m > 0")
        if min(self.normal_weight, self.rho_weight, self.normal_within_m) < 0 or self.near_m <= 0:
            raise ValueError("normal_weight, rho_weight, normal_within_m >= 0 and near_m > 0")
        if self.val_every < 2 or self.eval_every < 1 or self.checkpoint_every < 1:
            raise ValueError("val_every >= 2 (some scenes must train), eval_every, checkpoint_every >= 1")
        if not 0 <= self.normal_queries <= self.batch_queries:
            raise ValueError("normal_queries must be in [0, batch_queries]")
        if self.batch_queries > self.collect.queries:
            raise ValueError(f"batch_queries {self.batch_queries} > the dataset's {self.collect.queries} per cluster")

    @property
    def data(self) -> Path:
        return self.data_dir if self.data_dir is not None else self.out_dir / "data"


def split(data: dict[str, np.ndarray], val_every: int) -> tuple[np.ndarray, np.ndarray]:
    """-> indices of the training and the validation clusters (by scene: ``scene % val_every == 0`` held out)."""
    val = data["scene"] % val_every == 0
    return np.flatnonzero(~val), np.flatnonzero(val)


def field_metrics(d: np.ndarray, n: np.ndarray, d_true: np.ndarray, n_true: np.ndarray, near_m: float) -> dict:
    """Predicted and true distances (M,) and normals (M, 3) -> MAE [m] overall / near (|d*| < near_m) / far and
    the median normal angle [deg] near the surface."""
    err = np.abs(d - d_true)
    near = np.abs(d_true) < near_m
    cos = np.clip(np.sum(n * n_true, axis=1), -1.0, 1.0)
    nan = float("nan")
    return {"mae_m": float(err.mean()), "mae_near_m": float(err[near].mean()) if near.any() else nan,
            "mae_far_m": float(err[~near].mean()) if (~near).any() else nan,
            "normal_deg_median_near": float(np.degrees(np.median(np.arccos(cos[near])))) if near.any() else nan}


def predict(net: RedSdfNet, data: dict[str, np.ndarray], idx: np.ndarray, chunk: int = 64
            ) -> tuple[np.ndarray, np.ndarray]:
    """The model's d (C * Q,) and normals (C * Q, 3) at all the queries of clusters ``idx`` (C of them, in order,
    each from its stored points), ``chunk`` clusters per call; the net's train/eval mode is restored."""
    ds, ns, was_training = [], [], net.training
    net.eval()
    with torch.no_grad():
        for i in range(0, len(idx), chunk):
            j = idx[i:i + chunk]
            code = net.encode(torch.from_numpy(data["points"][j]))
            d, n = net.distance_normal(torch.from_numpy(data["query"][j]), code)
            ds.append(d.numpy())
            ns.append(n.numpy())
    net.train(was_training)
    return np.concatenate(ds).reshape(-1), np.concatenate(ns).reshape(-1, 3)


def evaluate(net: RedSdfNet, data: dict[str, np.ndarray], idx: np.ndarray, near_m: float, chunk: int = 64) -> dict:
    """The model's metrics on clusters ``idx`` (their stored points and all their queries), and the hull's."""
    if len(idx) == 0:
        return {}
    return scores(*predict(net, data, idx, chunk), data, idx, near_m)


def scores(d: np.ndarray, n: np.ndarray, data: dict[str, np.ndarray], idx: np.ndarray, near_m: float) -> dict:
    """:func:`field_metrics` of predictions d (C * Q,), n (C * Q, 3) at the queries of clusters ``idx``, and of
    the hull's labels there, prefixed ``hull_``."""
    d_true, n_true = data["sdf"][idx].reshape(-1), data["normal"][idx].reshape(-1, 3)
    model = field_metrics(d, n, d_true, n_true, near_m)
    hull = field_metrics(data["hull_sdf"][idx].reshape(-1), data["hull_normal"][idx].reshape(-1, 3), d_true, n_true,
                         near_m)
    return {"clusters": int(len(idx)), **model, **{f"hull_{k}": v for k, v in hull.items()}}


class SdfTrainer:
    """The network, its optimizer, the data and the generator; one :meth:`train_iteration` per step."""

    def __init__(self, cfg: SdfTrainConfig, data: dict[str, np.ndarray]):
        self.cfg, self.data = cfg, data
        self.train_idx, self.val_idx = split(data, cfg.val_every)
        if len(self.train_idx) == 0:
            raise ValueError(f"{cfg.data}: no training clusters (collect more scenes)")
        torch.manual_seed(cfg.seed)
        self.net = RedSdfNet(cfg.model)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.rng = np.random.default_rng([cfg.seed, 7])
        self.iteration = 0

    def lr_now(self) -> float:
        c = self.cfg
        t = min(self.iteration / c.iterations, 1.0)
        return c.lr * (c.lr_final_fraction + (1 - c.lr_final_fraction) * 0.5 * (1 + math.cos(math.pi * t)))

    def batch(self) -> tuple[torch.Tensor, ...]:
        """-> points (B, K, 3), queries (B, Q, 3), d* (B, Q), n* (B, Q, 3) of random training clusters."""
        c, data, rng = self.cfg, self.data, self.rng
        j = rng.choice(self.train_idx, size=c.batch_clusters, replace=len(self.train_idx) < c.batch_clusters)
        off = data["cloud_offsets"]
        pts = np.stack([sample_cluster(data["cloud"][off[i]:off[i + 1]], SDF_POINTS, rng)[1] for i in j])
        q = np.stack([rng.choice(data["query"].shape[1], size=c.batch_queries, replace=False) for _ in j])
        rows = j[:, None]
        return tuple(torch.from_numpy(np.ascontiguousarray(a)) for a in
                     (pts, data["query"][rows, q], data["sdf"][rows, q], data["normal"][rows, q]))

    def train_iteration(self) -> dict:
        c = self.cfg
        lr = self.lr_now()
        for g in self.opt.param_groups:
            g["lr"] = lr
        pts, x, d_true, n_true = self.batch()
        k = c.normal_queries if c.normal_weight > 0 else 0
        code = self.net.encode(pts)
        if k:
            xn = x[:, :k].clone().requires_grad_(True)
            d_n, grad = self.net.distance_gradient(xn, code, create_graph=True)
            d = torch.cat([d_n, self.net(x[:, k:], code)], dim=1)
            # cos(grad d, n*): the gradient's length is not constrained (no eikonal term), only its direction
            cos = (grad * n_true[:, :k]).sum(-1) / grad.norm(dim=-1).clamp_min(1e-9)
            near = (d_true[:, :k].abs() < c.normal_within_m).float()
            loss_n = ((1.0 - cos) * near).sum() / near.sum().clamp_min(1.0)
        else:
            d, loss_n = self.net(x, code), torch.zeros(())
        rho, alpha = self.net.rho_alpha(code)
        loss_d = torch.mean(((d - d_true) / c.mse_unit_m) ** 2)
        loss = loss_d + c.normal_weight * loss_n + c.rho_weight * rho.mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), c.grad_clip)
        self.opt.step()
        self.iteration += 1
        with torch.no_grad():
            row = {"iteration": self.iteration, "loss": loss.item(), "loss_d": loss_d.item(),
                   "loss_normal": loss_n.item(), "rho_mean_m": rho.mean().item(), "alpha_mean": alpha.mean().item(),
                   "mae_batch_m": (d - d_true).abs().mean().item(), "grad_norm": float(gnorm), "lr": lr}
        if self.iteration % c.eval_every == 0 or self.iteration == c.iterations:
            row.update({f"val_{k}": v for k, v in evaluate(self.net, self.data, self.val_idx, c.near_m).items()})
        return row

    def save(self, path: Path) -> None:
        save_checkpoint(path, {"net": self.net.state_dict(), "opt": self.opt.state_dict(),
                               "iteration": self.iteration, "rng": self.rng.bit_generator.state})

    def load(self, path: Path) -> None:
        obj = load_checkpoint(path, weights_only=True)
        self.net.load_state_dict(obj["net"])
        self.opt.load_state_dict(obj["opt"])
        self.iteration = int(obj["iteration"])
        self.rng.bit_generator.state = obj["rng"]


def train(cfg: SdfTrainConfig, progress: bool = True) -> dict:
    """Collect (or complete) the dataset, then train (or resume) to ``cfg.iterations``; returns the final
    metrics (also in ``out_dir/metrics.json``)."""
    torch.set_num_threads(cfg.threads)
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    manifest = collect(cfg.collect, cfg.data, progress=progress)
    collect_s = time.monotonic() - t0
    data = load_shards(cfg.data, cfg.collect.scenes, cfg.collect.scenes_per_shard)
    trainer = SdfTrainer(cfg, data)
    ckpt = cfg.out_dir / "checkpoint.pt"
    if ckpt.exists():
        trainer.load(ckpt)
    t1 = time.monotonic()
    run_chunk(trainer.train_iteration, lambda: trainer.iteration, lambda: trainer.save(ckpt),
              total=cfg.iterations, out_dir=cfg.out_dir, budget_min=cfg.budget_min,
              checkpoint_every=cfg.checkpoint_every, desc="sdf", progress=progress,
              postfix=lambda r: {"loss": f"{r['loss']:.3f}", "mae": f"{1e3 * r['mae_batch_m']:.1f}mm",
                                 "rho": f"{r['rho_mean_m']:.2f}"})
    train_s = time.monotonic() - t1
    metrics = evaluate(trainer.net, data, trainer.val_idx, cfg.near_m)
    n_val_scenes = len(np.unique(data["scene"][trainer.val_idx]))
    info = {"iterations": trainer.iteration, "samples": trainer.iteration * cfg.batch_clusters * cfg.batch_queries,
            "scenes": cfg.collect.scenes, "seed": cfg.collect.seed,
            "train_clusters": int(len(trainer.train_idx)), "val_clusters": int(len(trainer.val_idx)),
            "val_scenes_with_clusters": int(n_val_scenes), "dropped_clusters": manifest["dropped"],
            "queries_per_cluster": cfg.collect.queries, "batch": [cfg.batch_clusters, cfg.batch_queries],
            "lr": cfg.lr, "normal_weight": cfg.normal_weight, "rho_weight": cfg.rho_weight,
            "mse_unit_m": cfg.mse_unit_m, "threads": cfg.threads, "parameters": parameter_count(trainer.net),
            "collect_s_this_run": round(collect_s, 1), "train_s_this_run": round(train_s, 1),
            "val_metrics": metrics, "train_config": json.loads(json.dumps(asdict(cfg), default=str))}
    save_sdf_model(cfg.out_dir / "sdf.pt", trainer.net, info, half=cfg.half)
    (cfg.out_dir / "metrics.json").write_text(json.dumps(info, indent=1))
    return metrics


def main(argv: list[str] | None = None) -> int:
    import tyro

    cfg = tyro.cli(SdfTrainConfig, args=argv, prog="cobotguard train sdf")
    print(json.dumps(train(cfg)))
    return 0
