"""The learned signed distance field, the baselines' third perception variant (issue 12): ReDSDF (Liu et al.,
"Regularized Deep Signed Distance Fields for Reactive Motion Generation", IROS 2022), one field per obstacle
cluster of the convex-hull perception (:mod:`cobotguard.perception.hull`), conditioned on a code computed from
the cluster's observed points.

Frames and units: every point is in metres, along the base frame's axes but **relative to the cluster origin**
``x_c``, the mean of the cluster's observed points (:func:`sample_cluster` returns both); a caller subtracts
``x_c`` from its query points. Per cluster b and query point x:

    code  = encode(points)                     points (B, K, 3) -> (B, code_dim): a PointNet (shared per-point
                                               MLP, max pool over the K points, MLP)
    rho   = softplus(w_rho . code) + rho_floor_m          [m]    the radius of the learned region
    alpha = softplus(w_alpha . code) + alpha_floor_per_m  [1/m]  how sharply the blend switches at rho
    r     = |x|                                the distance to x_c
    sigma = sigmoid(alpha (r - rho))
    d     = (1 - sigma) f_theta(x, code) + sigma r     (B, N) [m], negative inside

Near the object (r << rho) ``d`` is the network's ``f_theta``; far away it is the distance to ``x_c``, so the
field stays bounded and smooth outside the region it was trained on whatever the network does there (ReDSDF's
regularisation; training adds ``0.02 mean(rho)`` to keep that region tight). Every activation is smooth (SiLU,
softplus), so the normal ``n = grad_x d / |grad_x d|`` (autograd, :meth:`RedSdfNet.distance_normal`) is too.

Training: ``cobotguard train sdf`` (``cobotguard_train.sdf``). Imports torch: import this module lazily.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

SDF_POINTS = 256  # points per cluster that the encoder takes (sample_cluster draws them)
MODEL_FORMAT = "cobotguard-sdf-model-v1"


@dataclass(frozen=True)
class SdfConfig:
    """The network's sizes and the blend's parameterisation (module docstring); lengths in metres."""

    code_dim: int = 128
    hidden: int = 256
    """width of f_theta's hidden layers"""
    layers: int = 4
    """hidden layers of f_theta"""
    point_hidden: tuple[int, ...] = (64, 128, 256)
    """widths of the encoder's shared per-point MLP (the last one is max-pooled)"""
    length_scale_m: float = 0.1
    """points enter both MLPs as x / length_scale_m and f_theta leaves as out * length_scale_m: O(1) numbers
    for the networks, obstacles being 5-35 cm"""
    rho_floor_m: float = 0.02
    rho_init_m: float = 0.3
    """rho of an untrained net: the query box of training is +-0.35 m"""
    alpha_floor_per_m: float = 5.0
    alpha_init_per_m: float = 30.0

    def __post_init__(self) -> None:
        for name in ("code_dim", "hidden", "layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"SdfConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.point_hidden or min(self.point_hidden) < 1:
            raise ValueError(f"SdfConfig.point_hidden must be positive widths, got {self.point_hidden}")
        if not self.length_scale_m > 0:
            raise ValueError(f"SdfConfig.length_scale_m must be > 0, got {self.length_scale_m}")
        if not (0 <= self.rho_floor_m < self.rho_init_m and 0 <= self.alpha_floor_per_m < self.alpha_init_per_m):
            raise ValueError("SdfConfig: need 0 <= rho_floor_m < rho_init_m and 0 <= alpha_floor_per_m < "
                             f"alpha_init_per_m (softplus heads start at the init), got {self}")

    def to_dict(self) -> dict:
        return asdict(self)


def _inverse_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))  # log(exp(y) - 1), stable for large y


