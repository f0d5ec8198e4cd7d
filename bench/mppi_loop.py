"""The MPPI baseline in a closed kinematic loop (the arm exactly at each command, no MuJoCo): the scenarios' goal
paths, modes, tools and moving obstacles, per config. How the config's sampling spread and stop deceleration were
chosen (docs/baselines.md):

    .venv/bin/python bench/mppi_loop.py --samples 500 --set noise_std_rad_s2=0.5 stop_decel_rad_s2=5

Prints one line per scenario: end error to the last waypoint, mean tracking error to the moving goal [mm], the
smallest clearance of the body spheres (and in Protective mode the tool points) to the obstacles [mm], ms per tick.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass

import numpy as np
import tyro
from cobotguard.bench.commands import scenario_command
from cobotguard.control.apf import Apf, ApfConfig
from cobotguard.control.distance import scene_distances
from cobotguard.control.mppi import MppiConfig, MppiController
from cobotguard.control.observation import ObservationBuilder, Stamped
from cobotguard.control.pipeline import make_pipeline
from cobotguard.scenario import load_scenario
from tune_apf import parse_grid, replace_field


@dataclass(frozen=True)
class LoopArgs:
    samples: int = 500
    scenario: tuple[str, ...] = ("free_space", "static_center", "crossing_0.2")
    set: tuple[str, ...] = ()
    """``name=value`` MppiConfig overrides (``weights.collision=...``)"""


def main(args: LoopArgs) -> None:
    cfg = MppiConfig(samples=args.samples)
    for name, values in parse_grid(args.set).items():
        cfg = replace_field(cfg, name, values[0])
    nominal = make_pipeline("nominal").nominal
    kin, apf = nominal.kin, Apf(ApfConfig(), nominal.kin)
    for name in args.scenario:
        sc = load_scenario(name)
        ctl = MppiController(nominal, cfg)
        build = ObservationBuilder(ctl.needs)
        q, worst, errors = np.asarray(sc.q0_rad, dtype=float), np.inf, []
        ticks, t0 = int(round(sc.duration_s / cfg.step_s)), time.perf_counter()
        for k in range(ticks):
            t = k * cfg.step_s
            command = scenario_command(sc, t)
            p = np.asarray(command.goal.position)
            now = tuple(dataclasses.replace(ob, position=tuple(ob.position_at(t))) for ob in sc.obstacles)
            obs = build.build(t, command, Stamped((q, None), t),
                              sources={"ground_truth": lambda now=now, t=t: Stamped(now, t)})
            q_next = ctl.act(obs, q)
            q = q if q_next is None else q_next
            T, _, T_tcp, _ = kin.link_jacobians(q)
            errors.append(np.linalg.norm(T_tcp[:3, 3] - p))
            if now:
                pts, r, _ = apf.control_points(T, T_tcp, sc.tool if sc.mode == "protective" else None)
                worst = min(worst, float((scene_distances(pts, now, None)[0] - r).min()))
        end = np.linalg.norm(kin.fk(q)[:3, 3] - sc.goal_path.final_target()[0])
        print(json.dumps({"scenario": name, "samples": cfg.samples, "set": list(args.set),
                          "end_error_mm": round(1000 * float(end), 1),
                          "mean_tracking_error_mm": round(1000 * float(np.mean(errors)), 1),
                          "min_clearance_mm": round(1000 * worst, 1) if np.isfinite(worst) else None,
                          "ms_per_tick": round(1000 * (time.perf_counter() - t0) / ticks, 1)}), flush=True)


if __name__ == "__main__":
    main(tyro.cli(LoopArgs))
