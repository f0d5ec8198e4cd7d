"""Sim-to-sim scores of a perception model: trained in the batched training simulator, run here on MuJoCo.

    .venv/bin/python bench/perception_sim2sim.py --model models/candidates/perception-s2-it157.pt \
        --policy models/candidates/policy-dagger-it188.pt --trials 3 --seed 0 --json docs/bench/sim2sim.json

Each MuJoCo scenario (``shared/cobotguard/scenarios``) runs ``--trials`` seeded trials under the nominal
controller (the controller the critic estimates, Eq. 1) through the deployed stack as ``cobotguard eval`` runs
it (``cobotguard.eval_stack.DeployedStack``: the sim service's camera and noise at 15 Hz on sim time, the Warp
voxelizer, the perception core every tick; the policy core runs too, its targets unused). Per tick the model's
occupancy (probability > 0.5) is scored against the collidable ground truth of the MuJoCo world (obstacles as
they are now and the table top: ESDF at the voxel centre below half a voxel, the training label's rule,
``training/cobotguard_train/sim/labels.py``) and its critic against MuJoCo's own contacts:
- occupancy IoU over all cells; recall on obstacle cells within 0.1 m of the robot's collision spheres;
- self-filtering: cells inside the robot's spheres (not collidable) predicted occupied;
- critic: AUROC of V_body for "a body contact within the next 1 s", and of V_tool for a tool-region violation
  within 1 s (Protective trials), the switch rate (V >= 0.8), and per scenario the same.
The AUROC and the 1 s look-ahead are the training-sim evaluator's own (``cobotguard_train.perception.evaluate``),
so the model card compares like with like.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from cobotguard_train.perception.evaluate import auroc, future_within

ROOT = Path(__file__).resolve().parents[1]


class Grid:
    """Voxel centres of the one workspace grid, and the collision spheres of the robot at a configuration."""

    def __init__(self):
        from cobotguard.perception.reference import cell_centres
        from cobotguard.robot.spheres import link_spheres
        from cobotguard.robot.table import INDY7

        self.dims, self.voxel_m = INDY7.workspace.dims, INDY7.workspace.voxel_m
        self.centres = cell_centres(INDY7.workspace).astype(np.float64)  # the bus's cell order (x slowest)
        self.sphere_link, self.sphere_local, self.radii = link_spheres(INDY7)

    def spheres(self, q: np.ndarray) -> np.ndarray:
        from cobotguard.robot.kinematics import link_transforms

        T = link_transforms(q)
        return np.stack([T[n][:3, :3] @ c + T[n][:3, 3] for n, c in zip(self.sphere_link, self.sphere_local)])

    def labels(self, obstacles, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(collidable, near the robot (within 0.1 m of a sphere's surface) and collidable, inside the robot)
        as flat bool arrays over the grid."""
        from cobotguard.sim.esdf import scene_sdf
        from cobotguard_train.sim.labels import occupancy as collidable

        coll = collidable(scene_sdf(self.centres, obstacles), self.voxel_m)
        d = np.linalg.norm(self.centres[:, None] - self.spheres(q)[None], axis=-1) - self.radii[None]
        return coll, coll & (d.min(1) < 0.1), (d.min(1) < 0) & ~coll


