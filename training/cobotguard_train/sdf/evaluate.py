"""``cobotguard train sdf-eval``: re-score a learned-SDF model file on the trainer's held-out clusters, without
training (the model card's figures, models/README.md).

    cobotguard train sdf-eval --model models/sdf.pt [--json runs/sdf-eval.json]

The held-out data is the trainer's (``train.py``): the shipped recipe's dataset settings (``SdfTrainConfig``'s
``collect``: 1600 scenes, seed 0, 512 queries per cluster) and split (scene ``s`` held out when
``s % val_every == 0``, ``val_every`` 10). Every scene comes from its own generator (``collect.py``), so only the
held-out scenes are rendered and labelled, by the same ``SceneCollector``, and they are the clusters and queries
the run scored (a tenth of the collection: under a minute on the 2-core machine). The settings recorded in the
model file (its train info's ``train_config``) are compared with these: ``split_as_trained`` in the report, and
a warning when they differ (the scenes scored may then not be held out). ``--max-scenes`` scores only the first
held-out scenes, a quick check.

Scored as the trainer scores (``train.scores``: MAE of d overall / within ``near_m`` of the surface / beyond, the
median normal angle within ``near_m``; the model and the clusters' convex hulls on the same queries), plus the
card's finer rows: in the avoidance band (outside the obstacle, 0 <= d* < ``band_m``) the MAE, its 95th
percentile and the mean signed error (d - d*: negative is nearer than the truth, the safe side); inside the
obstacle (d* < 0) the MAE and median normal angle; within ``near_m`` per shape (boxes, cylinders). Prints a table
beside the figures stored in the model file (``val_metrics``, written at the end of its training run; the
report's ``stored_max_abs_diff`` is the largest difference from them), then the report as one JSON line;
``--json`` also writes it. A missing or corrupt model file: exit 2 with the reason, before anything is rendered.

Measured: ``models/sdf.pt`` re-scored in 28 s on the 2-core machine (1 thread), its stored figures to the bit.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .collect import SceneCollector, SdfCollectConfig, stack
from .train import SdfTrainConfig


@dataclass(frozen=True)
class SdfEvalConfig:
    """Re-scoring a model file (``cobotguard train sdf-eval --help``)."""

    model: Path = Path("models/sdf.pt")
    """the model file (``cobotguard train sdf``'s ``sdf.pt``)"""
    collect: SdfCollectConfig = field(default_factory=lambda: SdfTrainConfig().collect)
    """the dataset's settings: the training recipe's by default (what models/sdf.pt was trained on)"""
    val_every: int = SdfTrainConfig.val_every
    """scene ``s`` is held out when ``s % val_every == 0`` (the trainer's split)"""
    near_m: float = SdfTrainConfig.near_m
    """the near-surface band of the metrics [m]"""
    band_m: float = 0.12
    """the avoidance band [m]: queries outside the obstacle with d* below it (the card's signed-error row)"""
    max_scenes: int = 0
    """score only the first this many held-out scenes; 0: all of them"""
    threads: int = 1
    """torch intra-op threads (the trainer's default)"""
    json: Path | None = None
    """also write the report here"""
    progress: bool = True

    def __post_init__(self) -> None:
        if self.val_every < 2 or self.max_scenes < 0 or self.threads < 1:
            raise ValueError("val_every >= 2, max_scenes >= 0 and threads >= 1")
        if not (self.near_m > 0 and self.band_m > 0):
            raise ValueError("near_m and band_m must be > 0")

    def held_out_scenes(self) -> list[int]:
        scenes = list(range(0, self.collect.scenes, self.val_every))
        return scenes[:self.max_scenes] if self.max_scenes else scenes


def held_out_data(cfg: SdfEvalConfig) -> tuple[dict[str, np.ndarray], int]:
    """The held-out scenes' clusters, rendered and labelled as the trainer's collection does (``stack``'s arrays:
    ``scene``, ``shape``, ``points``, ``query``, ``sdf``, ``normal``, ``hull_sdf``, ...) and the count dropped as
    ambiguous."""
    from tqdm import tqdm

    collector, records, dropped = SceneCollector(cfg.collect), [], 0
    for s in tqdm(cfg.held_out_scenes(), desc="sdf held-out scenes", unit="scene", disable=not cfg.progress):
        rec, drop = collector.collect(s)
        records += rec
        dropped += drop
    return stack(records, cfg.collect.queries), dropped


def _angle_deg_median(n: np.ndarray, n_true: np.ndarray) -> float:
    cos = np.clip(np.sum(n * n_true, axis=1), -1.0, 1.0)
    return float(np.degrees(np.median(np.arccos(cos)))) if len(cos) else float("nan")


def card_metrics(d: np.ndarray, n: np.ndarray, d_true: np.ndarray, n_true: np.ndarray, shape: np.ndarray,
                 near_m: float, band_m: float) -> dict:
    """Predicted d (M,), n (M, 3) against the labels d* (M,), n* (M, 3) of queries of obstacles ``shape`` (M,)
    (0 box, 1 cylinder) -> the card's finer rows (module docstring) [m, deg]; NaN where a set is empty."""
    err = d - d_true
    nan = float("nan")

    def mae(mask: np.ndarray) -> float:
        return float(np.abs(err[mask]).mean()) if mask.any() else nan

    band = (d_true >= 0) & (d_true < band_m)
    inside = d_true < 0
    near = np.abs(d_true) < near_m
    return {"band_mae_m": mae(band), "band_p95_m": float(np.percentile(np.abs(err[band]), 95)) if band.any() else nan,
            "band_mean_signed_m": float(err[band].mean()) if band.any() else nan,
            "inside_mae_m": mae(inside), "inside_normal_deg_median": _angle_deg_median(n[inside], n_true[inside]),
            "near_mae_box_m": mae(near & (shape == 0)), "near_mae_cylinder_m": mae(near & (shape == 1))}


def rescore(cfg: SdfEvalConfig) -> dict:
    """Load the model (a bad file raises ``CheckpointError`` before anything is rendered), build the held-out
    data, score the model and the hulls -> the report (module docstring)."""
    import torch
    from cobotguard.learn.checkpoint import file_sha256
    from cobotguard.learn.sdf import load_sdf_model

    from .train import predict, scores

    net, info = load_sdf_model(cfg.model)
    torch.set_num_threads(cfg.threads)
    t0 = time.monotonic()
    data, dropped = held_out_data(cfg)
    if len(data["scene"]) == 0:
        raise ValueError(f"no held-out clusters in scenes {cfg.held_out_scenes()[:5]}...: score more scenes")
    idx = np.arange(len(data["scene"]))
    d, n = predict(net, data, idx)
    q = data["query"].shape[1]
    d_true, n_true = data["sdf"].reshape(-1), data["normal"].reshape(-1, 3)
    shape = np.repeat(data["shape"], q)
    metrics = {**scores(d, n, data, idx, cfg.near_m),
               **card_metrics(d, n, d_true, n_true, shape, cfg.near_m, cfg.band_m),
               **{f"hull_{k}": v for k, v in card_metrics(data["hull_sdf"].reshape(-1),
                                                          data["hull_normal"].reshape(-1, 3), d_true, n_true,
                                                          shape, cfg.near_m, cfg.band_m).items()}}
    stored = info.get("val_metrics") or {}
    common = [k for k in stored if k != "clusters" and k in metrics]
    stored_diff = max((abs(metrics[k] - stored[k]) for k in common), default=None)
    trained = info.get("train_config") or {}
    as_trained = None
    if trained:
        def data_settings(c: dict) -> dict:  # the shard size does not change a scene
            return {k: v for k, v in c.items() if k != "scenes_per_shard"}

        as_trained = (data_settings(trained.get("collect") or {}) == data_settings(asdict(cfg.collect))
                      and trained.get("val_every") == cfg.val_every)
    return {"model": str(cfg.model), "sha256": file_sha256(cfg.model), "held_out_scenes": len(cfg.held_out_scenes()),
            "scenes_with_clusters": int(len(np.unique(data["scene"]))), "clusters": int(len(idx)),
            "queries": int(d.size), "dropped_clusters": dropped, "collect": asdict(cfg.collect),
            "val_every": cfg.val_every, "near_m": cfg.near_m, "band_m": cfg.band_m, "split_as_trained": as_trained,
            "metrics": metrics, "stored_val_metrics": stored or None, "stored_max_abs_diff": stored_diff,
            "wall_s": round(time.monotonic() - t0, 1)}


def table(rep: dict) -> str:
    """The report as the card's table, in mm and degrees, the file's stored figures beside."""
    m, stored = rep["metrics"], rep["stored_val_metrics"] or {}
    near, band = f"{rep['near_m']:g} m", f"{rep['band_m']:g} m"

    def mm(*keys: str, src: dict = m) -> str:
        return " / ".join(f"{1e3 * src[k]:.2f}" if k in src else "-" for k in keys) + " mm"

    def deg(key: str, src: dict = m) -> str:
        return f"{src[key]:.1f}°" if key in src else "-"

    rows = [("MAE of d, all queries", mm("mae_m"), mm("hull_mae_m"), mm("mae_m", src=stored)),
            (f"MAE, within {near} of the surface", mm("mae_near_m"), mm("hull_mae_near_m"),
             mm("mae_near_m", src=stored)),
            (f"MAE, beyond {near}", mm("mae_far_m"), mm("hull_mae_far_m"), mm("mae_far_m", src=stored)),
            (f"normal angle error, median, within {near}", deg("normal_deg_median_near"),
             deg("hull_normal_deg_median_near"), deg("normal_deg_median_near", src=stored)),
            (f"MAE / p95 / mean signed error, outside 0–{band} (the avoidance band)",
             mm("band_mae_m", "band_p95_m", "band_mean_signed_m"),
             mm("hull_band_mae_m", "hull_band_p95_m", "hull_band_mean_signed_m"), ""),
            ("MAE / normal median, inside the obstacle", f"{mm('inside_mae_m')} / {deg('inside_normal_deg_median')}",
             f"{mm('hull_inside_mae_m')} / {deg('hull_inside_normal_deg_median')}", ""),
            (f"MAE within {near}: boxes / cylinders", mm("near_mae_box_m", "near_mae_cylinder_m"),
             mm("hull_near_mae_box_m", "hull_near_mae_cylinder_m"), "")]
    head = (f"{rep['model']} (sha256 {rep['sha256'][:12]}...): {rep['clusters']} clusters, {rep['queries']} queries "
            f"from {rep['scenes_with_clusters']} of {rep['held_out_scenes']} held-out scenes "
            f"(split as trained: {rep['split_as_trained']}; largest difference from the stored figures: "
            f"{'-' if rep['stored_max_abs_diff'] is None else format(rep['stored_max_abs_diff'], '.2g')})")
    lines = [head, "", "| metric | learned SDF | convex hull | stored in the file (learned SDF) |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {s} |" for a, b, c, s in rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    import tyro
    from cobotguard.learn.checkpoint import CheckpointError

    cfg = tyro.cli(SdfEvalConfig, args=argv, prog="cobotguard train sdf-eval")  # exits 2 on an invalid setting
    try:
        rep = rescore(cfg)
    except (CheckpointError, ValueError) as e:  # a missing, corrupt or foreign model file: say so, no traceback
        print(f"cobotguard train sdf-eval: {e}", file=sys.stderr)
        return 2
    if rep["split_as_trained"] is False:
        print("cobotguard train sdf-eval: warning: these data settings or this split differ from the model's "
              "training run (its train_config): the scenes scored may not be held out", file=sys.stderr)
    print(table(rep))
    line = json.dumps(rep)
    if cfg.json is not None:
        cfg.json.parent.mkdir(parents=True, exist_ok=True)
        cfg.json.write_text(json.dumps(rep, indent=1) + "\n")
    print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