class RedSdfNet(nn.Module):
    """ReDSDF over a cluster code (module docstring): ``encode``, ``forward``, ``distance_normal``."""

    def __init__(self, cfg: SdfConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or SdfConfig()
        widths = (3, *cfg.point_hidden)
        per_point: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:]):
            per_point += [nn.Linear(a, b), nn.SiLU()]
        self.point_mlp = nn.Sequential(*per_point)
        self.to_code = nn.Sequential(nn.Linear(widths[-1], widths[-1]), nn.SiLU(), nn.Linear(widths[-1], cfg.code_dim))
        # f_theta's first layer on [x, code] split in two: the code's part is computed once per cluster, not
        # once per query point (the same affine map; ~1/3 of the decoder's multiply-adds saved at code_dim 128)
        self.in_x = nn.Linear(3, cfg.hidden)
        self.in_code = nn.Linear(cfg.code_dim, cfg.hidden, bias=False)
        trunk: list[nn.Module] = [nn.SiLU()]
        for _ in range(cfg.layers - 1):
            trunk += [nn.Linear(cfg.hidden, cfg.hidden), nn.SiLU()]
        trunk.append(nn.Linear(cfg.hidden, 1))
        self.trunk = nn.Sequential(*trunk)
        self.rho_head = nn.Linear(cfg.code_dim, 1)
        self.alpha_head = nn.Linear(cfg.code_dim, 1)
        with torch.no_grad():
            for head, init, floor in ((self.rho_head, cfg.rho_init_m, cfg.rho_floor_m),
                                      (self.alpha_head, cfg.alpha_init_per_m, cfg.alpha_floor_per_m)):
                head.weight.mul_(0.01)
                head.bias.fill_(_inverse_softplus(init - floor))

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        """points (B, K, 3) [m, relative to x_c] -> code (B, code_dim)."""
        h = self.point_mlp(points / self.cfg.length_scale_m)
        return self.to_code(h.amax(dim=1))

    def rho_alpha(self, code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """code (B, code_dim) -> rho (B,) [m], alpha (B,) [1/m]."""
        cfg = self.cfg
        rho = nn.functional.softplus(self.rho_head(code)).squeeze(-1) + cfg.rho_floor_m
        alpha = nn.functional.softplus(self.alpha_head(code)).squeeze(-1) + cfg.alpha_floor_per_m
        return rho, alpha

    def terms(self, x: torch.Tensor, code: torch.Tensor) -> dict[str, torch.Tensor]:
        """x (B, N, 3) [m, relative to x_c], code (B, code_dim) -> the blend's terms: ``d``, ``f``, ``sigma``,
        ``r`` (B, N) and ``rho``, ``alpha`` (B,)."""
        s = self.cfg.length_scale_m
        f = s * self.trunk(self.in_x(x / s) + self.in_code(code)[:, None, :]).squeeze(-1)
        rho, alpha = self.rho_alpha(code)
        # |x| with a (1e-12 m^2) floor: the gradient at x_c itself is finite (zero) instead of NaN
        r = torch.sqrt((x * x).sum(-1) + 1e-12)
        sigma = torch.sigmoid(alpha[:, None] * (r - rho[:, None]))
        d = (1.0 - sigma) * f + sigma * r
        return {"d": d, "f": f, "sigma": sigma, "r": r, "rho": rho, "alpha": alpha}

    def forward(self, x: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        """x (B, N, 3) [m, relative to x_c], code (B, code_dim) -> signed distance d (B, N) [m], < 0 inside."""
        return self.terms(x, code)["d"]

    def distance_gradient(self, x: torch.Tensor, code: torch.Tensor, create_graph: bool = False
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, N, 3), code (B, code_dim) -> d (B, N) and grad_x d (B, N, 3), attached to the graph (training:
        ``create_graph=True`` to back-propagate a loss on the gradient). ``x`` must require grad."""
        d = self.forward(x, code)
        (g,) = torch.autograd.grad(d.sum(), x, create_graph=create_graph)  # d[b, i] depends on x[b, i] only
        return d, g

    def distance_normal(self, x: torch.Tensor, code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, N, 3) [m, relative to x_c], code (B, code_dim) -> detached d (B, N) [m] and unit outward
        normal n (B, N, 3) (grad_x d normalised). Works from callers under ``torch.no_grad`` or
        ``torch.inference_mode``: it turns autograd back on inside and clones its inputs out of inference mode
        (inference tensors cannot be saved for backward)."""
        with torch.inference_mode(False), torch.enable_grad():
            xg = x.detach().clone().requires_grad_(True)
            d, g = self.distance_gradient(xg, code.detach().clone())
        n = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        return d.detach(), n.detach()


def sample_cluster(points: np.ndarray, k: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A cluster's points (n, 3) [m, base] -> origin x_c (3,) float64 (their mean) and ``k`` of them relative to
    it (k, 3) float32: drawn without replacement when n >= k, with replacement when fewer (max pooling does not
    see duplicates)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0 or k < 1:
        raise ValueError(f"sample_cluster needs points and k >= 1, got {len(p)} points, k = {k}")
    origin = p.mean(axis=0)
    idx = rng.choice(len(p), size=k, replace=len(p) < k)
    return origin, (p[idx] - origin).astype(np.float32)


def parameter_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


# ----------------------------------------------------------------------------------------- model files
# A model file (``models/sdf.pt``, or ``sdf.pt`` of a training run) holds {"format": MODEL_FORMAT, "model":
# state_dict, "model_config": SdfConfig fields, "train": how it was trained and what it scored (free-form)}.


def save_sdf_model(path, net: RedSdfNet, info: dict | None = None, half: bool = False) -> None:
    """Write a model file; ``half``: weights in float16 (half the size; models/README.md says what it costs)."""
    from cobotguard.learn.checkpoint import save_checkpoint

    sd = {k: (v.half() if half and v.is_floating_point() else v) for k, v in net.state_dict().items()}
    save_checkpoint(path, {"format": MODEL_FORMAT, "model": sd, "model_config": net.cfg.to_dict(),
                           "train": info or {}})


def load_sdf_model(path, device="cpu") -> tuple[RedSdfNet, dict]:
    """A model file -> (net in eval mode, float32, on ``device``; its train info). A missing, corrupt or foreign
    file raises :class:`cobotguard.learn.checkpoint.CheckpointError` naming the file."""
    from cobotguard.learn.checkpoint import config_from_dict, load_model_file

    def build(obj: dict) -> RedSdfNet:
        net = RedSdfNet(config_from_dict(SdfConfig, obj["model_config"]))
        net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in obj["model"].items()})
        return net

    net, info = load_model_file(path, MODEL_FORMAT, "sdf", build)
    return net.to(device).eval(), info