def run(args) -> dict:
    from cobotguard.control.observation import CommandState
    from cobotguard.eval import CONTROL_HZ, EvalRunner
    from cobotguard.eval_stack import DeployedStack, StackConfig
    from cobotguard.interface.commands import Goal
    from cobotguard.scenario import load_scenario
    from cobotguard.sim.world import SimWorld

    stack = DeployedStack(StackConfig(perception_model=Path(args.model), policy_model=Path(args.policy)),
                          1.0 / CONTROL_HZ)
    outputs = []

    def capture(core):
        """Keep each tick's PerceptionOutput (the stack passes on only latent and critic)."""
        step = core.step

        def wrapped(inputs):
            p = step(inputs)
            outputs.append(p)
            return p
        core.step = wrapped

    grid = Grid()
    runner = EvalRunner("nominal")
    horizon = int(round(CONTROL_HZ))
    acc = defaultdict(lambda: np.zeros(8))  # scenario -> inter, union, near, near_hit, self, self_fp, ticks, s
    series = defaultdict(lambda: {"v_body": [], "v_tool": [], "body": [], "tool": [], "prot": []})
    names = args.scenario or sorted(p.stem for p in (ROOT / "shared/cobotguard/scenarios").glob("*.yaml"))
    t0 = time.perf_counter()
    for name in names:
        scenario = load_scenario(name)
        for trial in range(args.trials):
            seed = args.seed + trial
            sc = scenario.randomized(seed)
            world = SimWorld(sc, seed=seed)
            runner.reset(seed)
            stack.reset(seed)
            capture(stack.perception)
            dt = 1.0 / CONTROL_HZ
            vb, vt, body, tool, known = [], [], [], [], []
            for k in range(int(round(sc.duration_s * CONTROL_HZ))):
                t = k * dt
                p_goal, rpy = sc.goal_path.target_at(t)
                command = CommandState(Goal(tuple(map(float, p_goal)), tuple(map(float, rpy))), world.mode,
                                       world.tool)
                outputs.clear()
                stack.step(world, t, command)
                p = outputs[-1]
                out = runner.tick(world, t, command)
                if out.q_cmd_rad is not None:
                    world.apply_command(out.q_cmd_rad)
                world.step(dt)
                c = world.contacts()
                body.append(c.body)
                tool.append(c.tool_raw)
                known.append(not p.unknown)
                if p.unknown:
                    continue
                vb.append(p.critic[0])
                vt.append(p.critic[1])
                pred = (p.occupancy > 0.5).reshape(-1)
                coll, near, inside = grid.labels(world.current_obstacles(), world.q)
                a = acc[name]
                a += [(pred & coll).sum(), (pred | coll).sum(), near.sum(), (near & pred).sum(), inside.sum(),
                      (inside & pred).sum(), 1, 0]
            # the critic at tick t (before its step) against contacts in [t, t + 1 s]
            m = np.array(known)
            s = series[name]
            s["v_body"] += vb
            s["v_tool"] += vt
            s["body"] += future_within(np.array(body, float)[:, None], horizon)[m, 0].tolist()
            s["tool"] += future_within(np.array(tool, float)[:, None], horizon)[m, 0].tolist()
            s["prot"] += [world.mode == "protective"] * int(m.sum())
            print(f"{name} seed {seed}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    def scores(a, s) -> dict:
        vb, vt = np.array(s["v_body"]), np.array(s["v_tool"])
        body, tool, prot = np.array(s["body"], bool), np.array(s["tool"], bool), np.array(s["prot"], bool)
        v = np.where(prot, np.maximum(vb, vt), vb)
        return {"ticks": int(a[6]), "iou": a[0] / max(a[1], 1),
                "recall_near_robot_0.1m": a[3] / a[2] if a[2] else float("nan"), "near_robot_cells": int(a[2]),
                "self_cells_predicted_occupied": a[5] / a[4] if a[4] else float("nan"),
                "body_contact_within_1s_rate": float(body.mean()) if len(body) else float("nan"),
                "critic_body_auroc_1s": auroc(vb, body),
                "critic_tool_auroc_1s_protective": auroc(vt[prot], tool[prot]) if prot.any() else float("nan"),
                "switch_rate_at_0.8": float((v >= 0.8).mean()) if len(v) else float("nan")}

    total_a = sum(acc.values())
    total_s = {k: sum((series[n][k] for n in names), []) for k in ("v_body", "v_tool", "body", "tool", "prot")}
    return {"model": args.model, "perception_train": stack.perception_info, "trials": args.trials,
            "seed": args.seed, "scenarios": names, "all": scores(total_a, total_s),
            "per_scenario": {n: scores(acc[n], series[n]) for n in names},
            "wall_s": round(time.perf_counter() - t0, 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="perception model file")
    ap.add_argument("--policy", required=True, help="a policy file of the same latent (the stack runs it; unused)")
    ap.add_argument("--scenario", nargs="*", default=None, help="scenario names (default: all)")
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="also write the report here")
    a = ap.parse_args(argv)
    report = run(a)
    text = json.dumps(report, indent=1, default=float)
    print(text)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
