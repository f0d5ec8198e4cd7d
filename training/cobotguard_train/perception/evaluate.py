"""Quality of a perception model on held-out episodes of the training simulator (the model card's figures).

    python -m cobotguard_train.perception.evaluate --model models/perception.pt --envs 64 --steps 500 --seed 123

Rolls out the nominal controller (the controller the critic estimates, Eq. 1) in ``envs`` aligned episodes with a
seed the training never used, runs the model recurrently as deployed (its own prediction fed back, a new frame
every ``camera_period`` ticks at the model's training stride), and reports:
- occupancy IoU over all cells, the visible ones and the occluded ones (the ``occluded`` label);
- recall on obstacle cells within 0.1 m of the robot's collision spheres;
- self-filtering: the fraction of cells inside the robot's spheres or the tool box (not obstacle) predicted occupied,
  and for the tool box alone by tool size (the episodes' tool volumes split in thirds);
- occlusion memory: recall on obstacle cells by the time since the camera last saw them (a cell seen occupied,
  then occluded while still occupied), and the first time bucket where it falls below half the visible recall;
- clearance head (models trained with it): mean absolute error [m] of the predicted clearance of each link and
  tool corner closer than 0.2 m to the scene, against the ground truth (``sim/clearance.py``);
- critic: AUROC of V_body for "a body collision within the next 1 s" (V_tool likewise in Protective mode),
  calibration against the Monte-Carlo values of Eq. 1 (c + (1 - c) gamma G', per episode), and the share of
  ticks at which the switch (V = max(V_body, V_tool in Protective) >= 0.8) would hand over to the policy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import torch
from cobotguard.learn.clearance import robot_and_tool_cells
from cobotguard.learn.perception import JOINT_HISTORY, load_model, proprio_vector

from ..sim.clearance import feature_scale, privileged_features, split_clearance
from ..sim.config import TASKS
from ..sim.env import BatchedSim
from ..sim.nominal import BatchedNominal, nominal_action
from .train import near_robot


def auroc(score: np.ndarray, label: np.ndarray) -> float:
    """Area under the ROC curve by the rank-sum (Mann-Whitney) statistic; NaN without both classes."""
    pos, neg = label.sum(), (~label).sum()
    if pos == 0 or neg == 0:
        return float("nan")
    order = np.argsort(score, kind="mergesort")
    ranks = np.empty(len(score))
    ranks[order] = np.arange(1, len(score) + 1)
    # ties share their mean rank
    s_sorted = score[order]
    i = 0
    while i < len(s_sorted):
        j = i
        while j + 1 < len(s_sorted) and s_sorted[j + 1] == s_sorted[i]:
            j += 1
        if j > i:
            ranks[order[i:j + 1]] = (i + j + 2) / 2.0
        i = j + 1
    return float((ranks[label].sum() - pos * (pos + 1) / 2) / (pos * neg))


def mc_values(c: np.ndarray, gamma: float) -> np.ndarray:
    """Eq. 1 per episode: G_t = c_t + (1 - c_t) gamma G_{t+1}, G beyond the end = 0. c (T, E) -> (T, E)."""
    G = np.zeros_like(c)
    nxt = np.zeros(c.shape[1])
    for t in range(c.shape[0] - 1, -1, -1):
        nxt = c[t] + (1 - c[t]) * gamma * nxt
        G[t] = nxt
    return G


def future_within(c: np.ndarray, horizon: int) -> np.ndarray:
    """(T, E) costs -> (T, E) bool: a cost at some step in [t, t + horizon]."""
    T = c.shape[0]
    out = np.zeros_like(c, dtype=bool)
    for t in range(T):
        out[t] = c[t:t + horizon + 1].max(0) > 0
    return out


def _robot_cells(sim: BatchedSim, state) -> tuple[torch.Tensor, torch.Tensor]:
    """(E, X, Y, Z) bool each: cell centres inside a collision sphere of the robot, and inside the tool box
    (``cobotguard.learn.clearance.robot_and_tool_cells``)."""
    inside, in_tool = robot_and_tool_cells(sim.kin, sim.kin.link_transforms(state.q), state.tool_size,
                                           state.tool_offset, sim.centres)
    return inside.reshape(-1, *sim.dims), in_tool.reshape(-1, *sim.dims)


# Occlusion-memory buckets: ticks since an obstacle cell was last seen (50 Hz): seen, <= 0.16 s, <= 0.5 s, <= 1 s,
# <= 2 s, longer.
MEMORY_BUCKETS = ((0, 0), (1, 8), (9, 25), (26, 50), (51, 100), (101, 10**9))


@torch.no_grad()
def evaluate(model_path: str, envs: int = 64, steps: int = 500, seed: int = 123, task: str = "default",
             mode: str = "mixed", gamma: float = 0.99, device: str = "cpu", occupancy_clearance: bool = False
             ) -> dict:
    model, info = load_model(model_path, device)
    base = TASKS[task]
    cam = dataclasses.replace(base.camera, stride=float(info.get("camera_stride", base.camera.stride)),
                              period_steps=int(info.get("camera_period_steps", 3)),
                              latency_steps=int(info.get("camera_latency_steps", 0)))
    prot = {"mixed": base.protective_prob, "protective": 1.0, "engage": 0.0}[mode]
    cfg = dataclasses.replace(base, camera=cam, protective_prob=prot)
    sim = BatchedSim(cfg, envs, device)
    nominal = BatchedNominal(sim.kin, dt_s=cfg.control_dt_s)
    gen = torch.Generator(device=device).manual_seed(seed)
    state = sim.reset_aligned(gen)
    prev = torch.zeros(envs, *sim.dims, device=device)
    acc = {"inter": 0, "union": 0, "inter_v": 0, "union_v": 0, "inter_o": 0, "union_o": 0, "near": 0, "near_hit": 0,
           "self": 0, "self_fp": 0}
    V, C = [], []
    prot_mask = state.protective.cpu().numpy()
    since = torch.full((envs, *sim.dims), -1, dtype=torch.long, device=device)  # -1: not an obstacle seen before
    mem = np.zeros((len(MEMORY_BUCKETS), 2), dtype=np.int64)  # per bucket: cells, cells predicted occupied
    tool_cells = torch.zeros(envs, dtype=torch.long, device=device)
    tool_fp = torch.zeros(envs, dtype=torch.long, device=device)
    head = model.clearance_head is not None
    prev_clear = None
    # the clearance head's features ("head") and the same features computed from an occupancy grid
    # (sim.clearance.OccupancySDF): the model's decoded occupancy ("decoded") and the ground-truth grid ("grid",
    # the grid's own resolution limit); per source and
    # links / corners: (sum |error|, count) within 0.2 m, and (false safe, count) where the truth is under 0.05 m
    # and the estimate over 0.1 m; (false alarm, count) where the truth is over 0.15 m and the estimate under
    # 0.05 m; the sum of signed errors within 0.2 m
    occ_err = {k: np.zeros((2, 7)) for k in ("head", "decoded", "grid")}
    prev_occ = {"decoded": None, "grid": None}
    for _ in range(min(steps, cfg.episode_steps)):
        state = sim.step(state, nominal_action(sim, state, nominal), gen, auto_reset=False)
        prop = proprio_vector(state.q_hist[:, :JOINT_HISTORY], state.target_pos, state.target_R, state.protective,
                              state.tool_size, state.tool_offset)
        latent, logits, critic = model(state.voxels.float(), prev, prop)
        prev = torch.sigmoid(logits)
        estimates = {}
        if head or occupancy_clearance:
            _, prev_clear = privileged_features(sim, state, prev_clear)
            n = prev_clear.shape[1]
        if head:
            estimates["head"] = model.clearance(latent, prop)[:, :n] * feature_scale(n, device)[:n]
        if occupancy_clearance:
            for key, grid in (("decoded", logits > 0), ("grid", state.occupancy)):
                _, prev_occ[key] = privileged_features(sim, state, prev_occ[key], occupied=grid)
                estimates[key] = prev_occ[key]
        for key, est in estimates.items():
            for i, (p_c, t_c) in enumerate(zip(split_clearance(est), split_clearance(prev_clear))):
                m, close, far = t_c < 0.2, t_c < 0.05, t_c > 0.15
                err = (float((p_c - t_c).abs()[m].sum()), int(m.sum()), int((close & (p_c > 0.1)).sum()),
                       int(close.sum()), int((far & (p_c < 0.05)).sum()), int(far.sum()),
                       float((p_c - t_c)[m].sum()))
                occ_err[key][i] += err
        pred, lab, occl = logits > 0, state.occupancy, state.occluded
        for key, m in (("", None), ("_v", ~occl), ("_o", occl)):
            p, lb = (pred, lab) if m is None else (pred & m, lab & m)
            acc["inter" + key] += int((p & lb).sum())
            acc["union" + key] += int((p | lb).sum())
        near = near_robot(sim.kin, state.q, sim.centres, sim.dims, 0.1) & lab
        acc["near"] += int(near.sum())
        acc["near_hit"] += int((near & pred).sum())
        in_robot, in_tool = _robot_cells(sim, state)
        selfc = (in_robot | in_tool) & ~lab
        acc["self"] += int(selfc.sum())
        acc["self_fp"] += int((selfc & pred).sum())
        toolc = in_tool & ~in_robot & ~lab
        tool_cells += toolc.flatten(1).sum(1)
        tool_fp += (toolc & pred).flatten(1).sum(1)
        seen = lab & ~occl
        since = torch.where(~lab, -1, torch.where(seen, 0, torch.where(since >= 0, since + 1, since)))
        for i, (lo, hi) in enumerate(MEMORY_BUCKETS):
            m = (since >= lo) & (since <= hi)
            mem[i] += (int(m.sum()), int((m & pred).sum()))
        V.append(critic.cpu().numpy())
        C.append(torch.stack([state.costs["collision"], state.costs["tool_violation"]], -1).cpu().numpy())
    V, C = np.stack(V), np.stack(C)  # (T, E, 2)
    G = np.stack([mc_values(C[..., k], gamma) for k in range(2)], -1)
    horizon = int(round(1.0 / cfg.control_dt_s))
    soon_body = future_within(C[..., 0], horizon)
    out = {
        "model": str(model_path), "train": info, "envs": envs, "steps": V.shape[0], "seed": seed, "mode": mode,
        "iou": acc["inter"] / max(acc["union"], 1), "iou_visible": acc["inter_v"] / max(acc["union_v"], 1),
        "iou_occluded": acc["inter_o"] / max(acc["union_o"], 1),
        "recall_near_robot_0.1m": acc["near_hit"] / acc["near"] if acc["near"] else float("nan"),
        "near_robot_obstacle_cells": acc["near"],
        "self_cells_predicted_occupied": acc["self_fp"] / acc["self"] if acc["self"] else float("nan"),
        "critic_body_auroc_1s": auroc(V[..., 0].ravel(), soon_body.ravel()),
        "body_collision_within_1s_rate": float(soon_body.mean()),
    }
    if prot_mask.any():
        soon_tool = future_within(C[..., 1], horizon)[:, prot_mask]
        out["critic_tool_auroc_1s_protective"] = auroc(V[:, prot_mask, 1].ravel(), soon_tool.ravel())
    bins = np.clip((V[..., 0].ravel() * 10).astype(int), 0, 9)
    g = G[..., 0].ravel()
    cal = [[round(float(V[..., 0].ravel()[bins == b].mean()), 3), round(float(g[bins == b].mean()), 3),
            int((bins == b).sum())] for b in range(10) if (bins == b).any()]
    out["critic_body_calibration"] = cal  # [mean V, mean Monte-Carlo value, ticks] per V decile
    out["critic_body_ece"] = float(sum(abs(v - m) * n for v, m, n in cal) / max(sum(n for *_, n in cal), 1))
    recall = [float(h / n) if n else float("nan") for n, h in mem]
    out["occlusion_memory"] = [{"ticks": list(b), "cells": int(n), "recall": round(r, 4)}
                               for b, (n, _), r in zip(MEMORY_BUCKETS, mem, recall)]
    half = next((b for b, r in zip(MEMORY_BUCKETS[1:], recall[1:]) if r < 0.5 * recall[0]), None)
    out["occlusion_memory_below_half_from_ticks"] = None if half is None else half[0]
    vol = state.tool_size.prod(-1).cpu().numpy()
    edges = np.quantile(vol, [1 / 3, 2 / 3])
    tc, tf = tool_cells.cpu().numpy(), tool_fp.cpu().numpy()
    out["tool_cells_predicted_occupied_by_size"] = []
    for name, m in (("small", vol <= edges[0]), ("medium", (vol > edges[0]) & (vol <= edges[1])),
                    ("large", vol > edges[1])):
        n = int(tc[m].sum())
        out["tool_cells_predicted_occupied_by_size"].append(
            {"tercile": name, "volume_l": [round(float(vol[m].min() * 1e3), 2), round(float(vol[m].max() * 1e3), 2)]
             if m.any() else None, "cells": n, "fraction": round(float(tf[m].sum() / n), 4) if n else None})
    if head:
        out["clearance_mae_within_0.2m"] = {k: round(float(e[0] / e[1]), 4) if e[1] else None
                                            for k, e in zip(("links", "tool_corners"), occ_err["head"])}
    rows = {k: v for k, v in occ_err.items() if v[:, 1].sum() or v[:, 3].sum()}
    if occupancy_clearance or head:
        out["clearance_sources"] = {
            k: {ent: {"mae_within_0.2m": round(float(e[0] / e[1]), 4) if e[1] else None,
                      "false_safe_under_0.05m": round(float(e[2] / e[3]), 4) if e[3] else None,
                      "under_0.05m": int(e[3]),
                      "false_alarm_over_0.15m": round(float(e[4] / e[5]), 4) if e[5] else None,
                      "bias_within_0.2m": round(float(e[6] / e[1]), 4) if e[1] else None}
                for ent, e in zip(("links", "tool_corners"), v)} for k, v in rows.items()}
    Vs = np.where(prot_mask[None], V.max(-1), V[..., 0])
    out["switch_rate_at_0.8"] = float((Vs >= 0.8).mean())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cobotguard_train.perception.evaluate",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--mode", default="mixed", choices=("mixed", "engage", "protective"))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--task", default="default", choices=sorted(TASKS))
    ap.add_argument("--occupancy-clearance", action="store_true",
                    help="also score the teacher's features computed from the decoded occupancy and from the "
                         "ground-truth grid (sim.clearance.OccupancySDF) beside the clearance head")
    a = ap.parse_args(argv)
    print(json.dumps(evaluate(a.model, a.envs, a.steps, a.seed, task=a.task, mode=a.mode, device=a.device,
                              occupancy_clearance=a.occupancy_clearance), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
