"""How far the deployed policy's view of the scene is from the truth: the clearances it computes on the perception
model's decoded occupancy against the ground truth's, apart for standing and moving obstacles.

    PYTHONPATH=shared:training OMP_NUM_THREADS=2 .venv/bin/python bench/occupancy_clearance_error.py \
        --task default --mode protective --episodes 32 --out F.json

The shipped policy reads, per collision link and tool-box corner, the clearance to the occupied cells of the
perception model's decoded grid and its change over 3 ticks (``cobotguard.learn.clearance.OccupancyFeatures``);
its teacher learned on the same features of the true scene. This runs the deployed stack of the batched
evaluator (``eval_batched.BatchedOurs``: perception every tick, the policy, the switch at ``--critic-threshold``
+ IK, the sim's safety filter) on Table III's scenes (same seed, same scenes as ``cobotguard eval --backend
batched``) and, on every tick, takes both views of each entity with a true clearance under ``--near-m``:
- c_occ - c_true: what the occupancy adds to the clearance (positive: the policy thinks it has more room than it
  has; its tail is what lets the arm into an obstacle);
- that error in two parts: c_occ - c_frame, the model's own (c_frame: the clearance of this tick's arm to the
  scene as it stood when the frame the occupancy last read was rendered), and c_frame - c_true, the frame's age
  (the obstacles' motion since; the camera renders every ``period_steps`` ticks);
- the same clearance on the training label's cells (a perfect occupancy model: c_label - c_true is what the
  cells themselves cost), and the model's error against it, apart for entities whose nearest label cells the
  camera saw (``visible``) and those it did not (``hidden``: the clearance to the label's unoccluded cells more
  than 5 cm over the label's; an occluded obstacle, or its side facing the arm, that the model must remember);
- **union**: the decoded occupancy with the frame's own voxels added, less the robot's and the tool box's cells
  grown by ``--raw-filter-m`` (the explicit filter of the Mapping + AE ablation): min(c_occ, c_raw). What a
  deploy-time union of the two would read: its share over by 5 cm (missed room) and under by 5 cm (phantom
  obstacles, e.g. the arm's own voxels past the filter) beside the occupancy's;
- the change per tick over the window (the approach speed the policy reads) in both views;
each split by what is nearest in truth: a standing obstacle, a moving one, or the table; and by true clearance.
Entities: collision links 2-6 (link 1 turns in place on the mount) and, in Protective mode, the tool box's
corners. Prints a table; ``--out`` writes the figures (JSON).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch
from cobotguard.learn.clearance import ClearanceWindow, OccupancySDF, features, seen_cells
from cobotguard.learn.device import select_device
from cobotguard.learn.perception import load_model
from cobotguard.learn.policy import load_policy, previous_action_for
from cobotguard_train.eval_batched import BatchedOurs, moving_slots
from cobotguard_train.perception.representation import SceneInput
from cobotguard_train.policy.task import task_for
from cobotguard_train.sim.clearance import N_CORNERS
from cobotguard_train.sim.config import TASKS
from cobotguard_train.sim.env import BatchedSim
from cobotguard_train.sim.nominal import BatchedNominal
from cobotguard_train.sim.scene import obstacle_sdf, park, table_sdf

SOURCES = ("standing", "moving", "table")
BINS_M = (-1.0, 0.02, 0.05, 0.1, 0.15)


def true_views(sim: BatchedSim, st, T: torch.Tensor):
    """(E, links + 8) true clearance of every entity and (E, links + 8) index into ``SOURCES`` of what is nearest;
    ``T``: the link transforms at ``st.q``."""
    kin = sim.kin
    mb, mc = moving_slots(st.scene)
    standing, moving = park(st.scene, ~mb, ~mc), park(st.scene, mb, mc)
    per = []
    for sdf in (lambda p: obstacle_sdf(standing, p), lambda p: obstacle_sdf(moving, p), table_sdf):
        per.append(features(kin, sdf, st.q, st.tool_corners, None, T_links=T)[1])
    stack = torch.stack(per, -1)  # (E, N, 3)
    clearance, source = stack.min(-1)
    return clearance, source


class Recorder:
    """Per (entity, tick) samples of the true clearance, its source, and the two views' clearance and change."""

    def __init__(self, window: int):
        self.rows: dict[str, list[torch.Tensor]] = {k: [] for k in ("true", "occ", "frame", "label", "hidden",
                                                                    "union", "d_true", "d_occ", "source")}
        self.w_true, self.w_occ = ClearanceWindow(window), ClearanceWindow(window)

    def add(self, sim, st, occupied: torch.Tensor, cube_half_m: float, near_m: float, protective: bool,
            frame_scene, robot_cells: torch.Tensor) -> None:
        """``frame_scene``: the scene when the frame that ``occupied`` last read was rendered; ``robot_cells``
        (E, X, Y, Z) bool: the robot's and tool box's cells grown by the raw view's filter margin."""
        kin = sim.kin
        T = kin.link_transforms(st.q)
        c_true, source = true_views(sim, st, T)
        c_frame, _ = true_views(sim, st.replace(scene=frame_scene), T)

        def clearance(cells: torch.Tensor) -> torch.Tensor:  # every entity's clearance to these cells, less own
            seen = seen_cells(kin, cells, st.q, st.tool_size, st.tool_offset, sim.centres, T_links=T)
            return features(kin, OccupancySDF(seen, sim.centres, cube_half_m), st.q, st.tool_corners, None,
                            T_links=T)[1]

        c_occ, c_label = clearance(occupied), clearance(st.occupancy)
        hidden = (clearance(st.occupancy & ~st.occluded) - c_label) > 0.05
        c_union = torch.minimum(c_occ, clearance((st.voxels > 0) & ~robot_cells))
        fresh = st.t == 0
        d_true, d_occ = self.w_true.change(c_true, fresh), self.w_occ.change(c_occ, fresh)
        n_links = c_true.shape[1] - N_CORNERS
        keep = torch.zeros_like(c_true, dtype=torch.bool)
        keep[:, 1:n_links] = True  # links 2-6
        if protective:
            keep[:, n_links:] = True
        keep &= (c_true < near_m) & (st.t[:, None] >= 3)  # a full window of history
        for k, v in (("true", c_true), ("occ", c_occ), ("frame", c_frame), ("label", c_label), ("hidden", hidden),
                     ("union", c_union), ("d_true", d_true), ("d_occ", d_occ), ("source", source)):
            self.rows[k].append(v[keep].cpu())

    def summary(self) -> dict:
        r = {k: torch.cat(v) for k, v in self.rows.items()}
        out = {}
        for si, name in enumerate(SOURCES):
            m = r["source"] == si
            by_bin = {}
            for lo, hi in zip(BINS_M[:-1], BINS_M[1:]):
                b = m & (r["true"] >= lo) & (r["true"] < hi)
                by_bin[f"{lo:g}..{hi:g}"] = _stats(r, b)
            out[name] = {**_stats(r, m), "by_true_clearance_m": by_bin}
        return out


