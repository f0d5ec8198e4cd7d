"""Fig. 6 of the paper: free-space tracking accuracy over a grid of targets, on MuJoCo, per controller row.

    .venv/bin/python bench/fig6_accuracy.py --rows nominal --out docs/fig6
    .venv/bin/python bench/fig6_accuracy.py --rows engage protective_small protective_large rl_only \
        --perception-model models/candidates/perception-s2-it157.pt \
        --policy-model models/candidates/policy-dagger-it188.pt --out docs/fig6

Targets on a 0.1 m grid in the yz plane at x = 0.5 m (y from -0.4 to 0.4, z from 0.1 to 0.6), tool pointing
down (rpy [pi, 0, pi]). Each target is one MuJoCo episode from the home pose, no obstacles: the goal is the
target from t = 0 (the nominal law's straight line at 0.25 m/s gets there), *convergence* is the first tick
with the TCP within 0.1 mm of it (or, if never, the line's travel time + 3 s), and the target is then held
3 s; the figure is the mean TCP position error over those 3 s (and the final error). The loop is
``cobotguard eval``'s (``cobotguard.eval.EvalRunner``: the ik service's pipeline, the deployed perception and
policy cores in-process, MuJoCo stepping with the controller at 50 Hz).

Rows: ``nominal`` (the differential IK with refinement, no perception); ``engage`` (ours, Engage, default
tool); ``protective_small`` / ``protective_medium`` / ``protective_large`` (ours, Protective, tool boxes from
the gripper's own box to the largest of the trained range); ``rl_only`` (ours with the switch threshold at
1e-6: the policy's target always passes through, no IK refinement). Writes ``<out>/<row>.json`` and
``<out>/<row>.png`` (heat map, error in mm, log colour scale). Goal (issue 16): <= 0.01 mm with the IK
refinement in free space.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from cobotguard.control.arbiter import ArbiterConfig
from cobotguard.control.observation import CommandState
from cobotguard.control.pipeline import PipelineConfig
from cobotguard.eval import CONTROL_HZ, EvalRunner
from cobotguard.interface.commands import DEFAULT_RPY, Goal, Tool
from cobotguard.robot.table import INDY7
from cobotguard.scenario import GoalPath, Scenario
from cobotguard.sim.world import SimWorld

X_M = 0.5
YS_M = tuple(round(-0.4 + 0.1 * i, 3) for i in range(9))
ZS_M = tuple(round(0.1 + 0.1 * i, 3) for i in range(6))
CONVERGED_M = 1e-4
HOLD_S = 3.0
LINE_SPEED_M_S = 0.25

ROWS = {  # name: (controller, mode, tool growth fraction of the trained range or None for the default, threshold)
    "nominal": ("nominal", "engage", None, None),
    "engage": ("ours", "engage", None, None),
    "protective_small": ("ours", "protective", 0.0, None),
    "protective_medium": ("ours", "protective", 0.5, None),
    "protective_large": ("ours", "protective", 1.0, None),
    "rl_only": ("ours", "engage", None, 1e-6),
}


def tool_box(fraction: float) -> Tool:
    """The gripper's box grown by ``fraction`` of the trained range on every side (0: the gripper itself)."""
    (lo_lim, hi_lim) = INDY7.tool_range.box_limits_m(INDY7.gripper)
    lo = [b - fraction * (b - a) for a, b in lo_lim]
    hi = [c + fraction * (d - c) for c, d in hi_lim]
    return Tool(tuple(h - l for l, h in zip(lo, hi)), tuple((h + l) / 2 for l, h in zip(lo, hi)))


def run_target(runner: EvalRunner, target, mode: str, tool: Tool, seed: int) -> dict:
    home_tcp = SimWorld(_scenario(target, mode, tool, 1.0), seed=seed).tcp_pose()[:3, 3]
    travel_s = float(np.linalg.norm(np.asarray(target) - home_tcp)) / LINE_SPEED_M_S
    max_conv_s = travel_s + 3.0
    sc = _scenario(target, mode, tool, max_conv_s + HOLD_S)
    world = SimWorld(sc, seed=seed)
    runner.reset(seed)
    goal = Goal(tuple(map(float, target)), DEFAULT_RPY)  # type: ignore[arg-type]
    dt = 1.0 / CONTROL_HZ
    conv_s, errs = None, []
    active: dict[str, int] = {}
    t0 = time.perf_counter()
    for k in range(int(round((max_conv_s + HOLD_S) * CONTROL_HZ))):
        t = k * dt
        out = runner.tick(world, t, CommandState(goal, world.mode, world.tool))
        active[out.controller] = active.get(out.controller, 0) + 1
        if out.q_cmd_rad is not None:
            world.apply_command(out.q_cmd_rad)
        world.step(dt)
        err = float(np.linalg.norm(world.tcp_pose()[:3, 3] - np.asarray(target)))
        if conv_s is None and (err < CONVERGED_M or t + dt >= max_conv_s):
            conv_s = t + dt
        if conv_s is not None:
            errs.append(err)
            if t + dt >= conv_s + HOLD_S - 1e-9:
                break
    return {"target": list(target), "converged": bool(errs) and conv_s < max_conv_s - 1e-9,
            "convergence_s": round(conv_s, 3), "mean_error_mm": 1e3 * float(np.mean(errs)),
            "final_error_mm": 1e3 * errs[-1], "body_collision": bool(world.counts.body), "active_ticks": active,
            "wall_s": round(time.perf_counter() - t0, 2)}


def _scenario(target, mode: str, tool: Tool, duration_s: float) -> Scenario:
    return Scenario(name="fig6", duration_s=duration_s, goal_path=GoalPath((tuple(target),), DEFAULT_RPY,
                                                                          LINE_SPEED_M_S),
                    mode=mode, tool=tool, q0_rad=INDY7.q_home_rad, obstacles=(), position_tol_m=0.001)


def _label(mm: float) -> str:
    return f"{mm:.0f}" if mm >= 10 else f"{mm:.1f}" if mm >= 1 else f"{mm:.2g}"


def heat_map(path: Path, row: str, results: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    grid = np.full((len(ZS_M), len(YS_M)), np.nan)
    for r in results:
        grid[ZS_M.index(r["target"][2]), YS_M.index(r["target"][1])] = r["mean_error_mm"]
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    floor = max(np.nanmin(grid), 1e-4)
    im = ax.imshow(np.clip(grid, floor, None), origin="lower", cmap="viridis",
                   norm=LogNorm(vmin=floor, vmax=max(np.nanmax(grid), floor * 10)),
                   extent=(YS_M[0] - 0.05, YS_M[-1] + 0.05, ZS_M[0] - 0.05, ZS_M[-1] + 0.05))
    for r in results:
        ax.text(r["target"][1], r["target"][2], _label(r["mean_error_mm"]), ha="center", va="center",
                fontsize=7, color="white" if r["mean_error_mm"] < math.sqrt(floor * np.nanmax(grid)) else "black")
    ax.set_xlabel("y [m]")
    ax.set_ylabel("z [m]")
    ax.set_title(f"Fig. 6 {row}: mean TCP error over the 3 s hold [mm], x = {X_M} m")
    fig.colorbar(im, ax=ax, label="mm")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", nargs="+", choices=sorted(ROWS), default=["nominal"])
    ap.add_argument("--perception-model", type=Path, default=Path("models/perception.pt"))
    ap.add_argument("--policy-model", type=Path, default=Path("models/policy.pt"))
    ap.add_argument("--out", type=Path, default=Path("docs/fig6"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--limit", type=int, default=0, help="only the first N targets (a smoke run)")
    ap.add_argument("--replot", action="store_true", help="redraw the rows' heat maps from their JSON, no runs")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    if a.replot:
        for row in a.rows:
            heat_map(a.out / f"{row}.png", row, json.loads((a.out / f"{row}.json").read_text())["results"])
        return
    targets = [(X_M, y, z) for z in ZS_M for y in YS_M][: a.limit or None]
    for row in a.rows:
        controller, mode, frac, threshold = ROWS[row]
        stack = None
        if controller == "ours":
            from cobotguard.eval_stack import DeployedStack, StackConfig

            stack = DeployedStack(StackConfig(a.perception_model, a.policy_model, "cpu"), 1.0 / CONTROL_HZ)
        cfg = PipelineConfig(rate_hz=CONTROL_HZ)
        if threshold is not None:
            cfg = replace(cfg, arbiter=ArbiterConfig(critic_threshold=threshold))
        runner = EvalRunner(controller, cfg, stack)
        tool = tool_box(frac) if frac is not None else Tool()
        results = [run_target(runner, t, mode, tool, a.seed) for t in targets]
        errs = np.array([r["mean_error_mm"] for r in results])
        summary = {"row": row, "controller": controller, "mode": mode, "tool": {"size": list(tool.size),
                   "offset": list(tool.offset)}, "critic_threshold": threshold or 0.8, "targets": len(results),
                   "converged": sum(r["converged"] for r in results), "mean_error_mm": float(errs.mean()),
                   "median_error_mm": float(np.median(errs)), "max_error_mm": float(errs.max()),
                   "collisions": sum(r["body_collision"] for r in results),
                   "models": None if stack is None else {"perception": str(a.perception_model),
                                                         "policy": str(a.policy_model)},
                   "results": results}
        (a.out / f"{row}.json").write_text(json.dumps(summary, indent=1))
        heat_map(a.out / f"{row}.png", row, results)
        print(json.dumps({k: v for k, v in summary.items() if k != "results"}), flush=True)


if __name__ == "__main__":
    main()