def _median_p90(name: str, e: torch.Tensor) -> dict:
    q = torch.quantile(e, torch.tensor([0.5, 0.9]))
    return {f"{name}_error_median_m": round(float(q[0]), 4), f"{name}_error_p90_m": round(float(q[1]), 4)}


def _stats(r: dict, m: torch.Tensor) -> dict:
    n = int(m.sum())
    if n == 0:
        return {"samples": 0}
    err = (r["occ"] - r["true"])[m]
    q = torch.quantile(err, torch.tensor([0.1, 0.5, 0.9]))
    parts = {}
    if "frame" in r:  # the error's two parts: the model's own, and the frame's age
        for name, e in (("model", (r["occ"] - r["frame"])[m]), ("age", (r["frame"] - r["true"])[m])):
            parts.update(_median_p90(name, e))
    if "union" in r:  # the occupancy with the frame's own voxels added
        e = (r["union"] - r["true"])[m]
        parts.update(_median_p90("union", e))
        parts["union_over_by_5cm"] = round(float((e > 0.05).float().mean()), 4)
        parts["union_under_by_5cm"] = round(float((e < -0.05).float().mean()), 4)
    if "label" in r:  # the label's cells (a perfect model), and the model against them where the camera saw them
        parts.update(_median_p90("label", (r["label"] - r["true"])[m]))
        for name, split in (("visible", m & ~r["hidden"]), ("hidden", m & r["hidden"])):
            e = (r["occ"] - r["label"])[split]
            parts[f"{name}_samples"] = int(split.sum())
            if e.numel():
                parts.update(_median_p90(f"{name}_model_vs_label", e))
                parts[f"{name}_over_label_by_5cm"] = round(float((e > 0.05).float().mean()), 4)
    dt, do = r["d_true"][m], r["d_occ"][m]
    approaching = dt < -0.002  # closing at 0.1 m/s or faster (per tick, 50 Hz)
    return {"samples": n, "error_p10_m": round(float(q[0]), 4), "error_median_m": round(float(q[1]), 4),
            "error_p90_m": round(float(q[2]), 4), **parts,
            "over_by_5cm": round(float((err > 0.05).float().mean()), 4),
            "under_by_5cm": round(float((err < -0.05).float().mean()), 4),
            "occ_sees_nothing_within_0.1m": round(float((r["occ"][m] >= 0.1).float().mean()), 4),
            "approaching": int(approaching.sum()),
            "approach_speed_true_m_s": round(float(-dt[approaching].mean()) * 50, 3) if approaching.any() else None,
            "approach_speed_occ_m_s": round(float(-do[approaching].mean()) * 50, 3) if approaching.any() else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="default", choices=sorted(TASKS))
    ap.add_argument("--mode", choices=("protective", "engage"), default="protective")
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--policy", type=Path, default=Path("models/policy.pt"))
    ap.add_argument("--perception", type=Path, default=Path("models/perception.pt"))
    ap.add_argument("--critic-threshold", type=float, default=0.65)
    ap.add_argument("--near-m", type=float, default=0.15, help="entities with a true clearance under this")
    ap.add_argument("--episode-s", type=float, default=10.0)
    ap.add_argument("--raw-filter-m", type=float, default=0.05,
                    help="the union view's filter: the robot's and tool box's cells grown by this [m]")
    ap.add_argument("--camera-period-steps", type=int, default=None,
                    help="a frame every N ticks instead of the perception model's own period (a diagnostic: what "
                         "a faster camera would take off the frame's age; the model was trained at its own)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    device = select_device(a.device)
    policy, p_info = load_policy(a.policy, device, allow_privileged=True)
    if not policy.cfg.occupancy_input:
        raise SystemExit(f"{a.policy}: not an occupancy policy (PolicyConfig.occupancy_input)")
    perception, perc_info = load_model(a.perception, device)
    base = task_for(TASKS[a.task], perc_info)
    if a.camera_period_steps is not None:
        base = dataclasses.replace(base, camera=dataclasses.replace(
            base.camera, period_steps=a.camera_period_steps,
            latency_steps=min(base.camera.latency_steps, a.camera_period_steps - 1)))
    task = dataclasses.replace(base, protective_prob=1.0 if a.mode == "protective" else 0.0, moving_target_prob=0.0,
                               episode_s=a.episode_s, target_hold_s=min(base.target_hold_s, a.episode_s / 2))
    gen = torch.Generator(device=device).manual_seed(a.seed)
    sim = BatchedSim(task, a.episodes, device, render=True, labels=True)  # the labels: occupancy, occluded
    ctl = BatchedOurs(sim, perception, policy, BatchedNominal(sim.kin, dt_s=task.control_dt_s), a.critic_threshold,
                      previous_action=previous_action_for("auto", p_info), release_ticks=5,
                      nominal_prior=bool(p_info.get("nominal_prior")))
    cfg = policy.cfg
    rec = Recorder(cfg.occupancy_change_ticks)
    cam = sim.cfg.camera
    filt = SceneInput("map", sim, filter_margin_m=a.raw_filter_m)  # its robot_cells: the explicit filter
    t0 = time.perf_counter()
    st = sim.reset_aligned(gen)
    rendered = frame_scene = st.scene  # the scene of the frame rendered last, and of the one in st.voxels
    body = torch.zeros(a.episodes, dtype=torch.bool)
    tool = torch.zeros(a.episodes, dtype=torch.bool)
    for _ in range(task.episode_steps):
        step = ctl(sim, st)  # the controller's tick on st: its decoded occupancy is the one it acted on
        rec.add(sim, st, ctl.prev_occ >= cfg.occupancy_threshold, cfg.occupancy_cube_half_m, a.near_m,
                a.mode == "protective", frame_scene, filt.robot_cells(st))
        st = sim.step(st, step, gen, auto_reset=False)
        body |= (st.costs["collision"] > 0).cpu()
        tool |= (st.costs["tool_violation"] > 0).cpu()
        phase = int(st.clock) % cam.period_steps  # as BatchedSim.step renders and delivers
        if cam.period_steps == 1 or phase == 0:
            rendered = st.scene
        if cam.latency_steps == 0 or phase == cam.latency_steps:
            frame_scene = rendered
    out = {"command": " ".join(["bench/occupancy_clearance_error.py", f"--task {a.task}", f"--mode {a.mode}",
                                f"--episodes {a.episodes}", f"--seed {a.seed}", f"--policy {a.policy}",
                                f"--perception {a.perception}", f"--critic-threshold {a.critic_threshold}"]
                       + ([f"--camera-period-steps {a.camera_period_steps}"] if a.camera_period_steps else [])
                       + [f"--raw-filter-m {a.raw_filter_m}"]),
           "wall_s": round(time.perf_counter() - t0, 1), "near_m": a.near_m, "window_ticks": cfg.occupancy_change_ticks,
           "occupancy_threshold": cfg.occupancy_threshold, "camera_period_steps": cam.period_steps,
           "camera_latency_steps": cam.latency_steps,
           "body_collision_rate": round(float(body.float().mean()), 4),
           "tool_violation_rate": round(float(tool.float().mean()), 4) if a.mode == "protective" else None,
           "by_source": rec.summary()}
    print(f"camera: a frame every {cam.period_steps} ticks, delivered {cam.latency_steps} later; episodes with a body "
          f"collision {100 * out['body_collision_rate']:.1f} %")
    print(f"{'nearest':9} {'true [m]':>10} {'samples':>8} {'err p10':>8} {'median':>8} {'p90':>8} {'>5cm':>6} "
          f"{'occ>=0.1':>8} {'model':>7} {'age':>7} {'label':>7} {'hidden':>6} {'vis>5':>6} {'hid>5':>6} "
          f"{'<-5cm':>6} {'uni>5':>6} {'uni<-5':>6} {'v true':>7} {'v occ':>7}")
    for name, s in out["by_source"].items():
        for b, x in s.get("by_true_clearance_m", {}).items():
            if x["samples"]:
                print(f"{name:9} {b:>10} {x['samples']:8d} {x['error_p10_m']:8.3f} {x['error_median_m']:8.3f} "
                      f"{x['error_p90_m']:8.3f} {x['over_by_5cm']:6.3f} {x['occ_sees_nothing_within_0.1m']:8.3f} "
                      f"{x['model_error_median_m']:7.3f} {x['age_error_median_m']:7.3f} "
                      f"{x['label_error_median_m']:7.3f} {x['hidden_samples'] / x['samples']:6.3f} "
                      f"{x.get('visible_over_label_by_5cm', 0):6.3f} {x.get('hidden_over_label_by_5cm', 0):6.3f} "
                      f"{x['under_by_5cm']:6.3f} {x['union_over_by_5cm']:6.3f} {x['union_under_by_5cm']:6.3f} "
                      f"{x['approach_speed_true_m_s'] or 0:7.3f} {x['approach_speed_occ_m_s'] or 0:7.3f}")
    if a.out:
        a.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
